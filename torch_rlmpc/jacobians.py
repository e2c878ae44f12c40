"""Per-sample Jacobians: J_Q of the MPC's values and J_f of its model, with respect to theta.

Two routes to J_Q (they agree to solver precision, see the tests):

- ``"lagrangian"``: at a KKT point ``(z*, lam*)`` of the QP, ``dV/dtheta = dL/dtheta (z*, lam*, theta)``
  with ``L = objective + lam' (G z - h)`` (the envelope / Lagrangian sensitivity theorem). One
  backward through the QP builder with per-sample parameter copies; nothing goes back through the solver.
- ``"autograd"``: per-sample parameter copies ``(n, p)``, a differentiable solve, and one backward of
  ``values.sum()`` (each sample's value depends on its own copy only, so the gradient rows are J_Q).
"""
from __future__ import annotations

from typing import Optional, Tuple, Union

import torch
from torch import Tensor

from .backends import Backend, solve
from .functional import mpc_result, solve_mpc
from .problem import LinearMPCProblem
from .qp import build_qp, predict

JACOBIAN_METHODS = ("lagrangian", "autograd")


def value_jacobian(theta: Tensor, state: Tensor, action: Optional[Tensor], problem: LinearMPCProblem,
                   backend: Union[str, Backend] = "active", method: str = "lagrangian",
                   differentiate: str = "polish", warm_start: Optional[Tensor] = None):
    """Values and per-sample Jacobian of V(s) (``action=None``) or Q(s, a).

    Args:
        theta: ``(n, p)``, one parameter set per sample (not modified).
        state: ``(n, nx)``; action: ``(n, nu)`` or None.
        warm_start: ``(n, m)`` bool active-set guess (used by warm-startable backends).
    Returns:
        ``(values (n,), J (n, p), result)``; values and J are detached. Rows of samples whose solve
        failed are still returned; check ``result.status``.
    """
    if method not in JACOBIAN_METHODS:
        raise ValueError(f"unknown Jacobian method {method!r}; valid methods: {list(JACOBIAN_METHODS)}")
    th = theta.detach().clone().requires_grad_(True)
    state = state.detach()
    action = None if action is None else action.detach()
    with torch.enable_grad():
        if method == "autograd":
            res = solve_mpc(th, state, action, problem, backend, differentiate, warm_start)
            (J,) = torch.autograd.grad(res.value.sum(), th)
        else:
            # one build serves both: the backends read the QP data without autograd, and the
            # Lagrangian at their primal-dual point is differentiated through the same data
            qp = build_qp(th, state, action, problem)
            sol = solve(qp, backend, differentiable=False, warm_start=warm_start)
            with torch.no_grad():
                res = mpc_result(qp, sol, problem)
            L = qp.lagrangian(sol.u.detach(), sol.sigma.detach(), sol.lam.detach())
            (J,) = torch.autograd.grad(L.sum(), th)
    return res.value.detach(), J.detach(), res


def model_jacobian(theta: Tensor, x: Tensor, u: Tensor, problem: LinearMPCProblem) -> Tuple[Tensor, Tensor]:
    """The model's predictions and their Jacobian with respect to theta, by autograd.

    Args:
        theta: ``(n, p)`` one parameter set per transition; x: ``(n, nx)``; u: ``(n, nu)``.
    Returns:
        ``(f (n, nx), J_f (n, nx, p))``. J_f is zero outside the model entries (A, B, b) because the
        model does not depend on the other parameters, not because of a mask.
    """
    theta, x, u = theta.detach(), x.detach(), u.detach()

    def one(th, xi, ui):
        return predict(th, xi.unsqueeze(0), ui.unsqueeze(0), problem)[0]
    J = torch.func.vmap(torch.func.jacrev(one))(theta, x, u)
    return predict(theta, x, u, problem), J
