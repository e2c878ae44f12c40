"""The two regularised Gauss-Newton steps of the paper (its eqs. for Delta theta_Q and Delta theta_f).

    dQ = (J_Q^T J_Q + lambda_Q I)^-1 J_Q^T delta,     delta_t = Lbar_t + gamma V(s_{t+1}) - Q(s_t, a_t)
    df = (J_f^T J_f + lambda_f I)^-1 J_f^T e,         e = stacked (x_{t+1} - f_theta(x_t, u_t))

Both are Gauss-Newton steps for the least-squares losses psi = ||delta||^2 (target held fixed) and
phi = ||e||^2: for a residual r(theta) = y - g(theta) with Jacobian J = dg/dtheta, the step d that
minimises ||r - J d||^2 + lambda ||d||^2 is (J^T J + lambda I)^-1 J^T r. Leading dimensions are
batch (run) dimensions.
"""
from __future__ import annotations

import torch
from torch import Tensor


def gauss_newton_step(J: Tensor, r: Tensor, lam: float) -> Tensor:
    """Regularised Gauss-Newton step ``(J^T J + lam I)^-1 J^T r``.

    Args:
        J: ``(..., M, p)`` Jacobian of the model of the data.
        r: ``(..., M)`` residuals (data minus model).
        lam: ``>= 0`` regulariser (with 0, J must have full column rank).
    Returns:
        ``(..., p)``; NaN where the regularised Hessian could not be factorised (e.g. overflowing
        Jacobians), so that callers can reject that step instead of failing.
    """
    if not lam >= 0:
        raise ValueError(f"the regulariser lambda must be >= 0, got {lam!r}")
    p = J.shape[-1]
    JT = J.transpose(-1, -2)
    Hm = JT @ J + lam * torch.eye(p, dtype=J.dtype, device=J.device)
    sol, info = torch.linalg.solve_ex(Hm, JT @ r.unsqueeze(-1))
    sol = sol.squeeze(-1)
    bad = (info != 0).unsqueeze(-1)
    return torch.where(bad, torch.full_like(sol, float("nan")), sol) if bool(bad.any()) else sol


def td_errors(cost: Tensor, v_next: Tensor, q: Tensor, gamma: float) -> Tensor:
    """TD errors ``delta = cost + gamma V(s') - Q(s, a)`` with the target held fixed: ``(..., B)``."""
    return cost + gamma * v_next.detach() - q


def model_residuals(x_next: Tensor, f: Tensor) -> Tensor:
    """Stacked prediction errors ``e = x_{t+1} - f_theta(x_t, u_t)``: ``(..., B, 2) -> (..., 2B)``."""
    return (x_next - f).flatten(-2)
