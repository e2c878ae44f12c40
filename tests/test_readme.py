"""The README's commands and its code examples stay true."""
import os
import re

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
README = open(os.path.join(ROOT, "README.md")).read()
BLOCKS = re.findall(r"```python\n(.*?)```", README, flags=re.S)


def test_readme_layer_example_runs():
    assert BLOCKS, "README has no python example"
    namespace = {}
    exec(compile(BLOCKS[0], "README.md", "exec"), namespace)
    res = namespace["res"]
    assert res.value.shape == (2,) and res.action.shape == (2, 1)
    assert namespace["J_Q"].shape == (2, 20)


def test_readme_own_problem_example_runs(capsys):
    """The "Your own problem" block, verbatim but for fewer steps (the README's 400 take ~20 s)."""
    block = [b for b in BLOCKS if "class Cart(gymnasium.Env)" in b]
    assert len(block) == 1, "README has no 'Your own problem' example"
    code = block[0]
    assert "steps=400" in code
    namespace = {}
    exec(compile(code.replace("steps=400", "steps=120"), "README.md", "exec"), namespace)
    result = namespace["result"]
    assert len(result.mpcs) == 4 and result.history.stage_cost.shape == (4, 120)
    assert np.isfinite(result.history.stage_cost).all()
    assert result.mpcs[0].problem.nx == 2 and "->" in capsys.readouterr().out


def test_ci_runs_the_readme_test_command():
    commands = re.findall(r"```bash\n(.*?)```", README, flags=re.S)
    test_cmd = [c.strip() for c in commands if "pytest" in c]
    assert test_cmd, "README names no test command"
    ci = open(os.path.join(ROOT, ".ci", "run")).read()
    assert test_cmd[0] in ci
    main_cmd = [c.strip() for c in commands if "experiments.compare" in c and "pip install" in c]
    assert main_cmd, "README names no main-job command"
