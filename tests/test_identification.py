"""experiments.identification: each run's final model beside the least-squares fit of its own PEM
window, against numpy's least squares on the replayed transitions (the oracle)."""
import json
import os
import subprocess
import sys

import numpy as np

from experiments.study.identification import identification_rows, identification_table
from torch_rlmpc.cases import paper
from torch_rlmpc.learning.history import History

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _history(R=3, T=60, lost_at=(-1, -1, 25), seed=0):
    """A history of R runs of the paper's plant under random inputs; run i is lost at step
    ``lost_at[i]`` (its states after that are garbage the replay must not read)."""
    rng = np.random.default_rng(seed)
    A, B, b = paper.true_model()
    S = np.zeros((R, T + 1, 2))
    U = rng.uniform(-1, 1, (R, T, 1))
    S[:, 0] = rng.uniform(-0.5, 0.5, (R, 2))
    for t in range(T):
        noise = np.stack([rng.uniform(paper.DISTURBANCE_LOW, paper.DISTURBANCE_HIGH, R), np.zeros(R)], -1)
        S[:, t + 1] = S[:, t] @ A.T + U[:, t] @ B.T + noise
    term = np.asarray(lost_at, dtype=np.int64)
    for i, k in enumerate(term):
        if k >= 0:
            S[i, k + 1:] = 1e6 * rng.standard_normal((T - k, 2))
            U[i, k:] = 1e6
    p = paper.PROBLEM.num_params
    theta = rng.standard_normal((R, p))
    z = np.zeros((R, T))
    hist = History(stage_cost=z, td_abs=z, param_error=z, model_residual=z, dq_norm=z, df_norm=z, step_norm=z,
                   states=S, actions=U, solver_failures=np.zeros(R, np.int64), rejected_steps=np.zeros(R, np.int64),
                   theta=theta, rollbacks=np.zeros(R, np.int64), terminated_at=term)
    return hist


def test_rows_match_least_squares_on_the_transitions_each_run_kept():
    memory = 40.0
    hist = _history()
    runs = [("poor", "svd", 0), ("poor", "svd", 1), ("nominal", "rl", 0)]
    rows = identification_rows(runs, hist, paper.PROBLEM, paper.true_model(), memory)
    truth = np.concatenate([m.ravel() for m in paper.true_model()])
    ms = paper.PROBLEM.model_slice
    T = hist.actions.shape[1]
    for i, row in enumerate(rows):
        k = hist.terminated_at[i]
        n = T if k < 0 else k               # a lost run's window holds its transitions up to the loss
        w = np.sqrt((1 - 1 / memory) ** np.arange(n - 1, -1, -1))[:, None]
        Z = np.concatenate([hist.states[i, :n], hist.actions[i, :n], np.ones((n, 1))], axis=1) * w
        W, *_ = np.linalg.lstsq(Z, hist.states[i, 1:n + 1] * w, rcond=None)      # (d, nx): full rank here
        fit = np.concatenate([W[:2].T.ravel(), W[2:3].T.ravel(), W[3]])          # (A, B, b) as theta orders them
        model = hist.theta[i, ms]
        assert (row["scenario"], row["strategy"], row["seed"]) == runs[i]
        np.testing.assert_allclose(row["model_error"], np.linalg.norm(model - truth), rtol=1e-12)
        np.testing.assert_allclose(row["fit_error"], np.linalg.norm(fit - truth), rtol=1e-7, atol=1e-10)
        np.testing.assert_allclose(row["model_fit"], np.linalg.norm(model - fit), rtol=1e-7, atol=1e-10)
        np.testing.assert_allclose(row["information"], np.linalg.eigvalsh(Z.T @ Z)[0], rtol=1e-7)
    text = identification_table(rows)
    assert text.count("\n") == 4 and "| poor | svd | 2 |" in text and "| nominal | rl | 1 |" in text


def _study(folder, argv, hist, runs):
    os.makedirs(folder)
    with open(os.path.join(folder, "study.json"), "w") as fh:
        json.dump({"written_by": "torch_rlmpc experiments", "kind": "compare", "argv": argv}, fh)
    arrays = {k: v for k, v in vars(hist).items() if v is not None}
    arrays["runs"] = np.array([",".join(map(str, r)) for r in runs])
    np.savez_compressed(os.path.join(folder, "history.npz"), **arrays)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "experiments.identification", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)


def test_cli_reads_the_memory_from_the_study_and_refuses_a_nonlinear_case(tmp_path):
    hist = _history(R=2, lost_at=(-1, -1))
    runs = [("poor", "svd", 0), ("poor", "svd", 1)]
    _study(str(tmp_path / "a"), ["--seeds", "2", "--pem-memory", "40"], hist, runs)
    r = _cli(str(tmp_path / "a"))
    assert r.returncode == 0, r.stderr
    rows = identification_rows(runs, hist, paper.PROBLEM, paper.true_model(), 40.0)
    assert "PEM memory 40;" in r.stdout and identification_table(rows) in r.stdout
    with open(tmp_path / "a" / "identification.md") as fh:
        assert fh.read() == r.stdout
    _study(str(tmp_path / "b"), ["--problem", "pendulum"], hist, runs)
    r = _cli(str(tmp_path / "b"))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "not linear" in r.stderr
    r = _cli(str(tmp_path / "a"), "--problem", "pointmass")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--problem" in r.stderr
    r = _cli(str(tmp_path / "a"), "--pem-memory", "0.5")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--pem-memory" in r.stderr
    r = _cli(str(tmp_path / "missing"))
    assert r.returncode == 2 and "no history.npz" in r.stderr
