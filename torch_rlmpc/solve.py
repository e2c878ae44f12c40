"""The MPC as pure functions: build the QP, solve it, assemble the result (no module state).

Precision: the QP is always built and solved in float64. The condensed QPs are too ill-conditioned
for float32 arithmetic (powers of A, slack weights 1e2 against a slack ridge 1e-6: the exact active-set
solves need ~1e-12 accuracy to certify a solution), so float32 inputs are promoted, solved in float64,
and the results returned in float32 (autograd flows through both casts). half / bfloat16 are refused.
"""
from __future__ import annotations

from typing import Optional, Tuple, Union

import numpy as np
import torch
from torch import Tensor

from torch_rlmpc.qp import small
from torch_rlmpc.solvers.registry import Backend, get_backend, solve
from torch_rlmpc.qp.kkt import FailureReason, QPSolution, SolveStatus
from torch_rlmpc.problem import LinearMPCProblem
from torch_rlmpc.qp.condensed import (MPCQP, build_qp, data_finite, inputs_of, objective_of, s_psd_matrix,
                                      slacks_of, trajectory_of)
from torch_rlmpc.qp.masks import active_rows
from torch_rlmpc.qp.status import HostSolution
from torch_rlmpc.qp.small_qp import SmallQP
from torch_rlmpc.result import LazyResult, MPCResult
from torch_rlmpc.qp.tolerances import S_PSD_TOL  # noqa: F401  (functional.S_PSD_TOL, as before)
from torch_rlmpc.qp.xp import no_grad

COMPUTE_DTYPE = torch.float64
"""The dtype every QP is built and solved in."""


def compute_dtype(dtype: torch.dtype) -> torch.dtype:
    """Check a user dtype: float64 or float32 (promoted to float64 for the solve); raises TypeError else."""
    if dtype in (torch.float16, torch.bfloat16):
        raise TypeError(f"dtype {dtype} is not supported: the MPC's QPs need float64 accuracy (half precision "
                        f"cannot even represent the slack ridge 1e-6 next to the slack weights); use torch.float64, "
                        f"or torch.float32 (solved in float64 internally)")
    if dtype not in (torch.float32, torch.float64):
        raise TypeError(f"dtype must be torch.float64 or torch.float32, got {dtype}")
    return COMPUTE_DTYPE


def mpc_result(qp: MPCQP, sol: QPSolution, problem: LinearMPCProblem,
               dtype: Optional[torch.dtype] = None) -> MPCResult:
    """Assemble an :class:`MPCResult` (value, first action, trajectories, status) from a QP and its solution.

    FAILED samples get NaN results; under autograd the samples that are not OK are detached (built
    from finite placeholders first, so that no NaN reaches a backward). ``dtype``: of the results.
    """
    status = sol.status
    failed = status == int(SolveStatus.FAILED)
    any_failed = bool(failed.any())
    u, sigma = sol.u, sol.sigma
    if any_failed:
        u = torch.where(failed.unsqueeze(-1), torch.zeros_like(u), u)
        sigma = torch.where(failed.unsqueeze(-1), torch.zeros_like(sigma), sigma)
    outs = [qp.objective(u, sigma), qp.inputs(u), qp.trajectory(u), qp.slacks(sigma, problem.nx)]
    if torch.is_grad_enabled() and any(o.requires_grad for o in outs):
        ok = status == int(SolveStatus.OK)
        if not bool(ok.all()):
            outs = [torch.where(ok.view(-1, *([1] * (o.dim() - 1))), o, o.detach()) for o in outs]
    if any_failed:
        outs = [torch.where(failed.view(-1, *([1] * (o.dim() - 1))), torch.full_like(o, float("nan")), o)
                for o in outs]
    if dtype is not None and dtype != outs[0].dtype:
        outs = [o.to(dtype) for o in outs]
    value, inputs, states, slacks = outs
    residual = sol.residual if dtype is None else sol.residual.to(dtype)
    return MPCResult(value=value, action=inputs[:, 0, :], states=states, inputs=inputs, slacks=slacks,
                     status=status, residual=residual, qp=qp, solution=sol, reason=sol.reason)


def _t(a: np.ndarray, n: Optional[int] = None) -> Tensor:
    """``a (k, ...)`` as a tensor (no copy where contiguous), expanded to batch n where given."""
    t = torch.from_numpy(a if a.flags.c_contiguous else np.ascontiguousarray(a))
    return t.expand(n, *t.shape[1:]) if (n is not None and t.shape[0] != n) else t


def _ts(*arrays):
    """:func:`_t` of each array (no expansion), in one call: a list of tensors."""
    return [torch.from_numpy(a if a.flags.c_contiguous else np.ascontiguousarray(a)) for a in arrays]


def _theta_tensors(qp: SmallQP, n: int):
    """``H, T, Tfull`` as tensors of batch n (a shared theta's made once)."""
    p = qp.param
    if p is None:
        return _t(qp.H, n), _t(qp.T, n), _t(qp.Tfull, n)
    if p.tensors is None:
        p.tensors = (_t(qp.H), _t(qp.T), _t(qp.Tfull))
    return tuple(t.expand(n, *t.shape[1:]) for t in p.tensors)


def host_result(qp: SmallQP, sol: HostSolution, dtype: torch.dtype, lam: Optional[np.ndarray] = None) -> LazyResult:
    """The :class:`~torch_rlmpc.result.LazyResult` of the host path's certified solutions (every sample
    OK, batch n = ``qp.n``): :func:`mpc_result` for a :class:`~torch_rlmpc.qp.status.HostSolution`.
    ``lam (n, m)``: ``small.canonical_duals(qp, sol.lam)`` where the caller has them (made here if None).

    Action, inputs, status, residual, reason and the active set are made at once; the value, the
    predicted states, slacks, the QP and the raw solution when first read (the same tensors the
    batched path gives, made only for a caller that reads them: a controller in the loop reads the
    action and the active set)."""
    k = qp.k
    n = qp.n
    u, sigma, slack = sol.u, sol.sigma, sol.slack
    if lam is None:
        lam = small.canonical_duals(qp, sol.lam)
    active = active_rows(qp, lam, slack)
    inputs, res_t, active_t = _ts(inputs_of(u, qp.action, k.nu), sol.residual, active)
    if dtype != torch.float64:
        inputs, res_t = inputs.to(dtype), res_t.to(dtype)
    zeros_i = torch.zeros(n, dtype=torch.int64)
    # the value's own copies of u and sigma: the inputs (and the lazy slacks) tensors view them, and
    # a caller may edit those in place before it reads the value
    return LazyResult(action=inputs[:, 0, :], inputs=inputs, status=zeros_i, residual=res_t,
                      reason=zeros_i, active_cache=active_t, make=_lazy_parts,
                      args=(qp, u, sigma, lam, sol.mask, sol.residual, sol.bound, sol.iterations, sol.fallback, dtype),
                      value_make=_lazy_value, value_args=(qp.H, qp.q, k.w, k.rho, qp.const, u.copy(), sigma.copy(),
                                                          dtype))


def _lazy_value(H, q, w, rho, const, u, sigma, dtype) -> Tensor:
    """The value ``(n,)`` of a :class:`~torch_rlmpc.result.LazyResult`: :func:`~torch_rlmpc.qp.condensed.objective_of`
    of the host arrays, as a tensor of ``dtype``."""
    value = _t(objective_of(H, q, w, rho, const, u, sigma))
    return value if dtype == torch.float64 else value.to(dtype)


def _lazy_parts(qp: SmallQP, u, sigma, lam, mask, residual, bound, iters, fallback, dtype):
    """``(states (n, N+1, nx), slacks (n, N, nx), MPCQP, QPSolution)`` of a
    :class:`~torch_rlmpc.result.LazyResult`, from the host arrays ``u (n, n_u)``, ``sigma (n, m2)``,
    ``lam (n, m)`` (canonical), ``mask (n, m)``, ``residual (n,)``, ``bound (n,)``."""
    k = qp.k
    n = qp.n
    states = trajectory_of(qp.c, qp.Tfull, u)
    sl = slacks_of(sigma, k.bounded, k.N, k.nx)
    H_t, T_t, Tfull_t = _theta_tensors(qp, n)
    w_t, ub_t, lb_t = k.tensors
    tq = MPCQP(H=H_t, q=_t(qp.q), w=w_t.expand(n, -1), rho=k.rho, const=_t(qp.const), T=T_t,
               hu=_t(qp.hu), hl=_t(qp.hl), ub=ub_t, lb=lb_t, layout=k.layout, c=_t(qp.c),
               Tfull=Tfull_t, bounded=k.bounded, nu_step=k.nu,
               fixed_action=None if qp.action is None else _t(qp.action))
    # the mask may be the host path's cached normalised active set (shared by every solve that
    # reached it): the result gets its own copy, so editing it in place changes nothing else
    sol = small.qp_solution(u, sigma, lam, mask.copy(), residual, bound, iters, fallback)
    states_t, slacks_t = _t(states), _t(sl)
    if dtype != torch.float64:
        states_t, slacks_t = states_t.to(dtype), slacks_t.to(dtype)
    return states_t, slacks_t, tq, sol


def s_reason(theta: Tensor, problem: LinearMPCProblem) -> Tensor:
    """``(n,)`` int64 :class:`~torch_rlmpc.qp.kkt.FailureReason`: S_NOT_PSD where the symmetric part of S
    has an eigenvalue below ``-S_PSD_TOL max(1, |S|_max)`` (the MPC is then not convex), else NONE."""
    with no_grad():
        n, nx = theta.shape[0], problem.nx
        th = theta[:1] if (n > 1 and theta.stride(0) == 0) else theta     # one shared parameter set
        S = th.detach()[:, problem.param_slices["S"]].reshape(-1, nx, nx)
        _, info = torch.linalg.cholesky_ex(s_psd_matrix(S))
        r = (info != 0).to(torch.int64) * int(FailureReason.S_NOT_PSD)
        return r.expand(n) if r.shape[0] != n else r


def build_checked(theta: Tensor, state: Tensor, action: Optional[Tensor], problem: LinearMPCProblem,
                  needs_grad: bool) -> Tuple[MPCQP, Tensor, Tensor, Tensor, Optional[Tensor]]:
    """Build the QPs (float64) and the reasons known before solving them.

    Returns ``(qp, reason (n,), theta, state, action)`` (the float64 inputs the QP was built from).
    With ``needs_grad``, samples whose QP data overflow are rebuilt from zeros (and FAILED with
    NOT_FINITE): a backward through an overflowed build would turn their zero gradients into NaN.
    """
    compute_dtype(theta.dtype)
    cd = COMPUTE_DTYPE
    theta, state = theta.to(cd), state.to(cd)
    action = None if action is None else action.to(cd)
    qp = build_qp(theta, state, action, problem)
    reason = s_reason(theta, problem)
    if not needs_grad:
        return qp, reason, theta, state, action          # the backends' checks flag overflowed data
    with torch.no_grad():
        finite = data_finite(qp, trajectory=True)
    if not bool(finite.all()):
        reason = torch.where(finite, reason, torch.full_like(reason, int(FailureReason.NOT_FINITE)))
        if True:
            b = ~finite.unsqueeze(-1)
            theta = torch.where(b, torch.zeros_like(theta), theta)
            state = torch.where(b, torch.zeros_like(state), state)
            action = None if action is None else torch.where(b, torch.zeros_like(action), action)
            qp = build_qp(theta, state, action, problem)
    return qp, reason, theta, state, action


def solve_mpc(theta: Tensor, state: Tensor, action: Optional[Tensor], problem: LinearMPCProblem,
              backend: Union[str, Backend] = "active", differentiate: str = "polish",
              warm_start: Optional[Tensor] = None, small_batch: Optional[bool] = None, *,
              transformed: Optional[bool] = None, warm_checked: bool = False) -> MPCResult:
    """Solve a batch of MPCs (no input validation: see :class:`~torch_rlmpc.mpc.ParametricMPC`).

    Args:
        theta: ``(n, p)`` one parameter set per problem (float64, or float32: see the module docstring).
        state: ``(n, nx)``; action: ``(n, nu)`` or None (then V(s)).
        backend: a backend or its name.
        differentiate: ``"polish"`` or ``"native"`` (the backend's own backward), used when autograd
            needs the solution.
        warm_start: ``(n, m)`` bool active-set guess (used by warm-startable backends).
        small_batch: None (default) picks the path: a small CPU batch that needs no autograd, on a
            backend that declares ``small_batch``, is solved in numpy and DAQP
            (:mod:`torch_rlmpc.qp.small`; the same results), the rest in batched torch; False forces
            the torch path, True the small path wherever it is allowed (still no autograd).
        transformed: whether a ``torch.func`` transform is active, when the caller knows (None: asked
            where needed); warm_checked: the warm start's shape is checked already (by the module).
    Returns:
        :class:`MPCResult` (in theta's dtype), differentiable (through the solution of its OK samples)
        when autograd is enabled and an input requires grad. A non-PSD S or a Hessian that is not
        positive definite is FAILED (reason S_NOT_PSD / HESSIAN_NOT_PD) without being solved.
    """
    out_dtype = theta.dtype
    needs_grad = torch.is_grad_enabled() and (theta.requires_grad or state.requires_grad
                                               or (action is not None and action.requires_grad))
    be = backend if isinstance(backend, Backend) else get_backend(backend)
    if small.routes_small(theta.shape[0], theta.device, be, problem, needs_grad, small_batch):
        if out_dtype != COMPUTE_DTYPE:
            compute_dtype(out_dtype)                  # (refuses half precision)
        res = solve_small(theta, state, action, problem, be, warm_start, transformed, warm_checked)
        if res is not None:
            return res
    qp, reason, _, _, _ = build_checked(theta, state, action, problem, needs_grad)
    sol = solve(qp, be, differentiable=needs_grad, native_grad=(differentiate == "native"),
                warm_start=warm_start, reason=reason)
    return mpc_result(qp, sol, problem, None if out_dtype == COMPUTE_DTYPE else out_dtype)


def solve_small(theta: Tensor, state: Tensor, action: Optional[Tensor], problem: LinearMPCProblem, backend,
                warm_start: Optional[Tensor] = None, transformed: Optional[bool] = None, warm_checked: bool = False):
    """The small-batch path of :func:`torch_rlmpc.solve.solve_mpc` (same arguments, no autograd).

    Args:
        theta: ``(n, p)``; state: ``(n, nx)``; action: ``(n, nu)`` or None; warm_start: ``(n, m)`` bool or None.
    Returns:
        :class:`~torch_rlmpc.result.LazyResult` (every sample OK, float64 tensors, or theta's
        dtype), or None when the batch needs the torch path (see :mod:`torch_rlmpc.qp.small`).
    """
    out = small.solve_host(theta, state, action, problem, backend, warm_start, transformed, warm_checked)
    return None if out is None else host_result(*out, theta.dtype)
