"""The tests' shared helpers: the paper's problem, the exact QP oracle, random data, trainers."""
import numpy as np
import pytest
import torch

from torch_rlmpc import ParametricMPC
from torch_rlmpc.mpc import project_psd
from torch_rlmpc.cases import paper
from torch_rlmpc.cases.paper import PaperPlant

TIER = {"quick": False}
"""Set by conftest.py from the marker expression: ``-m "not slow"`` runs the quick tier (fewer property examples)."""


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
    quadprog = pytest.importorskip("quadprog")      # optional: the tests that need the oracle skip without it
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
