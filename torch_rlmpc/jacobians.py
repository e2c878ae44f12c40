"""Per-sample Jacobians: J_Q of the MPC's values and J_f of its model, with respect to theta.

Two routes to J_Q (they agree to solver precision, see the tests):

- ``"lagrangian"`` (the default): at a KKT point ``(z*, lam*)`` of the QP, ``dV/dtheta = dL/dtheta
  (z*, lam*, theta)`` with ``L = objective + lam' (G z - h)`` (the envelope / Lagrangian sensitivity
  theorem), written out by the costates of the uncondensed problem
  (:func:`torch_rlmpc.qp.sensitivity.lagrangian_jacobian`, one function for the batched torch path and
  the small path's numpy arrays); no autograd at all.
- ``"autograd"``: per-sample parameter copies ``(n, p)``, a differentiable solve, and one backward of
  ``values.sum()`` (each sample's value depends on its own copy only, so the gradient rows are J_Q):
  the independent oracle of the first.

Rows of samples that are not OK are NaN in both routes (their status and reason say why).
"""
from __future__ import annotations

from typing import Optional, Tuple, Union

import torch
from torch import Tensor

from torch_rlmpc.qp import small
from torch_rlmpc.qp.condensed import inputs_of, predict, trajectory_of
from torch_rlmpc.qp.sensitivity import lagrangian_jacobian
from torch_rlmpc.qp.small_qp import consts
from torch_rlmpc.solvers.registry import Backend, get_backend, solve
from torch_rlmpc.solve import COMPUTE_DTYPE, build_checked, compute_dtype, host_result, mpc_result, solve_mpc
from torch_rlmpc.qp.kkt import SolveStatus
from torch_rlmpc.problem import LinearMPCProblem

JACOBIAN_METHODS = ("lagrangian", "autograd")


def value_jacobian(theta: Tensor, state: Tensor, action: Optional[Tensor], problem: LinearMPCProblem,
                   backend: Union[str, Backend] = "active", method: str = "lagrangian",
                   differentiate: str = "polish", warm_start: Optional[Tensor] = None,
                   small_batch: Optional[bool] = None):
    """Values and per-sample Jacobian of V(s) (``action=None``) or Q(s, a).

    Args:
        theta: ``(n, p)``, one parameter set per sample (not modified; float64 or float32).
        state: ``(n, nx)``; action: ``(n, nu)`` or None.
        warm_start: ``(n, m)`` bool active-set guess (used by warm-startable backends).
        small_batch: as in :func:`~torch_rlmpc.solve.solve_mpc`: None picks the path (a small
            CPU batch with the ``"lagrangian"`` method goes to :mod:`torch_rlmpc.qp.small`, whose J_Q
            is the same function on numpy arrays), False forces torch.
    Returns:
        ``(values (n,), J (n, p), result)``; values and J are detached, in theta's dtype. Rows of
        samples that are not OK are NaN in J (values NaN where FAILED); check ``result.status``.
    """
    if method not in JACOBIAN_METHODS:
        raise ValueError(f"unknown Jacobian method {method!r}; valid methods: {list(JACOBIAN_METHODS)}")
    be = get_backend(backend)
    if method == "lagrangian" and small.routes_small(theta.shape[0], theta.device, be, problem, False, small_batch):
        compute_dtype(theta.dtype)
        out = value_jacobian_small(theta, state, action, problem, be, warm_start)
        if out is not None:
            return out
    out_dtype = theta.dtype
    th = theta.detach().to(COMPUTE_DTYPE)
    state = state.detach().to(COMPUTE_DTYPE)
    action = None if action is None else action.detach().to(COMPUTE_DTYPE)
    if method == "autograd":
        # a backward needs inference mode off and normal tensors (under torch.inference_mode() the
        # solve would record nothing and J would read zero): clones, as under torch.no_grad()
        with torch.inference_mode(False), torch.enable_grad():
            th = th.clone().requires_grad_(True)
            state = state.clone()
            action = None if action is None else action.clone()
            res = solve_mpc(th, state, action, problem, be, differentiate, warm_start, small_batch=False)
            if res.value.requires_grad:
                (J,) = torch.autograd.grad(res.value.sum(), th, allow_unused=True)
            else:
                J = None
        J = torch.zeros_like(th) if J is None else J
    else:
        with torch.no_grad():
            qp, reason, _, _, _ = build_checked(th, state, action, problem, needs_grad=False)
            sol = solve(qp, be, differentiable=False, warm_start=warm_start, reason=reason)
            res = mpc_result(qp, sol, problem)
            J = lagrangian_jacobian(th, qp.trajectory(sol.u), qp.inputs(sol.u), sol.lam,
                                    consts(problem, action is not None))
    ok = (res.status == int(SolveStatus.OK)).unsqueeze(-1)
    J = torch.where(ok, J.detach(), torch.full_like(J, float("nan")))
    value = res.value.detach()
    if out_dtype != COMPUTE_DTYPE:
        value, J = value.to(out_dtype), J.to(out_dtype)
        if method == "lagrangian":
            res = mpc_result(res.qp, res.solution, problem, out_dtype)
    return value, J, res


def model_jacobian(theta: Tensor, x: Tensor, u: Tensor, problem: LinearMPCProblem) -> Tuple[Tensor, Tensor]:
    """The model's predictions and their Jacobian with respect to theta.

    Args:
        theta: ``(n, p)`` one parameter set per transition; x: ``(n, nx)``; u: ``(n, nu)``.
    Returns:
        ``(f (n, nx), J_f (n, nx, p))``. J_f is the model's exact derivative, written out (it is
        affine in (A, B, b): ``df_j/dA_jk = x_k``, ``df_j/dB_jk = u_k``, ``df_j/db_j = 1``) and zero
        outside (A, B, b), where the model does not depend on theta; tests check it against
        ``vmap(jacrev(predict))``.
    """
    theta, x, u = theta.detach(), x.detach(), u.detach()
    n, nx, nu = x.shape[0], problem.nx, problem.nu
    sl = problem.param_slices
    J = theta.new_zeros(n, nx, problem.num_params)
    eye = torch.eye(nx, dtype=theta.dtype, device=theta.device)
    a0, b0, c0 = sl["A"].start, sl["B"].start, sl["b"].start
    J[:, :, a0:a0 + nx * nx] = (eye[None, :, :, None] * x.to(theta.dtype)[:, None, None, :]).reshape(n, nx, nx * nx)
    J[:, :, b0:b0 + nx * nu] = (eye[None, :, :, None] * u.to(theta.dtype)[:, None, None, :]).reshape(n, nx, nx * nu)
    J[:, :, c0:c0 + nx] = eye
    return predict(theta, x, u, problem), J


def model_jacobian_autograd(theta: Tensor, x: Tensor, u: Tensor, problem: LinearMPCProblem) -> Tensor:
    """``J_f (n, nx, p)`` by ``vmap(jacrev(predict))``: the oracle of :func:`model_jacobian`."""
    theta, x, u = theta.detach(), x.detach(), u.detach()

    def one(th, xi, ui):
        return predict(th, xi.unsqueeze(0), ui.unsqueeze(0), problem)[0]
    return torch.func.vmap(torch.func.jacrev(one))(theta, x, u)


def value_jacobian_small(theta: Tensor, state: Tensor, action: Optional[Tensor], problem: LinearMPCProblem,
                         backend, warm_start: Optional[Tensor] = None):
    """The small-batch path of :func:`torch_rlmpc.jacobians.value_jacobian` (the Lagrangian route).

    Args:
        theta: ``(n, p)``; state: ``(n, nx)``; action: ``(n, nu)`` or None; warm_start: ``(n, m)`` bool or None.
    Returns:
        ``(values (n,), J (n, p), result)`` as the torch route gives them, or None when the batch
        needs the torch path.
    """
    out = small.solve_host(theta, state, action, problem, backend, warm_start)
    if out is None:
        return None
    qp, sol = out
    lam = small.canonical_duals(qp, sol.lam)                          # (n, m): the result's and J's
    result = host_result(qp, sol, torch.float64, lam)
    x, inputs = trajectory_of(qp.c, qp.Tfull, sol.u), inputs_of(sol.u, qp.action, qp.k.nu)
    J = torch.from_numpy(lagrangian_jacobian(qp.theta, x, inputs, lam, qp.k))
    value = result.value
    if theta.dtype != torch.float64:
        value, J = value.to(theta.dtype), J.to(theta.dtype)
        result = host_result(qp, sol, theta.dtype, lam)
    return value, J, result
