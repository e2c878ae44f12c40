"""The KKT conditions of the structured MPC QP: the check, the active set, and the one exact solve on it.

Everything here is a pure function of an :class:`~torch_rlmpc.qp.MPCQP` and a primal-dual point:

- :func:`kkt_residual` checks a point; :func:`status_of` turns residuals into a :class:`SolveStatus`.
- :func:`solve_on_active_set` solves the QP *exactly* with a given set of rows held active. It is the
  only KKT solve of the library: the ``"active"`` backend iterates it, :func:`refine` applies it to
  another backend's point, and :func:`polish` runs it with autograd on, which makes any backend's
  solution differentiable (its derivative is the implicit-function derivative of the QP's solution).
- :func:`canonical_duals` fixes the one free choice among optimal duals (see there).

Reduced problem. Per slack coordinate j (state coordinate k at time i) the active rows decide one of
three modes: *free* (no state bound active, sigma_j = 0), *equality* (the bound holds with equality,
sigma_j = 0) or *penalty* (the bound is violated in the plan, sigma_j = +-T_j u - h_j > 0 and its dual
is w_j + rho sigma_j). Eliminating sigma leaves a QP in u with the equality rows (state bounds in
equality mode, active input bounds), solved through its Schur complement::

    Hp u + qp + C' mu = 0,   C_E u = d_E,   mu_not_E = 0

with ``Hp`` the Hessian plus the penalty rows' ridge terms. Rows whose T is zero (x_0, and x_1 for Q)
are constants: their mode follows from the data and is imposed directly.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import Optional, Tuple

import torch
from torch import Tensor

from .qp import MPCQP


class SolveStatus(IntEnum):
    """Per-sample status of a solve."""

    OK = 0
    """KKT residual within tolerance."""
    INACCURATE = 1
    """Finite solution whose KKT residual exceeds the tolerance."""
    FAILED = 2
    """Non-finite solution or a failed factorisation."""


@dataclass
class QPSolution:
    """Solution of a batch of structured QPs.

    Attributes:
        u: ``(n, n_u)`` free inputs.
        sigma: ``(n, m2)`` slacks.
        lam: ``(n, m)`` inequality duals (row order of :class:`~torch_rlmpc.problem.RowLayout`; 0 on absent rows).
        status: ``(n,)`` int64, values of :class:`SolveStatus`.
        residual: ``(n,)`` relative KKT residual.
        iterations: iterations used by the backend.
        fallback: ``(n,)`` bool, samples the ``"active"`` backend handed to the interior point (None
            for the other backends).
    """

    u: Tensor
    sigma: Tensor
    lam: Tensor
    status: Tensor
    residual: Tensor
    iterations: int
    fallback: Optional[Tensor] = None

    def replace(self, **changes) -> "QPSolution":
        d = dict(self.__dict__)
        d.update(changes)
        return QPSolution(**d)


def _mask_rows(qp: MPCQP, v: Tensor, fill: float = 0.0) -> Tensor:
    """``v (n, m)`` with the absent rows set to ``fill``."""
    if qp.all_valid:
        return v
    return torch.where(qp.valid, v, torch.full_like(v, fill))


def _amax(v: Tensor) -> Tensor:
    """Max over the last axis, 0 for an empty one: ``(n, k) -> (n,)``."""
    return v.amax(-1) if v.shape[-1] else v.new_zeros(v.shape[:-1])


def kkt_residual(qp: MPCQP, u: Tensor, sigma: Tensor, lam: Tensor) -> Tensor:
    """Relative KKT residual of a candidate primal-dual point: ``(n,)``.

    The maximum of: stationarity ``||H z + q + G' lam||_inf``, primal infeasibility
    ``||max(G z - h, 0)||_inf``, dual infeasibility ``||max(-lam, 0)||_inf`` and complementarity
    ``|lam' (h - G z)|``, each divided by ``1 + ||q, w||_inf + ||h||_inf + ||lam||_inf``. Absent rows
    (infinite bounds) do not count, except that a non-zero dual on one is an error.
    """
    with torch.no_grad():
        lam_v = _mask_rows(qp, lam)
        gu, gs = qp.GT_times(lam_v)
        r_u = (qp.H @ u.unsqueeze(-1)).squeeze(-1) + qp.q + gu
        r_s = qp.rho * sigma + qp.w + gs
        stat = torch.maximum(_amax(r_u.abs()), _amax(r_s.abs()))
        h = qp.h()
        slack = _mask_rows(qp, h - qp.G_times(u, sigma))
        prim = _amax((-slack).clamp(min=0))
        dual = _amax((-lam_v).clamp(min=0))
        comp = (lam_v * slack).sum(-1).abs()
        absent = _amax((lam - lam_v).abs()) if not qp.all_valid else torch.zeros_like(prim)
        scale = 1.0 + torch.maximum(_amax(qp.q.abs()), _amax(qp.w.abs())) + _amax(h.abs()) + _amax(lam_v.abs())
        res = torch.stack([stat, prim, dual, comp, absent], dim=-1).amax(-1) / scale
        finite = torch.isfinite(u).all(-1) & torch.isfinite(sigma).all(-1) & torch.isfinite(lam).all(-1)
        return torch.where(finite, res, torch.full_like(res, float("inf")))


def status_of(residual: Tensor, accept_tol: float, failed: Optional[Tensor] = None) -> Tensor:
    """``(n,)`` int64 :class:`SolveStatus`: OK at most ``accept_tol``, INACCURATE above, FAILED when
    not finite or ``failed``."""
    st = torch.full(residual.shape, int(SolveStatus.OK), dtype=torch.int64, device=residual.device)
    st = torch.where(residual > accept_tol, torch.full_like(st, int(SolveStatus.INACCURATE)), st)
    bad = ~torch.isfinite(residual)
    if failed is not None:
        bad = bad | failed
    return torch.where(bad, torch.full_like(st, int(SolveStatus.FAILED)), st)


def _split(qp: MPCQP, v: Tensor) -> Tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    L = qp.layout
    return v[:, L.up], v[:, L.lo], v[:, L.nn], v[:, L.bu], v[:, L.bl]


def active_mask(qp: MPCQP, u: Tensor, sigma: Tensor, lam: Tensor) -> Tensor:
    """The active set of a primal-dual point: rows whose dual exceeds their slack, ``(n, m)`` bool."""
    slack = qp.h() - qp.G_times(u, sigma)
    act = lam > slack
    return act & qp.valid if not qp.all_valid else act


def normalise(qp: MPCQP, mask: Tensor, score: Optional[Tensor] = None) -> Tensor:
    """Make a mask consistent: no absent row, at most one of up/lo per state row and of bu/bl per
    input (by ``score`` when given), constant rows decided by the data, and the nonnegativity row
    active unless the row is in penalty mode."""
    up, lo, nn, bu, bl = _split(qp, mask)
    if not qp.all_valid:
        up, lo = up & qp.has_up, lo & qp.has_lo
    if score is not None:
        su, sl, _, sbu, sbl = _split(qp, score)
        both = up & lo
        up, lo = up & ~(both & (sl > su)), lo & ~(both & (sl <= su))
        bboth = bu & bl
        bu, bl = bu & ~(bboth & (sbl > sbu)), bl & ~(bboth & (sbl <= sbu))
    else:
        lo = lo & ~up
        bl = bl & ~bu
    const = qp.constant_rows()
    cup, clo = qp.hu < 0, qp.hl < 0
    if not qp.all_valid:
        cup, clo = cup & qp.has_up, clo & qp.has_lo
    up = torch.where(const, cup, up)
    lo = torch.where(const, clo & ~cup, lo)
    nn = torch.where(const, ~(cup | clo), nn)
    # a free row (neither bound active) has sigma = 0: its nonnegativity row is active
    nn = nn | ~(up | lo)
    return torch.cat([up, lo, nn, bu, bl], dim=-1)


def solve_on_active_set(qp: MPCQP, mask: Tensor) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    """Exact solution of the QP with the rows in ``mask`` held active (no check of the other rows).

    Differentiable in the QP's tensors when autograd is on (plain torch operations).

    Args:
        qp: n structured QPs.
        mask: ``(n, m)`` bool, a normalised active set (:func:`normalise`).
    Returns:
        ``(u (n, n_u), sigma (n, m2), lam (n, m), ok (n,))``; ``ok`` is False where the reduced system
        is singular (a degenerate active set), and those samples' outputs are meaningless.
    """
    up, lo, nn, bu, bl = _split(qp, mask)
    dt = qp.H.dtype
    side = up | lo
    sgn = 1.0 - 2.0 * lo.to(dt)                                        # +1 upper, -1 lower
    pen = (side & ~nn).to(dt)
    eqs = (side & nn).to(dt)
    bnd = (bu | bl).to(dt)
    bsgn = 1.0 - 2.0 * bl.to(dt)
    r = sgn.unsqueeze(-1) * qp.T                                       # (n, m2, n_u)
    hr = torch.where(lo, qp.hl, qp.hu)                                 # (n, m2)
    rho, w = qp.rho, qp.w
    Hp = qp.H + rho * (qp.T.transpose(-1, -2) @ (pen.unsqueeze(-1) * qp.T))
    qv = qp.q + ((pen * (w - rho * hr)).unsqueeze(-2) @ r).squeeze(-2)
    nu = qp.nu
    eye = torch.eye(nu, dtype=dt, device=qp.H.device)
    C = torch.cat([r, bsgn.unsqueeze(-1) * eye], dim=1)                # (n, m2 + n_u, n_u)
    d = torch.cat([hr, torch.where(bl, -qp.lb.expand_as(bl), qp.ub.expand_as(bl))], dim=-1)   # (n, m2 + n_u)
    E = torch.cat([eqs, bnd], dim=-1)                                  # (n, m2 + n_u)
    L, info = torch.linalg.cholesky_ex(Hp)
    # compact the equality rows: the first kmax columns of a stable sort hold each sample's active
    # rows (padding rows are masked out), so the Schur complement is (kmax x kmax), not (m2 + n_u)^2
    counts = E.sum(-1)
    kmax = int(counts.max()) if E.shape[0] > 0 else 0
    z0 = torch.linalg.solve_triangular(L, -qv.unsqueeze(-1), upper=False)      # L^-1 (-qv)
    if kmax == 0:
        u = torch.linalg.solve_triangular(L.transpose(-1, -2), z0, upper=True).squeeze(-1)
        mu = torch.zeros_like(E)
        ok_s = torch.ones_like(info, dtype=torch.bool)
    else:
        order = torch.sort(E, dim=-1, descending=True, stable=True).indices[:, :kmax]      # (n, kmax)
        valid = (torch.arange(kmax, device=E.device).unsqueeze(0) < counts.unsqueeze(-1)).to(dt)
        Cc = torch.gather(C, 1, order.unsqueeze(-1).expand(-1, -1, nu)) * valid.unsqueeze(-1)
        dc = torch.gather(d, 1, order) * valid
        Z = torch.linalg.solve_triangular(L, Cc.transpose(-1, -2), upper=False)        # (n, n_u, kmax)
        S = Z.transpose(-1, -2) @ Z + torch.diag_embed(1.0 - valid)
        rhs = valid * ((Z.transpose(-1, -2) @ z0).squeeze(-1) - dc)
        Ls, info_s = torch.linalg.cholesky_ex(S)
        bad = info_s != 0
        if bool(bad.any()):
            # dependent or inconsistent equality rows (too many bounds held at once): a regularised
            # solve gives a point whose huge multipliers send the offending rows to penalty mode at
            # the next update; such a point never passes the KKT check unless it is a solution
            scale = S.detach().diagonal(dim1=-2, dim2=-1).abs().amax(-1).clamp(min=1.0)
            reg = (1e-10 * scale * bad.to(dt)).view(-1, 1, 1) * torch.diag_embed(valid)
            Ls, info_s = torch.linalg.cholesky_ex(S + reg)
        muc = torch.cholesky_solve(rhs.unsqueeze(-1), Ls)                             # (n, kmax, 1)
        u = torch.linalg.solve_triangular(L.transpose(-1, -2), z0 - Z @ muc, upper=True).squeeze(-1)
        mu = torch.zeros_like(E).scatter(1, order, muc.squeeze(-1) * valid)
        ok_s = info_s == 0
    m2 = qp.m2
    mu_s, mu_b = mu[:, :m2], mu[:, m2:]
    sigma = pen * ((r @ u.unsqueeze(-1)).squeeze(-1) - hr)
    lam_side = eqs * mu_s + pen * (w + rho * sigma)
    lam_up = lam_side * up.to(dt)
    lam_lo = lam_side * lo.to(dt)
    lam_nn = (1.0 - pen) * (w - eqs * mu_s)
    lam = torch.cat([lam_up, lam_lo, lam_nn, mu_b * bu.to(dt), mu_b * bl.to(dt)], dim=-1)
    ok = (info == 0) & ok_s
    return u, sigma, lam, ok


def pdas_mask(qp: MPCQP, u: Tensor, sigma: Tensor, lam: Tensor, c: float) -> Tensor:
    """The next active set of the primal-dual active-set rule ``lam + c (G z - h) > 0``, normalised."""
    score = lam + c * (qp.G_times(u, sigma) - qp.h())
    return normalise(qp, score > 0, score)


def refine(qp: MPCQP, u: Tensor, sigma: Tensor, lam: Tensor, residual: Tensor):
    """Re-solve exactly on the active set of a primal-dual point; keep it where the KKT residual drops.

    Returns ``(u, sigma, lam, residual)`` (new tensors, same shapes).
    """
    with torch.no_grad():
        mask = normalise(qp, active_mask(qp, u, sigma, lam))
        uu, ss, ll, ok = solve_on_active_set(qp, mask)
        res = kkt_residual(qp, uu, ss, ll)
        better = ok & (res < residual)
        b = better.unsqueeze(-1)
        return (torch.where(b, uu, u), torch.where(b, ss, sigma), torch.where(b, ll, lam),
                torch.where(better, res, residual))


def polish(qp: MPCQP, sol: QPSolution, tol: float, accept_tol: float) -> QPSolution:
    """The solution re-solved on its active set with autograd on: differentiable in ``qp``'s tensors.

    At a nondegenerate solution this reproduces the point to rounding and its derivative is the
    implicit-function derivative of the QP's solution map. Where the re-solved point is worse than
    the input (a wrong or degenerate active set), the sample keeps the input point and its status is
    recomputed from it.
    """
    with torch.no_grad():
        mask = normalise(qp, active_mask(qp, sol.u, sol.sigma, sol.lam))
    u, sigma, lam, ok = solve_on_active_set(qp, mask)
    residual = kkt_residual(qp, u.detach(), sigma.detach(), lam.detach())
    keep = ok & torch.isfinite(residual) & (residual <= torch.maximum(sol.residual, torch.full_like(residual, tol)))
    k = keep[:, None]
    u = torch.where(k, u, sol.u)
    sigma = torch.where(k, sigma, sol.sigma)
    lam = torch.where(k, lam, sol.lam).detach().clamp(min=0.0)
    residual = torch.where(keep, residual, sol.residual)
    failed = sol.status == int(SolveStatus.FAILED)
    return sol.replace(u=u, sigma=sigma, lam=lam, residual=residual, status=status_of(residual, accept_tol, failed))


def canonical_duals(qp: MPCQP, sol: QPSolution, tol: float = 1e-9) -> QPSolution:
    """Fix the one free choice among optimal duals: constant state rows that sit on their bound.

    A state row whose T row is zero (x_0 = s, and x_1 in Q(s, a)) is a constant. When it sits on its
    bound (``|h| <= tol``), its bound row and its slack's nonnegativity row coincide, and any split
    of their total dual (w_j) between the two is optimal. The value is then not differentiable in
    the bound offsets x_lb / x_ub (one-sided derivatives 0 and w_j); this happens by construction in
    Q(s, pi(s)), where the action that held x_1 on its bound makes x_1 a constant. Every backend
    returns the mean of the two one-sided derivatives: the total is split equally, which is where an
    interior point's central path converges. Values and primal solutions are unchanged.
    """
    m2 = qp.m2
    const = qp.constant_rows()
    on_up = const & (qp.hu.detach().abs() <= tol)
    on_lo = const & (qp.hl.detach().abs() <= tol) & ~on_up
    if not qp.all_valid:
        on_up = on_up & qp.has_up
        on_lo = on_lo & qp.has_lo
    if not bool((on_up | on_lo).any()):
        return sol
    lam = sol.lam.clone()
    lup, llo, lnn = lam[:, :m2], lam[:, m2:2 * m2], lam[:, 2 * m2:3 * m2]
    half = 0.5 * (lup + llo + lnn)
    lup.copy_(torch.where(on_up, half, lup))
    llo.copy_(torch.where(on_lo, half, llo))
    lnn.copy_(torch.where(on_up | on_lo, half, lnn))
    return sol.replace(lam=lam)
