"""The SQP's subproblems at small batches on the host: the linear MPC's small path for the time-varying QP.

A subproblem of a small CPU batch (:func:`torch_rlmpc.qp.small.eligible`: the linear MPC's rule, at most
``SMALL_BATCH_MAX`` samples) is handed to the backend's host entry (``backend.solve_host``, e.g.
:func:`torch_rlmpc.solvers.active_set.solve_active_host`): the same reduced KKT system, residuals,
mask rules, canonical duals, data checks and tolerances as the torch entry, written once over an
array namespace, on numpy arrays of the :class:`~torch_rlmpc.qp.condensed.MPCQP` built in torch
(:func:`~torch_rlmpc.qp.small_qp.from_arrays`). It returns only certified solutions (every sample OK);
a batch it declines (data not finite, a Hessian not factorable or ill-conditioned, an S not PSD, a
warm start and DAQP's set that do not pass) is solved by the torch entry, which owns every other status.

A solve whose batch is small from its start (:func:`host_solve`: the loop asks once) runs its whole loop
on numpy arrays (:func:`torch_rlmpc.sqp.loop.solve_sqp`; only the model and its Jacobians are called in
torch): :func:`solve_linearised` builds the linearised model's QPs in numpy
(:func:`~torch_rlmpc.sqp.tvqp.tv_qp_data`, the torch build's own formulas), solves them by the host
entry and checks the iterate there (:func:`~torch_rlmpc.sqp.nlp.nlp_residual`); a batch it declines
is built and solved in torch and read back (:func:`host_view`). A larger batch whose running samples
fall below the limit keeps its torch loop and its torch-built QPs (its results are those of the torch
path, bit for bit) and hands only the QP solves to the host entry (:func:`solve_subproblem`).
"""
from __future__ import annotations

from typing import Optional, Tuple

import numpy as np
import torch
from torch import Tensor

from torch_rlmpc.qp import small
from torch_rlmpc.qp.condensed import MPCQP
from torch_rlmpc.qp.small_qp import Decline, SmallQP, check_data, consts, from_arrays
from torch_rlmpc.qp.status import QPSolution
from torch_rlmpc.qp.xp import NP
from torch_rlmpc.solvers.registry import Backend, solve
from torch_rlmpc.sqp.layout import ThetaLayout
from torch_rlmpc.sqp.nlp import Iterate, nlp_residual
from torch_rlmpc.sqp.tvqp import tv_mpcqp, tv_qp_data
from torch_rlmpc.transforms import numpy_of, transform_active


def _arrays(transformed: bool, *tensors: Optional[Tensor]) -> list:
    """The SQP's tensors (float64, made under ``torch.no_grad()``, or None) as the arrays of
    :func:`torch_rlmpc.qp.small.as_numpy` (contiguous; views where they are): outside a ``torch.func``
    transform (``transformed``: :func:`~torch_rlmpc.transforms.transform_active`) ``numpy()`` itself, its
    checks (detach, dtype, the transform's wrappers) having nothing to do (the array's own contiguity flag
    read: an attribute, where ``is_contiguous()`` is a call); there also a bool tensor, as it is."""
    if transformed:
        return [None if t is None else small.as_numpy(t, True) for t in tensors]
    arrays = [None if t is None else t.numpy() for t in tensors]
    return [a if a is None or a.flags.c_contiguous else np.ascontiguousarray(a) for a in arrays]


def _s_where_checked(layout: ThetaLayout, k) -> bool:
    """Whether theta's S part (``layout``'s) is where the host data check (the QP kind's constants ``k``) reads it."""
    sl, ks = layout.slices["S"], k.slices["S"]
    return (sl.start, sl.stop) == (ks.start, ks.stop)


def host_solve(n: int, like: Tensor, backend: Backend, layout: ThetaLayout) -> bool:
    """Whether a batch of ``n`` samples (``like``: one of its tensors, e.g. the states ``(n, nx)``) runs on
    the host: float64 and :func:`torch_rlmpc.qp.small.eligible` (the linear MPC's rule). The loop asks at
    a solve's start, :func:`solve_subproblem` for each QP batch of the torch loop."""
    return like.dtype == torch.float64 and small.eligible(n, like.device, backend, False, layout.problem)


def solve_linearised(layout: ThetaLayout, A: np.ndarray, B: np.ndarray, b: np.ndarray, cp: dict, state: np.ndarray,
                     action: Optional[np.ndarray], theta: Tensor, backend: Backend, warm_start: Optional[np.ndarray],
                     point: Iterate, gaps: np.ndarray, theta_checked: bool = False):
    """The QPs of the model linearised as ``x_{i+1} = A_i x_i + B_i u_i + b_i`` at the iterate ``point``
    (numpy arrays: ``A (n, N, nx, nx)``, ``B (n, N, nx, nu)``, ``b (n, N, nx)``, ``gaps (n, N, nx)`` the
    defects' absolute values; ``cp``: :meth:`~torch_rlmpc.sqp.layout.ThetaLayout.cost` of ``theta (n, p)``
    as arrays; ``state (n, nx)``, ``action (n, nu)`` or None) built in numpy
    (:func:`~torch_rlmpc.sqp.tvqp.tv_qp_data`), solved by the backend's host entry and the iterate's
    :func:`~torch_rlmpc.sqp.nlp.nlp_residual` taken there: ``(qp, hq, u, sigma, lam, residual)``, the
    :class:`~torch_rlmpc.qp.condensed.MPCQP` (tensors viewing hq's arrays), the numpy QP, the solution
    ``u (n, n_u)``, ``sigma (n, m2)``, canonical duals ``(n, m)`` and ``(n,)``, every sample certified OK;
    or None where declined (the caller builds and solves them in torch). ``warm_start (n, m)`` bool or
    None; ``theta_checked`` as :func:`solve_host`'s."""
    pb = layout.problem
    fixed = action is not None
    k = consts(pb, fixed)
    if not _s_where_checked(layout, k):
        return None
    th = np.ascontiguousarray(NP.from_torch(theta))
    H, q, const, T, hu, hl, c, Tfull = tv_qp_data(A, B, b, cp, state, action, pb, k, consts(pb, False))
    hq = from_arrays(H, q, const, T, hu, hl, c, Tfull, k, th, action)
    try:
        check_data(hq, theta_checked)
    except Decline:
        return None
    warm = None if warm_start is None or not backend.warm_start else np.ascontiguousarray(warm_start, dtype=bool)
    sol = backend.solve_host(hq, warm)
    if sol is None:
        return None
    lam = small.canonical_duals(hq, sol.lam)
    res = nlp_residual(hq, point, lam, gaps, fixed)
    return as_mpcqp(hq, layout, None if action is None else torch.from_numpy(action)), hq, sol.u, sol.sigma, lam, res


def as_mpcqp(hq: SmallQP, layout: ThetaLayout, action: Optional[Tensor]) -> MPCQP:
    """The host QPs ``hq`` as the :class:`~torch_rlmpc.qp.condensed.MPCQP` that the torch build gives
    (tensors viewing hq's arrays; ``action (n, nu)`` the imposed first input, or None)."""
    w, ub, lb = hq.k.tensors
    data = tuple(torch.from_numpy(x) for x in (hq.H, hq.q, hq.const, hq.T, hq.hu, hq.hl, hq.c, hq.Tfull))
    return tv_mpcqp(data, w, ub, lb, layout.problem, action)


def _host_warm(warm_start: Optional[Tensor], backend: Backend, tf: bool) -> Optional[np.ndarray]:
    """The warm start ``(n, m)`` as the host entry takes it (a bool array), or None."""
    if warm_start is None or not backend.warm_start:
        return None
    w = warm_start.to(torch.bool)
    return np.ascontiguousarray(numpy_of(w)) if tf else w.numpy()


def host_view(qp: MPCQP, layout: ThetaLayout, theta: Tensor) -> SmallQP:
    """The torch QPs ``qp`` (CPU, float64, no autograd) as the host's :class:`~torch_rlmpc.qp.small_qp.SmallQP`
    viewing their arrays (``theta (n, p)``: theta's rows), for formulas written once over both (the active set, the
    trajectory) where a host solve builds its QPs in torch (a batch the host entry declined)."""
    fixed = qp.fixed_action is not None
    F = NP.from_torch
    arrays = [F(t) for t in (qp.H, qp.q, qp.const, qp.T, qp.hu, qp.hl, qp.c, qp.Tfull)]
    return from_arrays(*arrays, consts(layout.problem, fixed), np.ascontiguousarray(F(theta)),
                       F(qp.fixed_action) if fixed else None)


def solve_host(layout: ThetaLayout, qp: MPCQP, theta: Tensor, backend: Backend, warm_start: Optional[Tensor],
               theta_checked: bool = False) -> Optional[QPSolution]:
    """The QPs ``qp`` (batch n, CPU, float64) by the backend's host entry: a :class:`QPSolution`
    (every sample OK), or None where the batch is declined. ``theta (n, p)`` (its cost part: S for
    the data check), ``warm_start (n, m)`` bool or None; ``theta_checked``: every S of ``theta``
    passed the data check's S test already (:func:`~torch_rlmpc.qp.small_qp.check_data`)."""
    k = consts(layout.problem, qp.fixed_action is not None)
    if not _s_where_checked(layout, k):
        return None
    tf = transform_active()
    a = _arrays(tf, qp.H, qp.q, qp.const, qp.T, qp.hu, qp.hl, qp.c, qp.Tfull, theta, qp.fixed_action)
    hq = from_arrays(*a[:8], k, a[8], a[9])
    try:
        check_data(hq, theta_checked)
    except Decline:
        return None
    sol = backend.solve_host(hq, _host_warm(warm_start, backend, tf))
    if sol is None:
        return None
    return small.qp_solution(sol.u, sol.sigma, small.canonical_duals(hq, sol.lam), sol.mask, sol.residual, sol.bound,
                             sol.iterations, sol.fallback)


def solve_subproblem(layout: ThetaLayout, qp: MPCQP, theta: Tensor, backend: Backend, warm_start: Optional[Tensor],
                     theta_checked: bool = False) -> Tuple[QPSolution, bool]:
    """The SQP's QPs: on the host where the batch is small (:func:`torch_rlmpc.qp.small.eligible`) and
    the host entry certifies it, else by :func:`torch_rlmpc.solvers.registry.solve` (the torch entry).
    ``(solution, checked)``: ``checked`` whether every S of ``theta (n, p)`` is known to pass the host
    data check's S test (``theta_checked``, or a host solve certified it; S is fixed for a whole SQP
    solve, and a later QP's theta is a subset of its rows, so the loop passes it back)."""
    if host_solve(qp.q.shape[0], qp.q, backend, layout):
        sol = solve_host(layout, qp, theta, backend, warm_start, theta_checked)
        if sol is not None:
            return sol, True
    return solve(qp, backend, warm_start=warm_start), theta_checked
