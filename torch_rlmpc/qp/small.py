"""The small-batch path: the same QPs built and solved in numpy and DAQP's C solver, no torch per operation.

At batch 1 the torch path costs torch's per-operation overhead (some hundred small tensor
operations), not arithmetic: a 10-input QP needs a 10 x 10 factorisation and a few matrix products.
Here the condensed QP (:func:`torch_rlmpc.qp.condensed.build_qp`'s arithmetic) is built in numpy, solved
exactly on the warm-start active set (the reduced KKT system of :mod:`torch_rlmpc.qp.reduced`, the same
equations); what does not pass gets DAQP's active set and the same exact solve (without DAQP: up to
the backend's ``max_iter`` updates by the primal-dual active-set rule).

The path only returns results it can certify the way :func:`torch_rlmpc.qp.kkt.certify` does on its
fast path: every sample the exact solution on a well-posed active set (the same condition estimate
of the Schur complement), with a relative KKT residual at most the backend's ``tol`` and a largest
absolute violation at most ``FAST_ACCEPT * accept_tol`` (:mod:`torch_rlmpc.qp.tolerances`), a Hessian
that factors with an estimated condition number at most 1 / RANK_TOL and a PSD S. Anything else (a degenerate or ill-conditioned set, a
non-convex or non-finite QP, a straggler DAQP does not settle) returns None and the caller solves the
whole batch on the torch path, which owns every other status. Values, actions, duals and statuses
are then those of the torch path (the same unique solution of a strictly convex QP with independent
active rows; tests compare them to 1e-9).

J_Q (:func:`lagrangian_jacobian`) is the Lagrangian sensitivity of the *uncondensed* problem, with
the costates of the dynamics from a backward recursion: ``dL/dtheta`` of the condensed Lagrangian
equals it for any primal-dual point (the costates zero the state derivative of the uncondensed
Lagrangian, which is the condensed one where the dynamics hold), so it equals the torch route's
autograd of the condensed Lagrangian to rounding.

Modules: :mod:`torch_rlmpc.qp.small_qp` builds the numpy QPs (and caches a shared theta's),
:mod:`torch_rlmpc.qp.small_kkt` solves them exactly on an active set and checks them; the backend's
host entry (``backend.solve_host``: :func:`torch_rlmpc.solvers.active_set.solve_active_host`, DAQP's
:func:`torch_rlmpc.solvers.daqp_backend.daqp_active_sets_host`) iterates those and certifies the batch
or declines it; this module decides the path, converts the inputs, calls the backend
(:func:`solve_host`) and gives J_Q; :func:`torch_rlmpc.solve.solve_small` and
:func:`torch_rlmpc.jacobians.value_jacobian_small` return the results. The arithmetic shared with the
torch path (the condensed build, the reduced KKT system, the residuals, the mask rule, the canonical
duals, the data checks, every tolerance) is written once over an array namespace (:mod:`torch_rlmpc.qp.xp`).

When it is used (:func:`eligible`): no autograd needed, a CPU batch of at most
:data:`SMALL_BATCH_MAX` problems and :data:`SMALL_WORK_MAX` free inputs in all, a backend that
declares ``small_batch`` and has a host entry (``active``, ``daqp``; :func:`has_host_entry`).
"""
from __future__ import annotations

from typing import Optional, Tuple

import numpy as np
import torch
from torch import Tensor

from torch_rlmpc.qp.masks import canonical_lam
from torch_rlmpc.problem import LinearMPCProblem
from torch_rlmpc.qp.condensed import inputs_of, trajectory_of
from torch_rlmpc.qp.small_kkt import HostSolution
from torch_rlmpc.qp.small_qp import Decline, SmallQP, build, build_shared, check_data, shared_param
from torch_rlmpc.qp.tolerances import BOUND_TOL
from torch_rlmpc.validation import check_warm_start
from torch_rlmpc.qp.xp import NP

SMALL_BATCH_MAX = 32
"""Largest batch solved on this path (0 turns the path off)."""
SMALL_WORK_MAX = 480
"""Largest batch x free inputs (n x N nu) solved on this path. Measured crossover with the batched
torch path along closed-loop trajectories (one thread, docs/speed.md): the paper's QPs
(10 inputs) are faster here up to batch 64 (0.4x the torch path's time), the point mass's
(40 inputs) up to about 16 (0.5x at 8, 1.05x at 16, 1.5x at 32)."""


def has_host_entry(backend) -> bool:
    """Whether a backend (:class:`~torch_rlmpc.solvers.registry.Backend`) declares ``small_batch`` and
    has a host entry ``solve_host``; one without is solved by its batched torch entry."""
    return backend.small_batch and backend.solve_host is not None


def eligible(n: int, device, backend, needs_grad: bool, problem: Optional[LinearMPCProblem] = None) -> bool:
    """Whether a batch of ``n`` problems goes to the small path: no autograd needed, CPU, a backend
    with a host entry (:func:`has_host_entry`), ``n <= SMALL_BATCH_MAX`` and ``n N nu <= SMALL_WORK_MAX``."""
    work = n * (problem.horizon * problem.nu if problem is not None else 1)
    return (not needs_grad and 1 <= n <= SMALL_BATCH_MAX and work <= SMALL_WORK_MAX
            and has_host_entry(backend) and torch.device(device).type == "cpu")


def routes_small(n: int, device, backend, problem: LinearMPCProblem, needs_grad: bool,
                 small_batch: Optional[bool]) -> bool:
    """The one dispatch rule (solve_mpc, value_jacobian): whether a batch goes to this path.
    ``small_batch`` False forces the torch path; True this path wherever it is allowed (a CPU batch,
    a backend with a host entry, no autograd); None: :func:`eligible` decides."""
    if small_batch is False or needs_grad:
        return False
    if eligible(n, device, backend, False, problem):
        return True
    return bool(small_batch) and has_host_entry(backend) and torch.device(device).type == "cpu"


def canonical_duals(qp: SmallQP, lam: np.ndarray) -> np.ndarray:
    """:func:`torch_rlmpc.qp.kkt.canonical_duals` (:func:`~torch_rlmpc.qp.masks.canonical_lam`) in numpy."""
    if qp.n == 1 and qp.param is not None:
        cr = qp.param.cr                   # one QP of a cached theta: its constant rows are known
        if not (np.abs(qp.hu[0, cr]) <= BOUND_TOL).any() and not (np.abs(qp.hl[0, cr]) <= BOUND_TOL).any():
            return lam
    return canonical_lam(qp, lam, BOUND_TOL, NP)


def _np(t: Tensor) -> np.ndarray:
    t = t.detach()
    if t.dtype != torch.float64:
        t = t.to(torch.float64)
    return t.numpy() if t.is_contiguous() else np.ascontiguousarray(t.numpy())


def _numpy_inputs(theta: Tensor, state: Tensor, action: Optional[Tensor]):
    th = theta.detach()
    if th.shape[0] > 1 and (th.stride(0) == 0 or bool((th == th[:1]).all())):
        th = th[:1]
    return _np(th), _np(state), None if action is None else _np(action)


def _warm(warm_start, n: int, m: int, backend) -> Optional[np.ndarray]:
    """The warm start ``(n, m)`` as a numpy bool array, for a backend that uses one (else None)."""
    if warm_start is None or not backend.warm_start:
        return None
    check_warm_start(n, m, warm_start)
    w = warm_start.detach()
    if w.dtype != torch.bool or w.device.type != "cpu":
        w = w.to(device="cpu", dtype=torch.bool)
    return w.numpy()


def host_qp(theta: Tensor, state: Tensor, action: Optional[Tensor], problem: LinearMPCProblem) -> SmallQP:
    """The batch's numpy QPs (a shared theta's from its cache); raises :class:`Decline` where the
    data are not for this path. ``theta (n, p)`` or ``(1, p)``, ``state (n, nx)``, ``action (n, nu)``."""
    th, s, a = _numpy_inputs(theta, state, action)
    if th.shape[0] == 1:
        p = shared_param(th, problem, a is not None)
        if p.declined:
            raise Decline
        qp = build_shared(p, s, a)
        # a sum of finite numbers that overflows declines too (harmless: the torch path decides)
        if not np.isfinite(qp.q.sum() + qp.hu.sum() + qp.hl.sum() + qp.const.sum()):
            raise Decline
    else:
        qp = build(th, s, a, problem)
        check_data(qp)
    return qp


def solve_host(theta: Tensor, state: Tensor, action: Optional[Tensor], problem: LinearMPCProblem, backend,
               warm_start: Optional[Tensor] = None) -> Optional[Tuple[SmallQP, HostSolution]]:
    """The batch built on the host and solved by the backend's host entry (``backend.solve_host``):
    ``(SmallQP, HostSolution)``, or None where the batch is declined (by the build or by the backend).
    ``theta (n, p)``, ``state (n, nx)``, ``action (n, nu)`` or None, ``warm_start (n, m)`` bool or None."""
    try:
        qp = host_qp(theta, state, action, problem)
    except Decline:
        return None
    sol = backend.solve_host(qp, _warm(warm_start, qp.n, qp.k.m, backend))
    return None if sol is None else (qp, sol)


def lagrangian_jacobian(qp: SmallQP, u: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """``dL/dtheta (n, p)`` at ``(u, lam)`` by the costates of the uncondensed problem.

    With x the predicted states and u_i all inputs (u_0 = a for Q), the costates
    ``p_N = 2 gamma^N S_sym x_N``, ``p_i = 2 gamma^i Q x_i + gamma^i f_x + A' p_{i+1} + (lam_up_i - lam_lo_i)``
    (1 <= i < N, the state rows' duals placed on their coordinates) zero the state derivative of the
    uncondensed Lagrangian; then ``dL/dA = sum_i p_{i+1} x_i'``, ``dL/dB = sum_i p_{i+1} u_i'``,
    ``dL/db = sum_i p_{i+1}``, ``dL/df = sum_i gamma^i [x_i; u_i]``, ``dL/dS = gamma^N x_N x_N'``,
    ``dL/dV0 = 1``, ``dL/dx_ub = -sum_i lam_up_i``, ``dL/dx_lb = sum_i lam_lo_i``.
    """
    k = qp.k
    n, N, nx, nu, m2 = qp.n, k.N, k.nx, k.nu, k.m2
    sl = k.slices
    th = np.broadcast_to(qp.theta, (n, qp.theta.shape[1]))
    A = th[:, sl["A"]].reshape(n, nx, nx)
    S = th[:, sl["S"]].reshape(n, nx, nx)
    fx = th[:, sl["f"]][:, :nx]
    K = N + 1
    x = trajectory_of(qp.c, qp.Tfull, u)
    uu = inputs_of(NP, u, qp.action, nu)
    nb, bidx = len(k.bidx), k.bidx
    lup = lam[:, :m2].reshape(n, N, nb)
    llo = lam[:, m2:2 * m2].reshape(n, N, nb)
    if not k.all_valid:
        lup = lup * k.valid[:m2].reshape(N, nb)
        llo = llo * k.valid[m2:2 * m2].reshape(N, nb)
    dlam = np.zeros((n, N, nx))
    dlam[:, :, bidx] = lup - llo
    disc = k.disc
    S_sym = 0.5 * (S + S.transpose(0, 2, 1))
    P = np.empty((n, K, nx))                    # P[:, i] = p_i, i = 1..N
    P[:, N] = 2.0 * disc[N] * np.matmul(S_sym, x[:, N, :, None])[..., 0]
    At = A.transpose(0, 2, 1)
    xQ = x @ k.Qc                               # (n, K, nx)
    for i in range(N - 1, 0, -1):
        P[:, i] = (2.0 * disc[i]) * xQ[:, i] + disc[i] * fx + np.matmul(At, P[:, i + 1, :, None])[..., 0] + dlam[:, i]
    Pn = P[:, 1:]                               # p_{i+1}, i = 0..N-1: (n, N, nx)
    xs = x[:, :N]
    J = np.zeros((n, th.shape[1]))
    J[:, sl["V0"]] = 1.0
    dn = disc[:N].reshape(1, N, 1)
    J[:, sl["f"]] = np.concatenate([(dn * xs).sum(1), (dn * uu).sum(1)], axis=-1)
    J[:, sl["S"]] = (disc[N] * x[:, N, :, None] * x[:, N, None, :]).reshape(n, nx * nx)
    J[:, sl["A"]] = np.matmul(Pn.transpose(0, 2, 1), xs).reshape(n, nx * nx)
    J[:, sl["B"]] = np.matmul(Pn.transpose(0, 2, 1), uu).reshape(n, nx * nu)
    J[:, sl["b"]] = Pn.sum(1)
    xub = np.zeros((n, nx))
    xlb = np.zeros((n, nx))
    xub[:, bidx] = -lup.sum(1)
    xlb[:, bidx] = llo.sum(1)
    J[:, sl["x_ub"]] = xub
    J[:, sl["x_lb"]] = xlb
    return J
