"""Sensitivities of the SQP's solution: J_Q as the parameter derivative of the nonlinear Lagrangian.

At a converged primal-dual point ``(x, u, sigma; lam, nu)`` the envelope theorem gives
``dV/dtheta = dL/dtheta`` with the point held fixed (:func:`torch_rlmpc.sqp.nlp.lagrangian`: the
cost's parameters, the bound offsets through the rows' duals, the model's parameters through the
costates); likewise ``dV/ds = nu_0`` and ``dQ/da``. Nothing goes back through the SQP iterations
or the QP solver. Two uses:

- :func:`attach_value`: the value with that derivative attached for autograd (``backward()`` of a
  loss of V or Q reaches theta, s and a); the value itself is J at the point, bit for bit.
- :func:`value_jacobian`: per-sample rows ``J_Q (n, p)`` by one backward of ``L.sum()`` with
  per-sample parameter copies.

Only first derivatives of the values: the actions and trajectories carry no gradient (their
derivative needs the implicit function theorem on the exact-Hessian KKT system; not built yet).
Rows of samples that are not OK are NaN in J_Q; their values carry no gradient.
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

from torch_rlmpc.qp.status import SolveStatus
from torch_rlmpc.sqp.layout import ThetaLayout
from torch_rlmpc.sqp.loop import SQPOutcome
from torch_rlmpc.sqp.nlp import lagrangian
from torch_rlmpc.transforms import transform_active


def _safe(outcome: SQPOutcome):
    """The primal-dual point with the samples that are not OK replaced by zeros (no NaN in a backward)."""
    ok = outcome.status == int(SolveStatus.OK)
    p = outcome.point

    def z(t):
        return torch.where(ok.view(-1, *([1] * (t.dim() - 1))), t, torch.zeros_like(t))
    return ok, type(p)(X=z(p.X), U=z(p.U), sigma=z(p.sigma)), z(outcome.lam), z(outcome.nu)


def attach_value(layout: ThetaLayout, theta: Tensor, state: Tensor, action: Optional[Tensor],
                 outcome: SQPOutcome) -> Tensor:
    """``(n,)`` the values of ``outcome`` with ``dV/d(theta, s, a)`` attached where OK (straight-through:
    ``J + (L - L.detach())``)."""
    ok, point, lam, nu = _safe(outcome)
    L = lagrangian(layout, theta, state, action, point, lam, nu)
    live = outcome.value + (L - L.detach())
    return torch.where(ok, live, outcome.value)


def value_jacobian(layout: ThetaLayout, theta: Tensor, state: Tensor, action: Optional[Tensor],
                   outcome: SQPOutcome) -> Tensor:
    """``J_Q (n, p)``: ``dL/dtheta`` per sample at the outcome's point (NaN rows where not OK).

    It takes one backward, so it runs with inference mode off and on normal clones of its inputs:
    under ``torch.inference_mode()`` (or given tensors made there) J is the same as under
    ``torch.no_grad()``; nothing of the caller's is recorded. Inside a ``torch.func`` transform the
    same backward is taken by ``torch.func.grad`` (J carries no derivative there either)."""
    if transform_active():
        # inside a torch.func transform requires_grad_ is refused: the same derivative by torch.func.grad
        ok, point, lam, nu = _safe(outcome)
        state = state.detach().clone()
        action = None if action is None else action.detach().clone()
        # per-sample copies (a clone: a shared theta's expanded rows would be read as one parameter set)
        J = torch.func.grad(lambda t: lagrangian(layout, t, state, action, point, lam, nu).sum())(theta.detach().clone())
        return torch.where(ok.unsqueeze(-1), J, torch.full_like(J, float("nan")))
    with torch.inference_mode(False), torch.enable_grad():
        th = theta.detach().clone().requires_grad_(True)
        state = state.detach().clone()
        action = None if action is None else action.detach().clone()
        ok, point, lam, nu = _safe(outcome)          # torch.where: normal tensors even of inference ones
        L = lagrangian(layout, th, state, action, point, lam, nu)
        (J,) = torch.autograd.grad(L.sum(), th, allow_unused=True)
    J = torch.zeros_like(th) if J is None else J
    return torch.where(ok.unsqueeze(-1), J, torch.full_like(J, float("nan")))
