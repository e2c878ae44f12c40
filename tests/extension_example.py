"""A strategy and a QP backend of a user's own, registered from outside the package.

``tests/conftest.py`` imports this module, so every test that runs over the registries (the
strategies of test_combine.py, the backends of test_mpc.py, test_active_set.py,
test_general_problems.py and test_layer_trust.py) runs these too; ``tests/test_extension.py`` runs
them through ``learn()`` and a study. Nothing in ``torch_rlmpc`` or ``experiments`` names them.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch

from torch_rlmpc import Backend, gauss_newton_step, register_backend, register_strategy
from torch_rlmpc.qp.kkt import QPSolution, active_mask, normalise, relative_residual, solve_reduced, status_of

try:
    import quadprog
except ImportError:           # an optional solver: without it the backend is not registered
    quadprog = None


def capped(J_Q, delta, J_f, e, *, alpha, beta, lambda_q, lambda_f, ratio=1.0):
    """``alpha dQ + c beta df``, the PEM part shortened (``c <= 1``) to at most ``ratio`` times the RL part's length."""
    dQ = alpha * gauss_newton_step(J_Q, delta, lambda_q)
    df = beta * gauss_newton_step(J_f, e, lambda_f)
    n_q, n_f = dQ.norm(dim=-1, keepdim=True), df.norm(dim=-1, keepdim=True)
    c = torch.clamp(ratio * n_q / n_f.clamp(min=1e-300), max=1.0)
    return dQ + c * df


CAPPED = register_strategy("capped", capped, options={"ratio": 1.0})


@dataclass
class QuadprogBackend(Backend):
    """quadprog's dual active-set method (Goldfarb-Idnani) one QP at a time, then the exact solve on its active set."""

    name: ClassVar[str] = "quadprog"

    def _solve(self, qp, warm_start=None):
        Hd, qd, Gd, hd = (t.detach().cpu().numpy() for t in qp.dense())
        n = Hd.shape[0]
        z, lam = np.zeros((n, qp.nz)), np.zeros(hd.shape)
        found = np.zeros(n, dtype=bool)
        for i in range(n):
            try:
                sol = quadprog.solve_qp(Hd[i], -qd[i], -Gd[i].T, -hd[i])
            except ValueError:      # quadprog's "matrix G is not positive definite" or an inconsistent set
                continue
            z[i], lam[i], found[i] = sol[0], np.maximum(sol[4], 0.0), True
        dev, dt = qp.H.device, qp.H.dtype
        uu, ss = qp.split(torch.as_tensor(z, dtype=dt, device=dev))
        mask = normalise(qp, active_mask(qp, uu, ss, qp.full_duals(torch.as_tensor(lam, dtype=dt, device=dev))))
        u, sigma, lam_full, ok, well = solve_reduced(qp, mask)
        residual = relative_residual(qp, u, sigma, lam_full)
        found = torch.as_tensor(found, device=dev)
        return QPSolution(u=u, sigma=sigma, lam=lam_full, residual=residual, iterations=0,
                          status=status_of(residual, self.accept_tol, ~(found & ok)), mask=mask,
                          exact=found & ok & well)


if quadprog is not None:
    register_backend(QuadprogBackend)
