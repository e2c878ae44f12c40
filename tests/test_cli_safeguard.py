"""The study CLIs' safeguard flags: --safeguard, --consistency-tol and --bounds (parsed, checked
before any file, taken into the config; the case study's own bounds when --bounds is not given)."""
import os

import pytest

from experiments import compare, sensitivity
from experiments.cases import get_case
from experiments.study.cli import bounds_text, bounds_value

from .test_cli_boundary import TINY, _keep_pytest_sigterm, refused  # noqa: F401  (the fixture is autouse)


def _config(argv, tmp_path):
    return compare.parse([*TINY, *argv, "--out", str(tmp_path / "o")])[1]


def test_bounds_spec_grammar():
    assert bounds_value("B>=0") == {"B": (0.0, None)}
    assert bounds_value(" B[1,0] <= 2 , B>=0,B<=3, b[0]>=-1e-2") == {"B[1,0]": (None, 2.0), "B": (0.0, 3.0),
                                                                    "b[0]": (-0.01, None)}
    assert bounds_value("none") == {} and bounds_value("NONE") == {}
    for text in ("B>=0", "B[1,0]<=2,B>=0,B<=3,b[0]>=-0.01", "none"):     # bounds_text writes what bounds_value reads
        assert bounds_value(bounds_text(bounds_value(text))) == bounds_value(text)
    assert bounds_text(None) == "none" and bounds_text({"B": (0.0, None)}) == "B>=0"


def test_flags_reach_the_config(tmp_path):
    assert _config(["--bounds", "B>=0,b[1]<=0.5"], tmp_path).bounds == {"B": (0.0, None), "b[1]": (None, 0.5)}
    assert _config(["--bounds", "none"], tmp_path).bounds is None
    assert _config([], tmp_path).bounds == get_case("paper").bounds          # the case study's own
    cfg = _config(["--safeguard", "none"], tmp_path)
    assert cfg.safeguard == "none"
    cfg = _config(["--consistency-tol", "0.5"], tmp_path)
    assert cfg.safeguard == "consistent" and cfg.consistency_tol == 0.5


@pytest.mark.parametrize("argv, needle", [
    (["--bounds", "B>=x"], "invalid number 'x'"),
    (["--bounds", "B=0"], "invalid bound 'B=0'"),
    (["--bounds", "Z>=0"], "'Z', which is no parameter"),
    (["--bounds", "S>=0"], "S cannot be bounded"),
    (["--bounds", "B>=1,B<=0"], "low <= high"),
    (["--bounds", "B<=-1"], "outside its bounds"),               # the nominal model's B[0,0] = 0.0312
    (["--safeguard", "strict"], "safeguard must be one of"),
    (["--consistency-tol", "-1"], "consistency_tol must be"),
    (["--safeguard", "none", "--consistency-tol", "0.5"], "--consistency-tol 0.5 is unused with --safeguard none"),
])
def test_bad_safeguard_flags_are_one_line_before_any_file(argv, needle, tmp_path, capsys):
    out = str(tmp_path / "o")
    line = refused(compare.parse, [*TINY, *argv, "--out", out], capsys)
    assert needle in line, line
    assert not os.path.exists(out)


def test_sensitivity_takes_the_same_flags(tmp_path, capsys):
    line = refused(sensitivity.main, ["--grid", "batch_size=5", *TINY, "--bounds", "Z>=0", "--out", str(tmp_path / "o")],
                   capsys)
    assert "'Z', which is no parameter" in line


def test_resume_compares_bounds_as_bounds():
    import argparse
    from experiments.study.checkpoints import resume_plan
    from torch_rlmpc import TrainerConfig
    from dataclasses import asdict
    ck = {"study": {"runs": [["poor", "rl", 0]], "case": "paper", "x0": [0.0, 0.15]}, "t": 10,
          "config": asdict(TrainerConfig(steps=20, bounds={"B": (0.0, None)}))}
    args = argparse.Namespace(bounds={"B": (0.0, None)}, steps=20, log_every=10)
    assert resume_plan(args, {"bounds"}, [ck])[0].bounds == {"B": (0.0, None)}   # the same: taken
    args.bounds = {}
    with pytest.raises(ValueError, match=r"--bounds none \(checkpoint: B>=0\)"):
        resume_plan(args, {"bounds"}, [ck])
    ck["config"]["bounds"] = None                                  # --bounds none is the checkpoint's None
    assert resume_plan(args, {"bounds"}, [ck])[0].bounds is None
