"""Shared fixtures and the exact QP oracle of the tests."""
import os
import sys

import numpy as np
import pytest
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from torch_rlmpc import ParametricMPC
from torch_rlmpc.mpc import project_psd
from torch_rlmpc.cases import paper  # noqa: E402
from torch_rlmpc.cases.paper import PaperPlant  # noqa: E402

quadprog = pytest.importorskip("quadprog")

# The tests' QPs are tiny (batches of 1-1000 problems of 10-30 variables): one intra-op thread is
# fastest, and on a loaded machine a second thread makes each small LAPACK call ~1000x slower
# (measured: cholesky_ex of a (10, 10, 10) batch 6 ms with 2 threads, 6 us with 1).
torch.set_num_threads(1)

# ---- the two tiers: `python -m pytest -q -m "not slow"` while working, everything in CI ----------

SLOW_MODULES = {"test_ray_engine.py"}
"""Modules that start Ray: slow as a whole."""
SLOW_FIXTURES = {"studies", "study", "runs", "tensorboard_app", "tiny_study", "batch", "crafted", "ray_session"}
"""Module fixtures that run studies in subprocesses: every test that uses one is slow."""
SLOW_TESTS = {
    "test_cli_resume_gives_a_byte_identical_summary_and_runs_are_deterministic",   # two subprocess studies
    "test_atomic_writer_survives_a_kill",                                           # kills a writer process
    "test_sensitivity_writes_a_row_per_setting_and_run",                            # a sensitivity study
    "test_benchmark_quick_writes_the_headline_json",                                # the benchmark
    "test_pointmass_study_runs_from_the_cli",                                       # a point-mass study
    "test_2_and_5_a_full_disk_is_one_line_naming_the_file_and_leaves_no_temp_file",
}
"""Single tests that run a study, a benchmark or a process of their own."""
TIER = {"quick": False}
"""Set from the marker expression: ``-m "not slow"`` runs the quick tier (fewer property examples)."""


def pytest_configure(config):
    TIER["quick"] = "not slow" in (config.getoption("markexpr", default="") or "")


def pytest_collection_modifyitems(config, items):
    slow = pytest.mark.slow
    for item in items:
        name = getattr(item, "originalname", None) or item.name
        if (item.path.name in SLOW_MODULES or name in SLOW_TESTS
                or SLOW_FIXTURES.intersection(getattr(item, "fixturenames", ()))):
            item.add_marker(slow)


def examples(full: int) -> int:
    """A property test's number of examples: ``full`` in the full tier, an eighth (at least 4) in the
    quick tier, where the property tests still run every module's checks on fewer draws."""
    return max(4, full // 8) if TIER["quick"] else full


PROBLEM = paper.PROBLEM
"""The paper's MPC problem (N = 10, nx = 2, nu = 1): every test here that needs no other size uses it."""


def exact_qp(Hd, qd, Gd, hd):
    """Exact solution of min 1/2 z'Hz + q'z s.t. Gz <= h, one problem (numpy arrays).

    quadprog (a dual active-set method) finds the active set; the KKT system on that set is then
    solved exactly, and the result is checked (primal feasibility, dual signs, stationarity), so the
    oracle does not inherit quadprog's own rounding.
    Returns (z, lam) with lam the duals of all rows.
    """
    sol = quadprog.solve_qp(Hd, -qd, -Gd.T, -hd)
    act = np.array(sorted(i - 1 for i in sol[5] if i > 0), dtype=int)
    nz, m = Hd.shape[0], Gd.shape[0]
    GA = Gd[act]
    K = np.block([[Hd, GA.T], [GA, np.zeros((len(act), len(act)))]])
    rhs = np.concatenate([-qd, hd[act]])
    x = np.linalg.solve(K, rhs)
    z, lamA = x[:nz], x[nz:]
    lam = np.zeros(m)
    lam[act] = lamA
    scale = 1 + np.abs(qd).max() + np.abs(hd).max()
    assert (Gd @ z - hd).max() <= 1e-9 * scale, "oracle: infeasible"
    assert lam.min() >= -1e-9 * scale, "oracle: negative dual"
    assert np.abs(Hd @ z + qd + Gd.T @ lam).max() <= 1e-9 * scale, "oracle: not stationary"
    return z, lam


def exact_values(qp):
    """Exact optimal values (n,) and primal solutions (n, nz) of a batch of structured QPs (numpy oracle)."""
    Hd, qd, Gd, hd = (t.detach().numpy() for t in qp.dense())
    const = qp.const.detach().numpy()
    vals, zs = [], []
    for i in range(Hd.shape[0]):
        z, _ = exact_qp(Hd[i], qd[i], Gd[i], hd[i])
        vals.append(0.5 * z @ Hd[i] @ z + qd[i] @ z + const[i])
        zs.append(z)
    return np.array(vals), np.array(zs)


def random_states(n, seed, violate=True):
    """States in [-0.1, 1.1] x [-1.1, 1.1] (some outside the bounds) or strictly inside them."""
    g = torch.Generator().manual_seed(seed)
    if violate:
        lo, hi = torch.tensor([-0.1, -1.1]), torch.tensor([1.1, 1.1])
    else:
        lo, hi = torch.tensor([0.05, -0.9]), torch.tensor([0.95, 0.9])
    return (torch.rand(n, 2, generator=g, dtype=torch.float64) * (hi - lo) + lo)


def random_actions(n, seed):
    g = torch.Generator().manual_seed(seed + 1000)
    return torch.rand(n, 1, generator=g, dtype=torch.float64) * 2 - 1


def scenario_theta(scenario="nominal"):
    """The paper's initial theta ``(p,)`` of a scenario (its (A, B), S from the DARE, the rest 0)."""
    return ParametricMPC(scenario).theta().detach().clone()


def perturbed_theta(seed):
    """The nominal theta with random, moderate changes of every parameter (S stays PSD)."""
    g = torch.Generator().manual_seed(seed)
    P = {k: v.clone() for k, v in PROBLEM.unflatten(scenario_theta("nominal")).items()}
    P = {k: v + 0.05 * torch.randn(v.shape, generator=g, dtype=torch.float64) for k, v in P.items()}
    P["S"] = project_psd(P["S"], 0.1)
    return PROBLEM.flatten(P)


def make_trainer(runs, config=None, envs=None, **kwargs):
    """A Trainer of the paper's problem for ``runs``, a list of ``(scenario, strategy, seed)``.

    Run r starts from ``scenario_theta(scenario)`` on its own ``PaperPlant()`` (or ``envs[r]``), with
    the true model given for the parameter error.
    """
    from torch_rlmpc import Trainer
    theta = torch.stack([scenario_theta(sc) for sc, _, _ in runs])
    envs = [PaperPlant() for _ in runs] if envs is None else envs
    kwargs.setdefault("true_model", paper.true_model())
    return Trainer(PROBLEM, theta, envs, [st for _, st, _ in runs], [sd for _, _, sd in runs], config, **kwargs)
