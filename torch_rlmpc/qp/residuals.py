"""The KKT residuals of a primal-dual point of the structured MPC QP.

:func:`kkt_residual` checks a point on the problem's own scale (it decides statuses);
:func:`relative_residual` is the solvers' cheaper, scale-free stopping measure.
"""
from __future__ import annotations

from typing import Tuple

import torch
from torch import Tensor

from torch_rlmpc.qp.condensed import MPCQP
from torch_rlmpc.qp.xp import namespace_of


def mask_rows(qp: MPCQP, v: Tensor, fill: float = 0.0) -> Tensor:
    """``v (n, m)`` with the absent rows set to ``fill``."""
    if qp.all_valid:
        return v
    return torch.where(qp.valid, v, torch.full_like(v, fill))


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
    amax, maximum = xp.amax, xp.maximum
    h = qp.h()
    slack = h - qp.G_times(u, sigma)
    if not all_valid:
        slack = xp.where(qp.valid, slack, 0.0)
    num = maximum(maximum(maximum(amax(abs(r_u)), amax(abs(r_s))), amax(xp.clamp_min(-slack, 0.0))),
                  maximum(amax(xp.clamp_min(-lam_v, 0.0)), abs((lam_v * slack).sum(-1))))
    if not all_valid:
        num = maximum(num, amax(abs(lam - lam_v)))
    scale = 1.0 + maximum(amax(abs(qp.q)), amax(abs(qp.w))) + amax(abs(h)) + amax(abs(lam_v))
    res = num / scale
    # a non-finite entry of the point makes res NaN or inf (it reaches H u, rho sigma or G' lam)
    bad = ~xp.isfinite(res)
    if xp.branch_free or bad.any():          # (no host sync on the torch path)
        res, num = xp.where(bad, float("inf"), res), xp.where(bad, float("inf"), num)
    return res, num, slack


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
    with torch.no_grad():
        lam_v = mask_rows(qp, lam)
        gu, gs = qp.GT_times(lam_v)
        Hu = (qp.H @ u.unsqueeze(-1)).squeeze(-1)
        r_u = Hu + qp.q + gu
        r_s = qp.rho * sigma + qp.w + gs
        stat_u = amax(r_u.abs()) / (1.0 + torch.maximum(torch.maximum(amax(Hu.abs()), amax(qp.q.abs())),
                                                         amax(gu.abs())))
        stat_s = amax(r_s.abs()) / (1.0 + torch.maximum(torch.maximum(amax(qp.w.abs()), qp.rho * amax(sigma.abs())),
                                                         amax(gs.abs())))
        Tu = (qp.T @ u.unsqueeze(-1)).squeeze(-1)
        n = u.shape[0]
        ub, lb = qp.ub.expand(n, -1), qp.lb.expand(n, -1)
        h = torch.cat([qp.hu, qp.hl, sigma.new_zeros(sigma.shape), ub, -lb], dim=-1)
        Gz = torch.cat([Tu - sigma, -Tu - sigma, -sigma, u, -u], dim=-1)
        st = Tu.abs() + sigma.abs()
        row_scale = 1.0 + torch.cat([st + qp.hu.abs(), st + qp.hl.abs(), sigma.abs(), ub.abs(), lb.abs()], dim=-1)
        slack = mask_rows(qp, h - Gz)
        lam_scale = 1.0 + amax(lam_v.abs())
        prim = amax((-slack).clamp(min=0) / row_scale)
        dual = amax((-lam_v).clamp(min=0)) / lam_scale
        comp = amax(lam_v.clamp(min=0) * slack.clamp(min=0) / row_scale) / lam_scale
        absent = amax((lam - lam_v).abs()) / lam_scale if not qp.all_valid else torch.zeros_like(prim)
        res = torch.stack([stat_u, stat_s, prim, dual, comp, absent], dim=-1).amax(-1)
        finite = torch.isfinite(u).all(-1) & torch.isfinite(sigma).all(-1) & torch.isfinite(lam).all(-1)
        return torch.where(finite & torch.isfinite(res), res, torch.full_like(res, float("inf")))
