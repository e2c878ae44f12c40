site_name: torch_rlmpc
site_description: Learning model predictive controllers from data, in PyTorch (RL-based MPC + online system identification)
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              warn_missing_types: false     # the types are in the signatures
            show_source: false
            show_root_heading: true
            members_order: source
            merge_init_into_class: true
            show_signature_annotations: true
            separate_signature: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Set-up, tests and TensorBoard: setup.md
  - Using the library: usage.md
  - Adding a strategy or a backend: extending.md
  - How it works: how-it-works.md
  - Hyperparameters: hyperparameters.md
  - "Safeguards: learning you can leave running": safeguards.md
  - Results:
      - Results and the paper's claims: study.md
      - "Default study: summary": results.md
      - "Default study: convergence": convergence.md
      - "Default study: claims": claims.md
      - "Default study: robust statistics": robust.md
      - "Default study: identification": identification.md
      - "50 seeds: summary": seeds50/results.md
      - "50 seeds: robust statistics": seeds50/robust.md
      - "50 seeds: convergence": seeds50/convergence.md
      - "50 seeds: claims": seeds50/claims.md
      - "50 seeds: identification": seeds50/identification.md
      - "Previous defaults, 50 seeds: summary": paper50/results.md
      - "Previous defaults, 50 seeds: robust statistics": paper50/robust.md
      - "Previous defaults, 50 seeds: claims": paper50/claims.md
      - "Previous defaults, 50 seeds: identification": paper50/identification.md
      - "Previous defaults, 10 seeds: summary": paper10/results.md
      - "Previous defaults, 10 seeds: robust statistics": paper10/robust.md
      - "Previous defaults, 10 seeds: claims": paper10/claims.md
      - "Previous defaults, 10 seeds: identification": paper10/identification.md
      - "Without the sign of B, 10 seeds: summary": nobound10/results.md
      - A second case study (point mass): case-studies.md
      - "Point mass: summary": pointmass/summary.md
      - "Point mass: convergence": pointmass/convergence.md
      - "Point mass: identification": pointmass/identification.md
      - "Pendulum (nonlinear model): summary": pendulum/summary.md
      - "Pendulum: convergence": pendulum/convergence.md
      - "Pendulum: robust statistics": pendulum/robust.md
  - Speed: speed.md
  - Ray: ray.md
  - Reliability: reliability.md
  - Layout: layout.md
  - Design notes: design.md
  - "Nonlinear models (SQP)": nonlinear.md
  - API reference:
      - torch_rlmpc: api/index.md
      - torch_rlmpc.functional: api/functional.md
      - Learning (learn, Trainer, TrainerConfig): api/learning.md
      - Strategies: api/strategies.md
      - Backends: api/backends.md
