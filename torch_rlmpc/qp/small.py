"""The small-batch path: the same QPs built and solved in numpy and DAQP's C solver, no torch per operation.

At batch 1 the torch path costs torch's per-operation overhead (some hundred small tensor
operations), not arithmetic: a 10-input QP needs a 10 x 10 factorisation and a few matrix products.
Here the condensed QP (:func:`torch_rlmpc.qp.condensed.condensed_data`, as for the torch path) is built in
numpy and handed to the backend's host entry, which solves it on the QP's arrays (the ``active``
backend: its compiled loop from the warm-start active set, the same kernel as its torch entry's, then
DAQP's active set for what does not pass).

The path only returns results it can certify the way :func:`torch_rlmpc.qp.kkt.certify` does on its
fast path: every sample the exact solution on a well-posed active set (the same condition estimate
of the Schur complement), with a relative KKT residual at most the backend's ``tol`` and a largest
absolute violation at most ``FAST_ACCEPT * accept_tol`` (:mod:`torch_rlmpc.qp.tolerances`), a Hessian
that factors with an estimated condition number at most 1 / RANK_TOL and a PSD S. Anything else (a degenerate or ill-conditioned set, a
non-convex or non-finite QP, a straggler DAQP does not settle) returns None and the caller solves the
whole batch on the torch path, which owns every other status. Values, actions, duals and statuses
are then those of the torch path (the same unique solution of a strictly convex QP with independent
active rows; tests compare them to 1e-9).

J_Q is :func:`torch_rlmpc.qp.sensitivity.lagrangian_jacobian` on the host arrays, the same function
(the Lagrangian sensitivity by the costates of the uncondensed problem) that the torch route calls
on tensors.

Modules: :mod:`torch_rlmpc.qp.small_qp` builds the numpy QPs (and caches a shared theta's); the
backend's host entry (``backend.solve_host``: :func:`torch_rlmpc.solvers.active_set.solve_active_host`,
DAQP's through it) solves them, certifies the batch (:class:`~torch_rlmpc.qp.status.HostSolution`)
or declines it; this module decides the path, converts the inputs, calls the backend
(:func:`solve_host`); :func:`torch_rlmpc.solve.solve_small` and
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
from torch_rlmpc.qp.status import HostSolution, QPSolution
from torch_rlmpc.qp.small_qp import Decline, SmallQP, build, build_shared, check_data, rany, rsum, shared_param
from torch_rlmpc.qp.tolerances import BOUND_TOL
from torch_rlmpc.transforms import numpy_of, transform_active
from torch_rlmpc.validation import check_warm_start

SMALL_BATCH_MAX = 32
"""Largest batch solved on this path (0 turns the path off)."""
SMALL_WORK_MAX = 480
"""Largest batch x free inputs (n x N nu) solved on this path. Measured crossover with the batched
torch path along closed-loop trajectories (one thread, docs/speed.md): the paper's QPs
(10 inputs) are faster here up to batch 64 (0.4x the torch path's time), the point mass's
(40 inputs) up to about 16 (0.5x at 8, 1.05x at 16, 1.5x at 32)."""

def has_host_entry(backend) -> bool:
    """Whether a backend (:class:`~torch_rlmpc.solvers.registry.Backend`) declares ``small_batch`` and
    has a host entry ``solve_host`` that takes batches in its configuration (``backend.hosts()``: the
    active backend with ``compiled=False`` or without numba has none); one without is solved by its
    batched torch entry."""
    return backend.small_batch and backend.solve_host is not None and backend.hosts()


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
    if qp.dh is not None and qp.param is not None:
        # one QP of a cached theta: its constant rows' hu and hl are known in its dh
        if not rany(np.abs(qp.dh[qp.param.cr_h]) <= BOUND_TOL):
            return lam
    return canonical_lam(qp, lam, BOUND_TOL)


def qp_solution(u: np.ndarray, sigma: np.ndarray, lam: np.ndarray, mask: np.ndarray, residual: np.ndarray,
                bound: np.ndarray, iterations: int, fallback: bool) -> QPSolution:
    """The :class:`~torch_rlmpc.qp.status.QPSolution` (float64 tensors, every sample OK and exact) of the
    host path's certified solutions ``u (n, n_u)``, ``sigma (n, m2)``, ``lam (n, m)`` (canonical), their
    active sets ``mask (n, m)``, residuals and bounds ``(n,)``."""
    n = u.shape[0]
    u, sigma, lam, residual, mask, bound = [torch.from_numpy(a if a.flags.c_contiguous else np.ascontiguousarray(a))
                                            for a in (u, sigma, lam, residual, mask, bound)]
    zeros_i = torch.zeros(n, dtype=torch.int64)
    return QPSolution(u=u, sigma=sigma, lam=lam, status=zeros_i, residual=residual, iterations=iterations,
                      fallback=torch.zeros(n, dtype=torch.bool) if fallback else None, reason=zeros_i.clone(),
                      mask=mask, exact=torch.ones(n, dtype=torch.bool), bound=bound)


def as_numpy(t: Tensor, transformed: Optional[bool] = None) -> np.ndarray:
    """``t`` as a float64 numpy array (contiguous; a view where it can be), also inside a ``torch.func``
    grad-type transform (its values: no derivative is read on the host path). ``transformed``: whether
    such a transform is active, when the caller knows (None: asked here)."""
    if transform_active() if transformed is None else transformed:
        return np.ascontiguousarray(numpy_of(t), dtype=np.float64)
    if t.requires_grad:
        t = t.detach()
    if t.dtype != torch.float64:
        t = t.to(torch.float64)
    a = t.numpy()
    return a if a.flags.c_contiguous else np.ascontiguousarray(a)


def _warm(warm_start, n: int, m: int, backend, transformed: bool, checked: bool = False) -> Optional[np.ndarray]:
    """The warm start ``(n, m)`` as a numpy bool array, for a backend that uses one (else None);
    ``checked``: its shape is checked already."""
    if warm_start is None or not backend.warm_start:
        return None
    if not checked:
        check_warm_start(n, m, warm_start)
    if transformed:
        return np.ascontiguousarray(numpy_of(warm_start), dtype=bool)
    w = warm_start.detach() if warm_start.requires_grad else warm_start
    if w.dtype != torch.bool or w.device.type != "cpu":
        w = w.to(device="cpu", dtype=torch.bool)
    return w.numpy()


def host_qp(theta: Tensor, state: Tensor, action: Optional[Tensor], problem: LinearMPCProblem,
            transformed: Optional[bool] = None) -> SmallQP:
    """The batch's numpy QPs (a shared theta's from its cache); raises :class:`Decline` where the
    data are not for this path. ``theta (n, p)`` or ``(1, p)``, ``state (n, nx)``, ``action (n, nu)``;
    ``transformed``: whether a ``torch.func`` transform is active (None: asked here)."""
    if transformed is None:
        transformed = transform_active()
    if theta.shape[0] > 1:                  # one theta shared by the batch: its (1, p)
        theta = theta.detach()
        if theta.stride(0) == 0 or bool((theta == theta[:1]).all()):
            theta = theta[:1]
    th, s = as_numpy(theta, transformed), as_numpy(state, transformed)
    a = None if action is None else as_numpy(action, transformed)
    if th.shape[0] == 1:
        p = shared_param(th, problem, a is not None)
        if p.declined:
            raise Decline
        qp = build_shared(p, s, a)
        # a sum of finite numbers that overflows declines too (harmless: the torch path decides); one
        # QP's q, hu and hl are in its dh (with the finite constants w and hconst): one sum
        if qp.dh is not None:
            total = rsum(qp.dh, None) + qp.const[0]
        else:
            total = rsum(qp.q, None) + rsum(qp.hu, None) + rsum(qp.hl, None) + rsum(qp.const, None)
        if not np.isfinite(total):
            raise Decline
    else:
        qp = build(th, s, a, problem)
        check_data(qp)
    return qp


def solve_host(theta: Tensor, state: Tensor, action: Optional[Tensor], problem: LinearMPCProblem, backend,
               warm_start: Optional[Tensor] = None, transformed: Optional[bool] = None,
               warm_checked: bool = False) -> Optional[Tuple[SmallQP, HostSolution]]:
    """The batch built on the host and solved by the backend's host entry (``backend.solve_host``):
    ``(SmallQP, HostSolution)``, or None where the batch is declined (by the build or by the backend).
    ``theta (n, p)``, ``state (n, nx)``, ``action (n, nu)`` or None, ``warm_start (n, m)`` bool or None;
    ``transformed``: whether a ``torch.func`` transform is active, when the caller knows (None: asked
    here); ``warm_checked``: the warm start's shape is checked already."""
    if transformed is None:
        transformed = transform_active()
    try:
        qp = host_qp(theta, state, action, problem, transformed)
    except Decline:
        return None
    sol = backend.solve_host(qp, _warm(warm_start, qp.n, qp.k.m, backend, transformed, warm_checked))
    return None if sol is None else (qp, sol)
