"""Bad input at the study CLIs' boundary: every option checked before anything is written to --out,
one line and exit status 2 for each refusal, --overwrite only of the same kind of study, no
silently unused option, and every run counted (lost or diverged) when its final cost is NaN.

Most cases call the CLIs' parse/main in this process (fast); the few that must show "no traceback"
from a real interpreter run a subprocess."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from experiments import benchmark, compare, sensitivity
from experiments.cases import RunSpec
from experiments.study.checks import unused_options
from experiments.study.cli import StudyError
from experiments.study.outdir import MARKER, check_out, folder_kind, prepare_out
from experiments.study.report import markdown_summary, summary_rows
from torch_rlmpc import STRATEGIES, TrainerConfig

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ["--steps", "20", "--seeds", "1", "--strategies", "rl", "--scenarios", "nominal", "--workers", "1",
        "--no-progress"]


@pytest.fixture(autouse=True)
def _keep_pytest_sigterm(monkeypatch):
    for mod in (compare, sensitivity):
        monkeypatch.setattr(mod, "sigterm_as_interrupt", lambda: None)


def refused(fn, argv, capsys):
    """Run ``fn(argv)``; it must exit 2 with one stderr line. Returns that line."""
    with pytest.raises(SystemExit) as exc:
        fn(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 2 and len(err) == 1 and "error:" in err[0], err
    return err[0]


def tree(path):
    return sorted(os.path.relpath(os.path.join(r, f), path) for r, ds, fs in os.walk(path) for f in fs + ds)


# ---- --x0 -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("x0,problem,needle", [
    (["1e200", "0"], "paper", "far outside"),
    (["0", "1e3"], "paper", "far outside"),
    (["-1e6", "0"], "paper", "far outside"),        # x_1 has no lower corner: the magnitude bounds it
    (["inf", "0"], "paper", "finite numbers"),
    (["nan", "0"], "paper", "finite numbers"),
    (["0", "0", "0"], "paper", "2 finite numbers"),
    (["0", "0"], "pointmass", "4 finite numbers"),
    (["0", "0", "1e9", "0"], "pointmass", "far outside"),
])
def test_absurd_x0_is_refused_before_any_file(x0, problem, needle, tmp_path, capsys):
    out = str(tmp_path / "o")
    line = refused(compare.parse, [*TINY, "--problem", problem, "--x0", *x0, "--out", out], capsys)
    assert needle in line and "--x0" in line
    assert not os.path.exists(out)


def test_a_sane_x0_is_taken(tmp_path):
    args, *_ = compare.parse([*TINY, "--x0", "-0.5", "0.9", "--out", str(tmp_path / "o")])
    assert args.x0 == (-0.5, 0.9)


# ---- NaN final costs are counted ------------------------------------------------------------------
def _history(costs, terminated_at):
    from torch_rlmpc.learning.history import History
    costs = np.asarray(costs, dtype=float)
    R, T = costs.shape
    z = np.zeros((R, T))
    return History(stage_cost=costs, td_abs=z, param_error=z + 1.0, model_residual=z, dq_norm=z, df_norm=z,
                   step_norm=z, states=np.zeros((R, T + 1, 2)), actions=np.zeros((R, T, 1)),
                   solver_failures=np.zeros(R, int), rejected_steps=np.zeros(R, int), theta=np.zeros((R, 1)),
                   rollbacks=np.zeros(R, int), terminated_at=np.asarray(terminated_at))


def test_a_nan_final_cost_counts_as_diverged_never_neither():
    T = 200
    ok = np.full(T, 0.5)
    nan_tail = ok.copy()
    nan_tail[150:] = np.nan           # costs overflowed: not lost (the plant did not say terminated)
    inf_tail = ok.copy()
    inf_tail[190:] = np.inf
    all_nan = ok.copy()
    all_nan[90:] = np.nan             # the final 100-step average itself is NaN
    lost = ok.copy()
    lost[120:] = np.nan               # lost at 120: counted as lost, not also as diverged
    runs = [RunSpec("nominal", "rl", k) for k in range(5)]
    rows = summary_rows(runs, _history([ok, nan_tail, inf_tail, all_nan, lost], [-1, -1, -1, -1, 120]),
                                10.0)
    assert [r["diverged"] for r in rows] == [0, 1, 1, 1, 0]
    assert [r["lost_at_step"] for r in rows] == [-1, -1, -1, -1, 120]
    assert np.isnan(rows[3]["final_cost_ma100"])
    for r in rows:
        assert r["lost_at_step"] >= 0 or r["diverged"] or np.isfinite(r["final_cost_ma100"])
    md = markdown_summary(rows, "# t")
    line = next(ln for ln in md.splitlines() if ln.startswith("| rl |"))
    assert line.rstrip(" |").split(" | ")[-3:-1] == ["1", "3"]      # runs lost, diverged


# ---- --out ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("out", ["", "   "])
def test_an_empty_out_is_refused(out, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert "names no folder" in refused(compare.parse, [*TINY, "--out", out], capsys)
    assert "names no folder" in refused(sensitivity.main, ["--grid", "batch_size=5", *TINY, "--out", out], capsys)
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("make,out,needle", [
    ("file", "afile", "is not a folder"),
    ("file", "afile/sub", "is a file, not a folder"),
    (None, "/dev/null", "is not a folder"),
    ("foreign", "foreign", "not empty"),
])
def test_odd_out_paths_are_one_line(make, out, needle, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    if make == "file":
        (tmp_path / "afile").write_text("x")
    if make == "foreign":
        (tmp_path / "foreign").mkdir()
        (tmp_path / "foreign" / "thesis.tex").write_text("x")
    before = tree(str(tmp_path))
    assert needle in refused(compare.parse, [*TINY, "--out", out], capsys)
    assert tree(str(tmp_path)) == before


def test_benchmark_refuses_an_empty_json_path(capsys):
    assert "names no file" in refused(benchmark.main, ["--smoke", "--json", ""], capsys)


# ---- --overwrite of another kind of folder ---------------------------------------------------------
def _study_folder(path, kind, marker=True):
    os.makedirs(path)
    data = "sensitivity.csv" if kind == "sensitivity" else "summary.csv"
    with open(os.path.join(path, data), "w") as fh:
        fh.write("precious\n")
    if marker:
        with open(os.path.join(path, MARKER), "w") as fh:
            json.dump({"written_by": "torch_rlmpc experiments", "kind": kind, "argv": []}, fh)


@pytest.mark.parametrize("marker", [True, False])
def test_sensitivity_overwrite_refuses_a_compare_study(marker, tmp_path, capsys):
    out = str(tmp_path / "cmp")
    _study_folder(out, "compare", marker)
    before = tree(out)
    line = refused(sensitivity.main, ["--grid", "batch_size=5", *TINY, "--out", out, "--overwrite"], capsys)
    assert "holds a compare study" in line and "only a sensitivity" in line
    assert tree(out) == before


@pytest.mark.parametrize("marker", [True, False])
def test_compare_overwrite_refuses_a_sensitivity_study(marker, tmp_path, capsys):
    out = str(tmp_path / "sens")
    _study_folder(out, "sensitivity", marker)
    before = tree(out)
    line = refused(compare.parse, [*TINY, "--out", out, "--overwrite"], capsys)
    assert "holds a sensitivity study" in line and "only a compare" in line
    assert tree(out) == before


@pytest.mark.parametrize("kind", ["compare", "sensitivity"])
def test_overwrite_refuses_foreign_and_unknown_kinds(kind, tmp_path, capsys):
    foreign = str(tmp_path / "f")
    os.makedirs(foreign)
    open(os.path.join(foreign, "notes.txt"), "w").close()
    odd = str(tmp_path / "odd")
    _study_folder(odd, "pulls")          # a study marker of a kind that neither CLI writes
    for out, needle in ((foreign, "no study wrote"), (odd, "holds a pulls study")):
        with pytest.raises(SystemExit):
            check_out("t", out, True, kind)
        assert needle in capsys.readouterr().err
    assert folder_kind(foreign) is None and folder_kind(odd) == "pulls"


@pytest.mark.parametrize("kind", ["compare", "sensitivity"])
def test_overwrite_replaces_a_folder_of_its_own_kind(kind, tmp_path):
    out = str(tmp_path / "s")
    _study_folder(out, kind)
    prepare_out("t", out, True, kind, ["--x"])
    assert os.listdir(out) == [MARKER]
    assert json.load(open(os.path.join(out, MARKER)))["kind"] == kind


# ---- options the library would check only once the study runs ---------------------------------------
@pytest.mark.parametrize("fn,argv,needle", [
    (compare.parse, ["--strategies", "svd", "--svd-k", "1000"], "svd_k must be an integer in [0, 20]"),
    (compare.parse, ["--strategies", "svd", "--svd-k", "21"], "svd_k must be an integer in [0, 20]"),
    (compare.parse, ["--problem", "pointmass", "--strategies", "svd", "--svd-k", "1000"], "svd_k must be"),
    (sensitivity.main, ["--grid", "batch_size=5", "--strategies", "svd", "--svd-k", "1000"], "svd_k must be"),
    (sensitivity.main, ["--grid", "svd_k=1,1000", "--strategies", "svd"], "--grid setting svd_k=1000"),
    (sensitivity.main, ["--grid", "batch_size=5,0"], "--grid setting batch_size=0"),
])
def test_late_checked_options_are_refused_before_any_file(fn, argv, needle, tmp_path, capsys):
    out = str(tmp_path / "o")
    line = refused(fn, [*_with_strategies(argv), "--out", out], capsys)
    assert needle in line
    assert not os.path.exists(out)
    if fn is compare.parse and "1000" in argv:      # the corrected command then goes into the same --out
        fixed = [a if a != "1000" else "5" for a in argv]
        compare.parse([*_with_strategies(fixed), "--out", out])
        assert not os.path.exists(out)             # parse writes nothing; main prepares --out


# ---- options that the study would not use ------------------------------------------------------------
def _with_strategies(argv):
    """TINY with argv, whose --strategies (if any) replaces TINY's."""
    base = list(TINY)
    if "--strategies" in argv:
        i = base.index("--strategies")
        del base[i:i + 2]
    return [*base, *argv]



UNUSED = [
    (["--exploration", "none", "--exploration-scale", "0.5"], "--exploration-scale 0.5 is unused"),
    (["--exploration", "gaussian"], "adds no noise"),
    (["--svd-k", "3"], "only by the svd strategy"),
    (["--svd-rtol", "0.1"], "only by the svd strategy"),
    (["--strategies", "svd", "--svd-k", "3", "--svd-rtol", "0.1"], "unused when --svd-k is given"),
    (["--null-rtol", "1e-3"], "the hierarchical and nullspace strategies"),
    (["--hier-lambda", "2"], "only by the hierarchical strategy"),
    (["--pem-data", "batch", "--pem-memory", "100"], "--pem-data batch"),
]


@pytest.mark.parametrize("argv,needle", UNUSED)
def test_unused_options_are_refused(argv, needle, tmp_path, capsys):
    out = str(tmp_path / "o")
    assert needle in refused(compare.parse, [*_with_strategies(argv), "--out", out], capsys)
    assert not os.path.exists(out)


@pytest.mark.parametrize("argv,taken", [
    (["--exploration", "gaussian", "--exploration-scale", "0.1"], {"exploration": "gaussian", "exploration_scale": 0.1}),
    (["--strategies", "svd", "--svd-k", "3"], {"svd_k": 3}),
    (["--strategies", "svd", "--svd-rtol", "0.1"], {"svd_rtol": 0.1}),
    (["--strategies", "nullspace", "--null-rtol", "1e-3"], {"null_rtol": 1e-3}),
    (["--strategies", "hierarchical", "--hier-lambda", "2", "--null-rtol", "1e-4"], {"hier_lambda": 2.0, "null_rtol": 1e-4}),
    (["--pem-data", "window", "--pem-memory", "100"], {"pem_data": "window", "pem_memory": 100.0}),
])
def test_used_options_are_taken(argv, taken, tmp_path):
    """The study's config holds each given value, and a strategy option reaches the strategy that runs."""
    args, config, strategies, _, _ = compare.parse([*_with_strategies(argv), "--out", str(tmp_path / "o")])
    assert {k: getattr(config, k) for k in taken} == taken
    assert {getattr(config, k) for k in taken} != {getattr(TrainerConfig(), k) for k in taken}   # not the defaults
    for k, v in taken.items():
        if k in config.strategy_options():           # a strategy option: one of the study's strategies takes it
            assert any(k in STRATEGIES[st].options for st in strategies), k
            assert config.strategy_options()[k] == v


def test_unused_rules_cover_the_grid(tmp_path, capsys):
    line = refused(sensitivity.main, ["--grid", "exploration_scale=0.1,0.2", *TINY, "--out", str(tmp_path / "o")],
                   capsys)
    assert "--grid setting exploration_scale=0.1" in line and "unused with --exploration none" in line
    line = refused(sensitivity.main, ["--grid", "exploration=gaussian,uniform", *TINY, "--out", str(tmp_path / "o")],
                   capsys)
    assert "--grid setting exploration=gaussian" in line and "adds no noise" in line
    assert not os.path.exists(str(tmp_path / "o"))
    assert unused_options({"exploration_scale"}, TrainerConfig(exploration="uniform", exploration_scale=0.1),
                          ["rl"]) == []


# ---- every expected exception of a running study is one line ----------------------------------------
@pytest.mark.parametrize("exc", [ValueError("bad value"), TypeError("bad type"), StudyError("worker 0 failed"),
                                 OSError(28, "No space left on device", "/x/summary.csv")])
def test_main_reports_expected_exceptions_in_one_line(exc, tmp_path, monkeypatch, capsys):
    def boom(*a, **k):
        raise exc
    monkeypatch.setattr(compare, "run_study", boom)
    line = refused(compare.main, [*TINY, "--out", str(tmp_path / "o")], capsys)
    assert line.startswith("experiments.compare: error:")


# ---- no traceback from a real interpreter -------------------------------------------------------------
RAY_AUTO_FAILS = """
import runpy, sys
import ray
def init(*a, **k):   # what ray.init(address="auto") raises when no Ray instance runs on this machine
    raise ConnectionError("Could not find any running Ray instance. Please specify the one to connect to.")
ray.init, ray.is_initialized = init, lambda: False
sys.argv = ["experiments.compare", *sys.argv[1:]]
runpy.run_module("experiments.compare", run_name="__main__")
"""


def test_ray_auto_without_a_cluster_is_one_line_and_writes_nothing(tmp_path):
    # `python -m experiments.compare`: the module runs as __main__ (the case that showed a traceback);
    # ray.init is made to fail as it does with no cluster, so no cluster on this machine is touched
    pytest.importorskip("ray")
    out = str(tmp_path / "o")
    r = subprocess.run([sys.executable, "-c", RAY_AUTO_FAILS, "--engine", "ray", "--ray-address", "auto", *TINY,
                        "--out", out], cwd=ROOT, capture_output=True, text=True, timeout=120)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert len(lines) == 1 and "could not start or connect to the Ray cluster at 'auto'" in lines[0], r.stderr
    assert not os.path.exists(out)


# ---- issue 31: --resume '', --checkpoint-every past the last step, Ctrl-C during the imports --------
@pytest.mark.parametrize("resume", ["", "  "])
def test_an_empty_resume_is_refused_not_a_fresh_study(resume, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    line = refused(compare.main, [*TINY, "--resume", resume, "--out", "o"], capsys)
    assert "error: --resume" in line and "names no checkpoint" in line
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("every", ["21", "100"])
def test_checkpoint_every_past_the_last_step_is_refused(every, tmp_path, capsys):
    out = str(tmp_path / "o")
    line = refused(compare.parse, [*TINY, "--checkpoint-every", every, "--out", out], capsys)
    assert f"--checkpoint-every {every} is past the study's last step (--steps 20)" in line
    assert not os.path.exists(out)


@pytest.mark.parametrize("every", ["0", "20", "7"])
def test_checkpoint_every_up_to_the_last_step_or_never_is_taken(every, tmp_path):
    args = compare.parse([*TINY, "--checkpoint-every", every, "--out", str(tmp_path / "o")])[0]
    assert args.checkpoint_every == int(every)


@pytest.mark.parametrize("module,extra", [("compare", []), ("sensitivity", ["--grid", "batch_size=5"])])
def test_ctrl_c_during_the_imports_is_one_line_without_a_traceback(module, extra, tmp_path):
    import signal
    import time
    out = str(tmp_path / "o")
    proc = subprocess.Popen([sys.executable, "-m", f"experiments.{module}", *extra, *TINY, "--out", out], cwd=ROOT,
                            stderr=subprocess.PIPE, text=True)
    time.sleep(1.0)                                 # its imports take some seconds (torch, the library)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 2 and "Traceback" not in err, err
    assert err.strip().splitlines() == [f"experiments.{module}: error: interrupted"], err
    assert not os.path.exists(out)
