"""The KKT residuals of a primal-dual point of the structured MPC QP.

:func:`kkt_residual` checks a point on the problem's own scale (it decides statuses);
:func:`relative_residual` is the solvers' cheaper, scale-free stopping measure.
"""
from __future__ import annotations

from typing import Tuple

from torch import Tensor

from torch_rlmpc.qp.condensed import MPCQP
from torch_rlmpc.qp.xp import namespace_of


def amax(v: Tensor) -> Tensor:
    """Max over the last axis, 0 for an empty one: ``(n, k) -> (n,)``."""
    return v.amax(-1) if v.shape[-1] else v.new_zeros(v.shape[:-1])


def relative_residual(qp: MPCQP, u: Tensor, sigma: Tensor, lam: Tensor, with_bound: bool = False):
    """The solvers' own stopping measure: a relative KKT residual ``(n,)``.

    The maximum of stationarity ``||H z + q + G' lam||_inf``, primal infeasibility
    ``||max(G z - h, 0)||_inf``, dual infeasibility ``||max(-lam, 0)||_inf`` and complementarity
    ``|lam' (h - G z)|``, each divided by ``1 + ||q, w||_inf + ||h||_inf + ||lam||_inf``. Cheap and
    scale-free, it decides when an iteration may stop and which of two points is better; it does not
    decide a status (one huge term of the QP hides a violated bound in it): :func:`kkt_residual` does.
    With ``with_bound`` also returns the numerator (the largest absolute violation), ``(res, bound)``.
    """
    res, num, _ = relative_parts(qp, u, sigma, lam)
    return (res, num) if with_bound else res


def relative_parts(qp: MPCQP, u: Tensor, sigma: Tensor, lam: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
    """:func:`relative_residual` ``(n,)``, its numerator ``(n,)``, and the slacks ``h - G z (n, m)`` (0 on
    absent rows) of ``u (n, n_u)``, ``sigma (n, m2)``, ``lam (n, m)``.

    Written once for both paths, in the namespace of the arrays: an :class:`MPCQP` and tensors (no
    autograd) or the small path's numpy QP (the same fields) and numpy arrays."""
    xp = namespace_of(u)
    with xp.no_grad():
        return _relative_parts(qp, u, sigma, lam, xp)


def _relative_parts(qp, u, sigma, lam, xp):
    all_valid = qp.all_valid
    lam_v = lam if all_valid else xp.where(qp.valid, lam, 0.0)
    gu, gs = qp.GT_times(lam_v)
    r_u = (qp.H @ u[..., None])[..., 0] + qp.q + gu
    r_s = qp.rho * sigma + qp.w + gs
    amax = xp.amax
    h = qp.h()
    slack = h - qp.G_times(u, sigma)
    if not all_valid:
        slack = xp.where(qp.valid, slack, 0.0)
    # each maximum over the terms side by side in one array (a maximum is exact in any order)
    parts = [abs(r_u), abs(r_s), xp.clamp_min(-slack, 0.0), xp.clamp_min(-lam_v, 0.0),
             abs(xp.sum_last(lam_v * slack))[:, None]]
    if not all_valid:
        parts.append(abs(lam - lam_v))
    num = amax(xp.cat(parts, -1))
    scale = qp.memo("_scale_memo", data_scale, qp, xp) + amax(abs(lam_v))
    res = num / scale
    # a non-finite entry of the point makes res NaN or inf (it reaches H u, rho sigma or G' lam)
    bad = ~xp.isfinite(res)
    if xp.branch_free or xp.any_last(bad):          # (no host sync on the torch path)
        res, num = xp.where(bad, float("inf"), res), xp.where(bad, float("inf"), num)
    return res, num, slack


def data_scale(qp, xp):
    """``(n,)``: ``1 + max(|q|_max, |w|_max) + |h|_max``, the part of :func:`relative_residual`'s scale
    that depends on the QP's data alone (its last term, ``+ |lam|_max``, is the point's)."""
    return 1.0 + xp.maximum(xp.amax(abs(qp.q)), xp.amax(abs(qp.w))) + xp.amax(abs(qp.h()))


def kkt_residual(qp: MPCQP, u: Tensor, sigma: Tensor, lam: Tensor) -> Tensor:
    """Scaled KKT residual of a candidate primal-dual point: ``(n,)``, the maximum of:

    - stationarity ``||H u + q + G_u' lam||_inf / (1 + max(||H u||, ||q||, ||G_u' lam||))`` (and the
      same for the slack block): relative to the size of its own terms, the level rounding reaches;
    - primal feasibility per row, ``max(G_i z - h_i, 0) / (1 + |h_i| + |T_i u| + |sigma_i|)``: for the
      hard input bounds ``(u_i - ub_i)_+ / (1 + |ub_i|)``, i.e. absolute, whatever the scale of the
      rest of the QP (a huge cost term cannot hide a violated input bound);
    - dual feasibility ``max(-lam, 0) / (1 + ||lam||)``;
    - complementarity per row ``lam_i (h_i - G_i z) / ((1 + ||lam||) (1 + |h_i| + |T_i u| + |sigma_i|))``.

    Absent rows (infinite bounds) do not count, except that a non-zero dual on one is an error. A
    point with a non-finite entry has residual inf.
    """
    with namespace_of(u).no_grad():
        return _kkt_residual(qp, u, sigma, lam)


def _kkt_residual(qp: MPCQP, u: Tensor, sigma: Tensor, lam: Tensor) -> Tensor:
    """:func:`kkt_residual` of ``u (n, n_u)``, ``sigma (n, m2)``, ``lam (n, m)``: ``(n,)``, autograd off.

    Written once for both paths, in the namespace of the arrays (an :class:`MPCQP` and tensors, or the
    small path's numpy QP and arrays). The maxima of each term's parts are taken together, over one
    stacked array per block (a maximum is exact in any order: the same floats as one maximum per part);
    ``|rho sigma|`` is ``rho |sigma|`` (``rho > 0``), and its largest entry ``rho max |sigma|``."""
    xp = namespace_of(u)
    amax = xp.amax
    all_valid = qp.all_valid
    lam_v = lam if all_valid else xp.where(qp.valid, lam, 0.0)
    gu, gs = qp.GT_times(lam_v)
    Hu = (qp.H @ u[..., None])[..., 0]
    r_u = Hu + qp.q + gu
    rs = qp.rho * sigma
    r_s = rs + qp.w + gs
    mu = amax(abs(xp.stack([r_u, Hu, qp.q, gu], 1)))                       # (n, 4)
    ms = amax(abs(xp.stack([r_s, xp.broadcast_to(qp.w, r_s.shape), rs, gs], 1)))
    stat_u = mu[:, 0] / (1.0 + amax(mu[:, 1:]))
    stat_s = ms[:, 0] / (1.0 + amax(ms[:, 1:]))
    Tu = (qp.T @ u[..., None])[..., 0]
    n, ub, lb = u.shape[0], qp.ub, qp.lb
    # h - G z per block: h = [hu, hl, 0, ub, -lb], G z = [T u - sigma, -T u - sigma, -sigma, u, -u]
    slack = xp.cat([qp.hu - (Tu - sigma), qp.hl - (-Tu - sigma), 0.0 - (-sigma), ub - u, -lb - (-u)], -1)
    sa = abs(sigma)
    st = abs(Tu) + sa
    row_scale = 1.0 + xp.cat([st + abs(qp.hu), st + abs(qp.hl), sa, xp.broadcast_to(abs(ub), (n, ub.shape[0])),
                              xp.broadcast_to(abs(lb), (n, lb.shape[0]))], -1)
    if not all_valid:
        slack = xp.where(qp.valid, slack, 0.0)
    # (n, 4): max of the scaled violations, of the scaled complementarity, of -lam and of |lam|
    pos = xp.clamp_min
    mr = amax(xp.stack([pos(-slack, 0.0) / row_scale, pos(lam_v, 0.0) * pos(slack, 0.0) / row_scale,
                        pos(-lam_v, 0.0), abs(lam_v)], 1))
    lam_scale = 1.0 + mr[:, 3]
    prim, comp, dual = mr[:, 0], mr[:, 1] / lam_scale, mr[:, 2] / lam_scale
    absent = amax(abs(lam - lam_v)) / lam_scale if not all_valid else xp.zeros_like(prim)
    res = amax(xp.stack([stat_u, stat_s, prim, dual, comp, absent], -1))
    finite = xp.all_last(xp.isfinite(xp.cat([u, sigma, lam, res[:, None]], -1)))
    return xp.where(finite, res, float("inf"))
