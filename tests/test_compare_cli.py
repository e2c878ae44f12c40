"""Smoke test of the study's command line on a tiny budget, and its argument errors."""
import csv
import math
import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_cli(*args, module="experiments.compare"):
    return subprocess.run([sys.executable, "-m", module, *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=600)


@pytest.fixture(scope="module")
def tiny_study(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("study") / "out")
    proc = run_cli("--steps", "30", "--seeds", "1", "--strategies", "rl,nullspace", "--batch-size", "5",
                   "--log-every", "10", "--out", out, "--no-progress")
    assert proc.returncode == 0, proc.stderr
    return out


@pytest.mark.slow
def test_summary_csv_has_every_run_with_finite_numbers(tiny_study):
    with open(os.path.join(tiny_study, "summary.csv")) as fh:
        rows = list(csv.DictReader(fh))
    header = open(os.path.join(tiny_study, "summary.csv")).readline().strip().split(",")
    assert header[:7] == ["scenario", "strategy", "seed", "final_cost_ma100", "final_param_error",
                          "final_td_ma100", "solver_failures"]
    assert {(r["scenario"], r["strategy"], r["seed"]) for r in rows} == {
        (sc, st, "0") for sc in ("nominal", "poor") for st in ("rl", "nullspace")}
    for r in rows:
        for k in ("final_cost_ma100", "final_param_error", "final_td_ma100"):
            assert math.isfinite(float(r[k])), (k, r)
    md = open(os.path.join(tiny_study, "summary.md")).read()
    assert "nominal" in md and "nullspace" in md


@pytest.mark.slow
def test_figures_and_event_files_exist(tiny_study):
    figs = sorted(os.listdir(os.path.join(tiny_study, "figures")))
    for k in range(1, 7):
        assert any(f.startswith(f"fig{k}_") and f.endswith(".png") for f in figs), figs
    for sc in ("nominal", "poor"):
        for st in ("rl", "nullspace"):
            d = os.path.join(tiny_study, sc, st, "seed0")
            assert any(f.startswith("events.out.tfevents") for f in os.listdir(d)), d
    assert any(f.startswith("events.out.tfevents") for f in figs)


@pytest.mark.slow
def test_existing_out_is_not_overwritten(tiny_study):
    before = open(os.path.join(tiny_study, "summary.csv")).read()
    proc = run_cli("--steps", "5", "--out", tiny_study, "--no-progress")
    assert proc.returncode != 0
    assert "--overwrite" in proc.stderr and "Traceback" not in proc.stderr
    assert open(os.path.join(tiny_study, "summary.csv")).read() == before


@pytest.mark.parametrize("args,needle", [
    (["--strategies", "rl,bogus"], "valid choices"),
    (["--scenarios", "terrible"], "valid choices"),
    (["--steps", "0"], "steps"),
    (["--seeds", "0"], "seeds"),
    (["--batch-size", "-2"], "batch_size"),
    (["--alpha", "-1"], "alpha"),
    (["--lambda-q", "-0.5"], "lambda_q"),
    (["--backend", "mosek"], "valid backends"),
    (["--exploration", "softmax"], "exploration"),
    (["--device", "tpu"], "device"),
])
def test_bad_arguments_fail_cleanly(args, needle, tmp_path):
    proc = run_cli(*args, "--out", str(tmp_path / "x"), "--no-progress")
    assert proc.returncode == 2
    assert needle in proc.stderr
    assert "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert not os.path.exists(tmp_path / "x")


def test_help_lists_every_hyperparameter():
    proc = run_cli("--help")
    assert proc.returncode == 0
    for flag in ("--steps", "--seeds", "--strategies", "--scenarios", "--out", "--device", "--overwrite",
                 "--alpha", "--beta", "--lambda-q", "--lambda-f", "--batch-size", "--update-every",
                 "--exploration", "--exploration-scale", "--max-step-norm", "--fault-rate", "--workers",
                 "--backend", "--guard-low", "--guard-high", "--guard-cost-factor", "--problem", "--x0"):
        assert flag in proc.stdout, flag


@pytest.mark.slow
def test_sensitivity_writes_a_row_per_setting_and_run(tmp_path):
    out = str(tmp_path / "sens")
    proc = run_cli("--grid", "batch_size=3,6", "--steps", "12", "--strategies", "rl,svd", "--scenarios", "poor",
                   "--out", out, "--no-progress", module="experiments.sensitivity")
    assert proc.returncode == 0, proc.stderr
    with open(os.path.join(out, "sensitivity.csv")) as fh:
        rows = list(csv.DictReader(fh))
    assert sorted((r["batch_size"], r["strategy"]) for r in rows) == [("3", "rl"), ("3", "svd"), ("6", "rl"), ("6", "svd")]
    assert all(math.isfinite(float(r["final_param_error"])) for r in rows)
    assert os.path.isfile(os.path.join(out, "figures", "sensitivity_poor.png"))
    bad = run_cli("--grid", "learning_rate=1,2", "--out", str(tmp_path / "bad"), module="experiments.sensitivity")
    assert bad.returncode == 2 and "valid names" in bad.stderr and "Traceback" not in bad.stderr


def test_shards_cover_the_runs_in_order_and_histories_merge_back():
    from experiments.cases import RunSpec, get_case
    from experiments.study.shards import merge_histories, shard_bounds
    from torch_rlmpc.learning.trainer import Trainer, TrainerConfig
    case = get_case("paper")

    def Trainer_(specs, cfg):
        theta = np.stack([case.initial_theta(r.scenario).numpy() for r in specs])
        return Trainer(case.problem, theta, [case.make_env(case.x0) for _ in specs], [r.strategy for r in specs],
                       [r.seed for r in specs], cfg, true_model=case.true_model)
    for n, w in ((140, 2), (5, 2), (3, 8), (1, 1)):
        b = shard_bounds(n, w)
        assert sorted(k for r in b for k in r) == list(range(n)) and len(b) == min(n, w)
        assert max(map(len, b)) - min(map(len, b)) <= 1
    runs = [RunSpec("nominal", "rl", 0), RunSpec("poor", "sum", 1), RunSpec("poor", "svd", 2)]
    cfg = TrainerConfig(steps=12)
    whole = Trainer_(runs, cfg).run(12)
    bounds = shard_bounds(3, 2)                          # [[0, 2], [1]]
    parts = [Trainer_([runs[k] for k in idx], cfg).run(12) for idx in bounds]
    merged = merge_histories(parts, bounds)
    np.testing.assert_allclose(merged.states, whole.states, rtol=0, atol=1e-9)
    np.testing.assert_allclose(merged.stage_cost, whole.stage_cost, rtol=0, atol=1e-9)
    assert merged.terminated_at.tolist() == whole.terminated_at.tolist()


@pytest.mark.slow
def test_benchmark_quick_writes_the_headline_json(tmp_path):
    import json
    path = str(tmp_path / "bench.json")
    # --smoke: the benchmark's code paths at tiny sizes (its numbers mean nothing; no timing is asserted)
    proc = run_cli("--smoke", "--backends", "active", "--json", path, module="experiments.benchmark")
    assert proc.returncode == 0, proc.stderr
    data = json.load(open(path))
    smoke_R = "ms_per_run_step_R14"         # --smoke stops at R = 14; --quick and the full run report R = 140
    for key in ("policy_ms_batch1", "ms_per_step_R1", smoke_R, "us_per_qp", "daqp_us_per_qp", "ms_per_run_step",
                "study_ms_per_run_step"):
        assert key in data and math.isfinite(data[key]) and data[key] > 0, key
    assert data["backend"] == "active" and data["device"] == "cpu"
    assert "| active | 256 |" in proc.stdout and "DAQP C solver looped" in proc.stdout
    assert "| paper | 1 |" in proc.stdout and "| pointmass | 1 |" in proc.stdout
    assert "A default-study block (14 runs" in proc.stdout
    bad = run_cli("--backends", "nope", module="experiments.benchmark")
    assert bad.returncode == 2 and "unknown backend 'nope'" in bad.stderr and "Traceback" not in bad.stderr


@pytest.mark.slow
def test_pointmass_study_runs_from_the_cli(tmp_path):
    out = str(tmp_path / "pm")
    proc = run_cli("--problem", "pointmass", "--steps", "25", "--seeds", "1", "--strategies", "rl,svd",
                   "--batch-size", "5", "--out", out, "--no-progress")
    assert proc.returncode == 0, proc.stderr
    with open(os.path.join(out, "summary.csv")) as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 4 and all(math.isfinite(float(r["final_param_error"])) for r in rows)
    assert "point mass" in open(os.path.join(out, "summary.md")).read()
    assert os.path.isfile(os.path.join(out, "figures", "fig1_baseline.png"))


@pytest.mark.slow
def test_pendulum_study_runs_from_the_cli(tmp_path):
    """The nonlinear case study (a NonlinearMPC learned by every part of the study's machinery)."""
    out = str(tmp_path / "pend")
    proc = run_cli("--problem", "pendulum", "--steps", "25", "--seeds", "1", "--strategies", "rl,svd",
                   "--batch-size", "5", "--out", out, "--no-progress")
    assert proc.returncode == 0, proc.stderr
    with open(os.path.join(out, "summary.csv")) as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 4 and all(math.isfinite(float(r["final_param_error"])) for r in rows)
    assert {r["scenario"] for r in rows} == {"nominal", "poor"}
    assert "pendulum" in open(os.path.join(out, "summary.md")).read()
    assert os.path.isfile(os.path.join(out, "figures", "fig1_baseline.png"))


@pytest.mark.parametrize("args,needle", [
    (["--problem", "moon"], "valid problems"),
    (["--problem", "pointmass", "--x0", "1", "2"], "--x0 must be 4"),
    (["--x0", "nan", "0"], "--x0 must be 2 finite"),
])
def test_bad_problem_arguments_fail_cleanly(args, needle, tmp_path):
    proc = run_cli(*args, "--out", str(tmp_path / "x"), "--no-progress")
    assert proc.returncode == 2, proc.stderr
    assert needle in proc.stderr and "Traceback" not in proc.stderr
    assert not os.path.exists(tmp_path / "x")


def test_negative_and_infinite_guard_corners_parse(tmp_path):
    out = str(tmp_path / "g")
    proc = run_cli("--steps", "6", "--seeds", "1", "--strategies", "rl", "--scenarios", "nominal", "--batch-size", "3",
                   "--guard-low", "-inf", "-1.1", "--guard-high", "1e3", "inf", "--out", out, "--no-progress")
    assert proc.returncode == 0, proc.stderr

