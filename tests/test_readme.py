"""The README's commands and its code example stay true."""
import os
import re

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
README = open(os.path.join(ROOT, "README.md")).read()


def test_readme_python_example_runs():
    blocks = re.findall(r"```python\n(.*?)```", README, flags=re.S)
    assert blocks, "README has no python example"
    namespace = {}
    exec(compile(blocks[0], "README.md", "exec"), namespace)
    res = namespace["res"]
    assert res.value.shape == (2,) and res.action.shape == (2, 1)
    assert namespace["J_Q"].shape == (2, 20)


def test_ci_runs_the_readme_test_command():
    commands = re.findall(r"```bash\n(.*?)```", README, flags=re.S)
    test_cmd = [c.strip() for c in commands if "pytest" in c]
    assert test_cmd, "README names no test command"
    ci = open(os.path.join(ROOT, ".ci", "run")).read()
    assert test_cmd[0] in ci
    main_cmd = [c.strip() for c in commands if "experiments.compare" in c and "pip install" in c]
    assert main_cmd, "README names no main-job command"
