"""The README's commands and every python example in it (and in docs/extending.md) stay true."""
import os
import re

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
README = open(os.path.join(ROOT, "README.md")).read()
BLOCKS = re.findall(r"```python\n(.*?)```", README, flags=re.S)
EXTENDING = open(os.path.join(ROOT, "docs", "extending.md")).read()

SHORTER = {"steps=400": "steps=120", "TrainerConfig(steps=300)": "TrainerConfig(steps=40)"}
"""The examples verbatim but for fewer steps (the README's 400 steps of 4 runs take ~20 s)."""


def _check_layer(ns, out):
    assert ns["res"].value.shape == (2,) and ns["res"].action.shape == (2, 1)
    assert ns["J_Q"].shape == (2, 20) and ns["q"].shape == (2,) and ns["x_next"].shape == (2, 2)
    assert ns["loss"].item() < ((ns["Policy"]()(ns["s"]) - ns["target"]) ** 2).mean().item()   # it learned


def _check_own_problem(ns, out):
    result = ns["result"]
    assert len(result.mpcs) == 4 and result.history.stage_cost.shape == (4, 120)
    assert np.isfinite(result.history.stage_cost).all()
    assert result.mpcs[0].problem.nx == 2 and "->" in out


def _check_study(ns, out):
    rows = ns["rows"]
    assert len(rows) == 12 and {r["strategy"] for r in rows} == {"rl", "sum", "svd"}
    assert os.path.exists(os.path.join("runs", "small-study", "summary.csv"))
    assert len(out.strip().splitlines()) == 12


CHECKS = {"class Policy(nn.Module)": _check_layer, "class Cart(gymnasium.Env)": _check_own_problem,
          "run_study(": _check_study}
"""What each README example must leave behind, by a line that identifies it."""


def _run(code, ns=None):
    for long, short in SHORTER.items():
        code = code.replace(long, short)
    ns = {} if ns is None else ns
    exec(compile(code, "README.md", "exec"), ns)
    return ns


def test_every_readme_example_is_checked():
    assert len(BLOCKS) == 3, "the README has three examples"
    assert [sum(key in b for b in BLOCKS) for key in CHECKS] == [1] * len(CHECKS)


@pytest.mark.parametrize("key", list(CHECKS))
def test_readme_example_runs(key, tmp_path, monkeypatch, capsys):
    code = next(b for b in BLOCKS if key in b)
    assert any(long in code for long in SHORTER) or key == "class Policy(nn.Module)"
    monkeypatch.chdir(tmp_path)                  # the study writes under runs/
    ns = _run(code)
    CHECKS[key](ns, capsys.readouterr().out)


def test_readme_is_a_front_door():
    assert len(README.splitlines()) <= 250
    results = README[README.index("\n## Results\n"):]
    results = results[:results.index("\n## ", 1)]
    assert "<!-- results: begin" in results and "<!-- results: end -->" in results
    assert results.count("![") == 1 and "| rl (baseline) |" in results
    for link in re.findall(r"\]\((docs/[^)#]+)", README):
        assert os.path.exists(os.path.join(ROOT, link)), link


def test_extending_examples_run(tmp_path, monkeypatch, capsys):
    """docs/extending.md's strategy, its study (one worker here: a strategy defined by exec cannot be
    pickled to a worker process; tests/test_extension.py runs two) and its backend."""
    pytest.importorskip("quadprog")
    from experiments import compare
    from torch_rlmpc import BACKENDS, STRATEGIES, unregister_backend, unregister_strategy
    blocks = re.findall(r"```python\n(.*?)```", EXTENDING, flags=re.S)
    assert len(blocks) == 3
    code = [b.replace("steps=200", "steps=30").replace('"--steps", "100"', '"--steps", "15"')
             .replace("TrainerConfig(steps=100)", "TrainerConfig(steps=15)").replace('"--workers", "2"', '"--workers", "1"')
            for b in blocks]
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(compare, "sigterm_as_interrupt", lambda: None)
    ns = {}
    try:
        for c in code:
            exec(compile(c, "docs/extending.md", "exec"), ns)
        assert ns["result"].history.param_error.shape == (2, 30)
        assert {r["strategy"] for r in ns["rows"]} == {"rl", "damped_sum"}
        assert os.path.exists(os.path.join("runs", "damped-cli", "summary.csv"))
        assert bool(ns["res"].ok.all())
    finally:
        for name in ("damped_sum",):
            if name in STRATEGIES:
                unregister_strategy(name)
        if "goldfarb-idnani" in BACKENDS:
            unregister_backend("goldfarb-idnani")


def test_usage_page_examples_run(tmp_path, monkeypatch, capsys):
    """docs/usage.md's two examples (the layer with its warm start and fit; the Cart plant), fewer steps."""
    blocks = re.findall(r"```python\n(.*?)```", open(os.path.join(ROOT, "docs", "usage.md")).read(), flags=re.S)
    assert len(blocks) == 2 and "steps=400" in blocks[1]
    monkeypatch.chdir(tmp_path)
    layer = _run(blocks[0])
    assert layer["res2"].value.shape == (2,) and layer["J_Q"].shape == (2, 20)
    _check_own_problem(_run(blocks[1]), capsys.readouterr().out)


def test_ci_runs_the_readme_test_command_and_the_strict_docs_build():
    commands = re.findall(r"```bash\n(.*?)```", README, flags=re.S)
    test_cmd = [c.strip() for c in commands if "pytest" in c]
    assert test_cmd, "README names no test command"
    ci = open(os.path.join(ROOT, ".ci", "run")).read()
    assert test_cmd[0] in ci
    assert "mkdocs build --strict" in ci and ci.index("mkdocs build --strict") > ci.index(test_cmd[0])
    main_cmd = [c.strip() for c in commands if "experiments.compare" in c and "pip install" in c]
    assert main_cmd == ["pip install torch==2.13.0 && pip install -e . && python -m experiments.compare"]
