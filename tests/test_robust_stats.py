"""The study's robust statistics (IQM with a stratified bootstrap CI, Wilson intervals, performance
profiles) and the aggregate TensorBoard runs, against computations written from their definitions."""
import math
import os

import numpy as np
import pytest

from experiments.cases import RunSpec
from experiments.study.aggregate import LAYOUT, TAGS, aggregate_series, write_aggregate_runs
from experiments.study.robust import final_costs, iqm, iqm_ci, profile, robust_table, wilson
from torch_rlmpc.learning.history import History, moving_average


def test_iqm_is_the_mean_of_the_middle_half():
    rng = np.random.default_rng(0)
    x = rng.standard_normal(40)
    s = np.sort(x)
    assert iqm(x) == pytest.approx(s[10:30].mean(), rel=1e-12)
    assert iqm(np.r_[np.ones(9), [math.inf] * 3]) == 1.0            # a quarter lost: trimmed away
    assert iqm(np.r_[np.ones(6), [math.inf] * 6]) == math.inf        # half lost: the IQM is inf


def test_iqm_ci_covers_the_point_and_stratifies():
    rng = np.random.default_rng(1)
    a, b = rng.normal(1.0, 0.1, 30), rng.normal(5.0, 0.1, 10)
    m, lo, hi = iqm_ci([a, b])
    assert lo <= m <= hi and hi - lo < 1.5
    assert m == pytest.approx(iqm(np.r_[a, b]))
    # stratified: every resample keeps 30 of a and 10 of b, so constant strata give no spread at all
    m, lo, hi = iqm_ci([np.full(30, 1.0), np.full(10, 5.0)])
    assert lo == m == hi == pytest.approx(iqm(np.r_[np.full(30, 1.0), np.full(10, 5.0)]))
    assert iqm_ci([np.array([2.0])])[0] == 2.0 and math.isnan(iqm_ci([np.array([2.0])])[1])
    assert iqm_ci([a]) == iqm_ci([a])                                # seeded: the same bytes each time


@pytest.mark.parametrize("k, n", [(0, 10), (3, 10), (10, 10), (6, 700)])
def test_wilson_matches_its_closed_form(k, n):
    z = 1.959963984540054
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    lo, hi = wilson(k, n)
    assert lo == pytest.approx(max(0.0, centre - half), abs=1e-12) and hi == pytest.approx(min(1.0, centre + half), abs=1e-12)


def test_profile_is_the_empirical_cdf_and_lost_runs_never_count():
    rows = [{"final_cost_ma100": c, "lost_at_step": lost, "diverged": 0}
            for c, lost in ((0.1, -1), (0.2, -1), (0.4, -1), (float("nan"), 1200))]
    c = final_costs(rows)
    assert c[-1] == math.inf
    np.testing.assert_array_equal(profile(c, np.array([0.05, 0.1, 0.3, 1.0, 1e9])), [0, 0.25, 0.5, 0.75, 0.75])


def test_robust_table_counts_failing_runs_with_wilson_intervals():
    rows = [{"scenario": sc, "strategy": "rl", "seed": i, "final_cost_ma100": 0.5 + i, "lost_at_step": -1,
             "diverged": int(sc == "poor" and i < 2)} for sc in ("nominal", "poor") for i in range(8)]
    rows[0]["lost_at_step"] = 10
    text = robust_table(rows, ["rl", "sum"])
    lines = {tuple(c.strip() for c in line.split("|")[1:3]): line for line in text.splitlines() if line.startswith("| ")}
    lo, hi = wilson(1, 8)
    assert f"| 1 | {1 / 8:.3f} [{lo:.3f}, {hi:.3f}] |" in lines[("nominal", "rl")]
    assert "| 2 |" in lines[("poor", "rl")] and "| 16 |" in lines[("all", "rl")] and "| 3 |" in lines[("all", "rl")]
    assert ("nominal", "sum") not in lines


def _history(R, T, seed=0):
    rng = np.random.default_rng(seed)
    z = np.zeros((R, T))
    return History(stage_cost=rng.random((R, T)), td_abs=z, param_error=rng.random((R, T)), model_residual=z,
                   dq_norm=z, df_norm=z, step_norm=z, states=np.zeros((R, T + 1, 2)), actions=np.zeros((R, T, 1)),
                   solver_failures=np.zeros(R, int), rejected_steps=np.zeros(R, int), theta=np.zeros((R, 20)),
                   rollbacks=np.zeros(R, int), terminated_at=np.array([-1, 25, -1, -1, -1, -1]))


def test_aggregate_series_are_the_statistics_over_the_seeds_not_lost():
    runs = [RunSpec(sc, st, s) for sc in ("nominal", "poor") for st in ("rl",) for s in range(3)]
    h = _history(6, 40)
    series, steps = aggregate_series(runs, h, every=10)
    np.testing.assert_array_equal(steps, [10, 20, 30, 40])
    ma = moving_average(h.stage_cost)
    nom = series[("nominal", "rl")]
    np.testing.assert_allclose(nom["aggregate/cost_ma100_mean"][:2], ma[0:3, [9, 19]].mean(0))
    # run 1 was lost at step 25: from step 30 on only runs 0 and 2 count
    np.testing.assert_allclose(nom["aggregate/cost_ma100_mean"][2:], ma[[0, 2]][:, [29, 39]].mean(0))
    np.testing.assert_allclose(series[("poor", "rl")]["aggregate/param_error_q90"],
                               np.quantile(h.param_error[3:6][:, steps - 1], 0.9, axis=0))


def test_aggregate_runs_hold_one_run_per_cell_and_the_margin_layout(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    runs = [RunSpec(sc, st, s) for sc in ("nominal", "poor") for st in ("rl", "sum") for s in range(3)]
    h = _history(12, 30, seed=2)
    h.terminated_at = -np.ones(12, dtype=int)
    dirs = write_aggregate_runs(str(tmp_path), runs, h, every=10)
    assert sorted(os.path.relpath(d, tmp_path) for d in dirs) == sorted(
        os.path.join("aggregate", sc, st) for sc in ("nominal", "poor") for st in ("rl", "sum"))
    series, _ = aggregate_series(runs, h, every=10)
    ev = EventAccumulator(os.path.join(str(tmp_path), "aggregate", "poor", "sum"))
    ev.Reload()
    assert set(ev.Tags()["scalars"]) == set(TAGS)
    got = [e.value for e in ev.Scalars("aggregate/cost_ma100_q10")]
    np.testing.assert_allclose(got, series[("poor", "sum")]["aggregate/cost_ma100_q10"], rtol=1e-6)
    from tensorboard.plugins.custom_scalar import layout_pb2
    from tensorboard.util import tensor_util
    first = EventAccumulator(dirs[0])
    first.Reload()
    layout = layout_pb2.Layout()
    layout.ParseFromString(tensor_util.make_ndarray(first.Tensors("custom_scalars__config__")[0].tensor_proto).item())
    charts = {c.title: c.margin.series[0] for cat in layout.category for c in cat.chart}
    assert set(charts) == set(next(iter(LAYOUT.values())))
    for series in charts.values():     # each margin chart: mean with its 10% and 90% quantiles
        assert series.value.endswith("_mean") and series.lower.endswith("_q10") and series.upper.endswith("_q90")
        assert {series.value, series.lower, series.upper} <= set(TAGS)


def test_versus_puts_two_studies_side_by_side(tmp_path, capsys):
    from experiments import versus
    cols = ["scenario", "strategy", "seed", "final_cost_ma100", "final_param_error", "lost_at_step", "diverged"]
    for name, rows in (("a", [("poor", "rl", 0, 20.0, 1.1, -1, 1), ("poor", "rl", 1, 0.5, 1.0, 300, 0)]),
                       ("b", [("poor", "rl", 0, 0.2, 0.9, -1, 0), ("poor", "rl", 1, 0.4, 0.7, -1, 0)])):
        os.makedirs(tmp_path / name)
        with open(tmp_path / name / "summary.csv", "w") as fh:
            fh.write(",".join(cols) + "\n" + "\n".join(",".join(map(str, r)) for r in rows) + "\n")
    assert versus.main([str(tmp_path / "a"), str(tmp_path / "b"), "--labels", "old", "new"]) == 0
    out = capsys.readouterr().out
    assert "| poor | rl | old | 2 | 1 | 2 | 20 |" in out          # run 1 lost, run 0 diverged; cost of run 0 only
    assert "| poor | rl | new | 2 | 0 | 0 | 0.3 ± " in out and "| 0.8 ± " in out
    assert "old: 1 lost and 2 failing of 2; new: 0 lost and 0 failing of 2" in out
    with pytest.raises(SystemExit) as exc:
        versus.main([str(tmp_path / "missing"), str(tmp_path / "b")])
    assert exc.value.code == 2 and "cannot read" in capsys.readouterr().err
