"""Shared fixtures and the exact QP oracle of the tests."""
import numpy as np
import pytest
import torch

quadprog = pytest.importorskip("quadprog")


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
    """Exact optimal values (n,) of a batch of structured QPs (numpy oracle)."""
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
