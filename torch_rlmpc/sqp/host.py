"""The SQP's subproblems at small batches on the host: the linear MPC's small path for the time-varying QP.

A subproblem of a small CPU batch (:func:`torch_rlmpc.qp.small.eligible`: the linear MPC's rule, at most
``SMALL_BATCH_MAX`` samples) is handed to the backend's host entry (``backend.solve_host``, e.g.
:func:`torch_rlmpc.solvers.active_set.solve_active_host`): the same reduced KKT system, residuals,
mask rules, canonical duals, data checks and tolerances as the torch entry, written once over an
array namespace, on numpy arrays of the :class:`~torch_rlmpc.qp.condensed.MPCQP` built in torch
(:func:`~torch_rlmpc.qp.small_qp.from_arrays`). It returns only certified solutions (every sample OK);
a batch it declines (data not finite, a Hessian not factorable or ill-conditioned, an S not PSD, a
warm start and DAQP's set that do not pass) is solved by the torch entry, which owns every other status.
"""
from __future__ import annotations

from typing import Optional, Tuple

import numpy as np
import torch
from torch import Tensor

from torch_rlmpc.qp import small
from torch_rlmpc.qp.condensed import MPCQP
from torch_rlmpc.qp.small_qp import Decline, check_data, consts, from_arrays
from torch_rlmpc.qp.status import QPSolution
from torch_rlmpc.solvers.registry import Backend, solve
from torch_rlmpc.sqp.layout import ThetaLayout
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


def solve_host(layout: ThetaLayout, qp: MPCQP, theta: Tensor, backend: Backend, warm_start: Optional[Tensor],
               theta_checked: bool = False) -> Optional[QPSolution]:
    """The QPs ``qp`` (batch n, CPU, float64) by the backend's host entry: a :class:`QPSolution`
    (every sample OK), or None where the batch is declined. ``theta (n, p)`` (its cost part: S for
    the data check), ``warm_start (n, m)`` bool or None; ``theta_checked``: every S of ``theta``
    passed the data check's S test already (:func:`~torch_rlmpc.qp.small_qp.check_data`)."""
    pb = layout.problem
    sl = layout.slices["S"]
    k = consts(pb, qp.fixed_action is not None)
    if (sl.start, sl.stop) != (k.slices["S"].start, k.slices["S"].stop):
        return None                                     # S elsewhere in theta than the data check reads it
    tf = transform_active()
    w = warm_start.to(torch.bool) if warm_start is not None and backend.warm_start else None
    a = _arrays(tf, qp.H, qp.q, qp.const, qp.T, qp.hu, qp.hl, qp.c, qp.Tfull, theta, qp.fixed_action,
                None if tf else w)                     # (the warm start with the rest outside a transform)
    hq = from_arrays(*a[:8], k, a[8], a[9])
    try:
        check_data(hq, theta_checked)
    except Decline:
        return None
    warm = None if w is None else np.ascontiguousarray(numpy_of(w)) if tf else a[10]
    sol = backend.solve_host(hq, warm)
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
    if qp.q.dtype == torch.float64 and small.eligible(qp.q.shape[0], qp.q.device, backend, False, layout.problem):
        sol = solve_host(layout, qp, theta, backend, warm_start, theta_checked)
        if sol is not None:
            return sol, True
    return solve(qp, backend, warm_start=warm_start), theta_checked
