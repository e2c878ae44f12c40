"""The claims table: paired differences over seeds, verdicts, halves, and its command line."""
import numpy as np
import pytest

from experiments import claims
from torch_rlmpc.learning.history import History


def _history(runs, cost_of, T=600):
    """A History whose stage cost of run (sc, st, seed) is ``cost_of(sc, st, seed)`` at every step."""
    R = len(runs)
    cost = np.stack([np.full(T, cost_of(*r), dtype=float) for r in runs])
    z = np.zeros((R, T))
    return History(stage_cost=cost, td_abs=cost.copy(), param_error=cost.copy(), model_residual=z, dq_norm=z,
                   df_norm=z, step_norm=z, states=np.zeros((R, T + 1, 2)), actions=np.zeros((R, T, 1)),
                   solver_failures=np.zeros(R, int), rejected_steps=np.zeros(R, int), theta=np.zeros((R, 3)),
                   rollbacks=np.zeros(R, int), terminated_at=np.full(R, -1))


def _runs(strategies=("rl", "sum", "nullspace"), seeds=range(8)):
    return [(sc, st, sd) for sc in ("nominal", "poor") for st in strategies for sd in seeds]


def test_verdicts_follow_the_interval_of_the_paired_difference():
    noise = {sd: 0.01 * ((sd * 7) % 5) for sd in range(8)}       # the seed's common noise cancels in pairs

    def cost(sc, st, sd):
        return {"rl": 1.0, "sum": 2.0, "nullspace": 1.0 + (0.3 if sd % 2 else -0.3)}[st] + noise[sd]
    runs = _runs()
    h = _history(runs, cost)
    for i, (sc, st, sd) in enumerate(runs):
        if (sc, st) == ("nominal", "rl"):
            h.stage_cost[i, -100:] += 1.0 + noise[sd]                # the baseline ends above its start
    rows = {(r["claim"].scenario, r["claim"].strategy, r["claim"].metric, r["claim"].paper): r
            for r in claims.evaluate(runs, h)}
    worse = rows[("poor", "sum", "cost_early", "poor: better initial convergence of the cost (t = 500)")]
    assert worse["verdict"] == "does not hold" and worse["n"] == 8
    assert worse["mean"] == pytest.approx(1.0) and worse["half"] == pytest.approx(0.0, abs=1e-12)
    assert [v for *_, v in worse["halves"]] == ["does not hold", "does not hold"]
    assert [(a, b) for a, b, _ in worse["halves"]] == [(0, 3), (4, 7)]
    better = rows[("poor", "sum", "param_error", "poor: a significantly lower parameter error than the baseline")]
    assert better["verdict"] == "does not hold"
    mixed = rows[("poor", "nullspace", "cost", "poor: also better final cost than the baseline")]
    assert mixed["verdict"] == "inconclusive"
    exception = rows[("poor", "nullspace", "param_error",
                      "poor: no significant improvement of the parameter error (the exceptions)")]
    assert exception["verdict"] == "holds"                         # no significant improvement: as claimed
    learns = rows[("nominal", "rl", "cost", "the baseline learns (its cost falls)")]
    assert learns["verdict"] == "does not hold"
    assert not any(r["claim"].strategy in ("svd", "parallel") for r in rows.values())   # not in the study
    text = claims.markdown(list(rows.values()))
    assert "**holds**" in text and "seeds 0-3" in text and "seeds 4-7" in text
    ended_worse = rows[("nominal", "sum", "cost", "nominal: ends worse than the baseline")]
    assert ended_worse["verdict"] == "does not hold"   # sum 2 + n against the baseline's 2 + 2n: cheaper


def test_lost_runs_leave_their_seed_out():
    runs = _runs(("rl", "sum"), range(4))
    h = _history(runs, lambda sc, st, sd: 1.0 if st == "rl" else 0.5)
    h.terminated_at[runs.index(("nominal", "sum", 2))] = 10
    r = next(r for r in claims.evaluate(runs, h) if r["claim"].scenario == "nominal" and r["claim"].strategy == "sum"
             and r["claim"].metric == "cost")
    assert r["n"] == 3


def test_command_line_writes_the_table_and_refuses_a_folder_without_history(tmp_path, capsys):
    runs = _runs(("rl", "svd"), range(4))
    h = _history(runs, lambda sc, st, sd: 1.0 + sd if st == "rl" else 0.5 + sd)
    arrays = {k: v for k, v in vars(h).items() if v is not None}     # as the study writes it
    arrays["runs"] = np.array([f"{a},{b},{c}" for a, b, c in runs])
    np.savez_compressed(tmp_path / "history.npz", **arrays)
    assert claims.main([str(tmp_path)]) == 0
    assert "singular value" in (tmp_path / "claims.md").read_text()
    with pytest.raises(SystemExit) as exc:
        claims.main([str(tmp_path / "nowhere")])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no history.npz" in err[0]
