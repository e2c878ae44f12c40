"""Per-sample Jacobians: J_Q of the MPC's values and J_f of its model, with respect to theta.

Two routes to J_Q (they agree to solver precision, see the tests):

- ``"lagrangian"``: at a KKT point ``(z*, lam*)`` of the QP, ``dV/dtheta = dL/dtheta (z*, lam*, theta)``
  with ``L = objective + lam^T (G z - h)`` (the envelope / Lagrangian sensitivity theorem). One
  backward through the QP builder with per-sample parameter copies; nothing goes back through the solver.
- ``"autograd"``: per-sample parameter copies ``(n, p)``, a differentiable solve, and one backward of
  ``values.sum()`` (each sample's value depends on its own copy only, so the gradient rows are J_Q).
"""
from __future__ import annotations

from typing import Optional, Tuple

import torch
from torch import Tensor

from .qp import MPCConfig, build_qp, predict
from .solvers import SolverSettings, solve

JACOBIAN_METHODS = ("lagrangian", "autograd")


def value_jacobian(theta: Tensor, state: Tensor, action: Optional[Tensor], config: MPCConfig,
                   backend: str = "active", settings: Optional[SolverSettings] = None,
                   method: str = "lagrangian", differentiate: str = "polish",
                   warm_start: Optional[Tensor] = None):
    """Values and per-sample Jacobian of V(s) (``action=None``) or Q(s, a).

    Args:
        theta: ``(n, p)``, one parameter set per sample (not modified).
        state: ``(n, 2)``; action: ``(n, 1)`` or None.
        warm_start: ``(n, m)`` bool active-set guess for backend ``"active"`` (ignored by the others).
    Returns:
        ``(values (n,), J (n, p), result)``; values and J are detached. Rows of samples whose solve
        failed are still returned; check ``result.status``.
    """
    from .mpc import mpc_result, solve_mpc  # circular import at module level
    if method not in JACOBIAN_METHODS:
        raise ValueError(f"unknown Jacobian method {method!r}; valid methods: {list(JACOBIAN_METHODS)}")
    th = theta.detach().clone().requires_grad_(True)
    state = state.detach()
    action = None if action is None else action.detach()
    with torch.enable_grad():
        if method == "autograd":
            res = solve_mpc(th, state, action, config, backend, settings, differentiate, warm_start)
            (J,) = torch.autograd.grad(res.value.sum(), th)
        else:
            # one build serves both: the backends read the QP data without autograd, and the
            # Lagrangian at their primal-dual point is differentiated through the same data
            qp = build_qp(th, state, action, config)
            sol = solve(qp, backend, settings, differentiable=False, warm_start=warm_start)
            with torch.no_grad():
                res = mpc_result(qp, sol, config)
            L = qp.lagrangian(sol.u.detach(), sol.sigma.detach(), sol.lam.detach())
            (J,) = torch.autograd.grad(L.sum(), th)
    return res.value.detach(), J.detach(), res


def _predict_one(theta: Tensor, x: Tensor, u: Tensor) -> Tensor:
    return predict(theta, x.unsqueeze(0), u.unsqueeze(0))[0]


def model_jacobian(theta: Tensor, x: Tensor, u: Tensor) -> Tuple[Tensor, Tensor]:
    """The model's predictions and their Jacobian with respect to theta, by autograd.

    Args:
        theta: ``(n, p)`` one parameter set per transition; x: ``(n, 2)``; u: ``(n, 1)``.
    Returns:
        ``(f (n, 2), J_f (n, 2, p))``. J_f is zero outside the model entries (A, B, b) because the
        model does not depend on the other parameters, not because of a mask.
    """
    theta, x, u = theta.detach(), x.detach(), u.detach()
    J = torch.func.vmap(torch.func.jacrev(_predict_one))(theta, x, u)
    return predict(theta, x, u), J
