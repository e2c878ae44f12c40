"""The KKT conditions of the structured MPC QP: the check, the active set, and the one exact solve on it.

Everything here is a pure function of an :class:`~torch_rlmpc.qp.MPCQP` and a primal-dual point:

- :func:`kkt_residual` checks a point on the problem's own scale (it decides statuses);
  :func:`relative_residual` is the solvers' cheaper, scale-free stopping measure.
- :func:`solve_on_active_set` solves the QP *exactly* with a given set of rows held active. It is the
  only KKT solve of the library: the ``"active"`` backend iterates it, :func:`refine` applies it to
  another backend's point, :func:`certify` decides every backend's final status with it, and
  :func:`polish` runs it with autograd on, which makes any backend's solution differentiable (its
  derivative is the implicit-function derivative of the QP's solution).
- :func:`reduce_active_set` makes a degenerate active set (linearly dependent rows) well-posed.
- :func:`canonical_duals` fixes the one free choice among optimal duals (see there).

What a status means (:func:`certify`): a sample is OK only if its point is the exact solution of the
QP on an active set whose reduced KKT system is well-posed (linearly independent equality rows,
well-conditioned), *and* that point passes the scaled KKT check of :func:`kkt_residual` at the
backend's ``accept_tol``. The same rule holds with and without autograd, so a status never depends
on whether gradients were asked for; a differentiable solve differentiates exactly that system, and
only for OK samples (the others get exactly zero gradients: :func:`polish`). A QP that is not convex
(or whose data are not finite) is FAILED before any solver sees it (:func:`hessian_reason`); the
reasons of every status other than OK are :class:`FailureReason` values.

Reduced problem. Per slack coordinate j (state coordinate k at time i) the active rows decide one of
three modes: *free* (no state bound active, sigma_j = 0), *equality* (the bound holds with equality,
sigma_j = 0) or *penalty* (the bound is violated in the plan, sigma_j = +-T_j u - h_j > 0 and its dual
is w_j + rho sigma_j). Eliminating sigma leaves a QP in u with the equality rows (state bounds in
equality mode, active input bounds), solved through its Schur complement::

    Hp u + qp + C' mu = 0,   C_E u = d_E,   mu_not_E = 0

with ``Hp`` the Hessian plus the penalty rows' ridge terms. Rows whose T is zero (x_0, and x_1 for Q)
are constants: their mode follows from the data and is imposed directly.

Degenerate active sets. When more bounds are held than the inputs can satisfy independently (every
input saturated and a predicted state exactly on its bound, duplicated rows), the equality rows are
linearly dependent: the primal solution is still unique but the multipliers form a polytope, and the
KKT system on that set is singular. :func:`reduce_active_set` moves the multipliers to a vertex of
that polytope (a crossover, as from an interior point to a basic solution): along a null vector of
the dependent rows until a multiplier reaches a bound (an input bound's 0; a state row's 0, which
frees the row, or its weight w_j, which puts it in penalty mode), until the remaining rows are
independent. The reduced system reproduces the solution, is well-posed, and its derivative is that
of one of the solution map's adjacent pieces: a one-sided derivative where the solution map has a
kink (it lies between the one-sided finite differences), the derivative where it has none.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace as _dc_replace
from enum import IntEnum
from typing import Dict, List, Optional, Sequence, Tuple

import torch
from torch import Tensor

from .qp import MPCQP
from .tolerances import BOUND_TOL, FAST_ACCEPT, LOOSE_RANK_TOL, RANK_TOL, SCHUR_REG

EXCLUDED = (1, 2, 3)
"""The :class:`FailureReason` values (S_NOT_PSD, HESSIAN_NOT_PD, NOT_FINITE) whose QPs are not solved."""



class SolveStatus(IntEnum):
    """Per-sample status of a solve."""

    OK = 0
    """The exact solution on a well-posed active set, passing the scaled KKT check."""
    INACCURATE = 1
    """A finite point that is not certified: its KKT residual exceeds the tolerance, or no well-posed
    active set reproduces it (its derivative cannot be trusted)."""
    FAILED = 2
    """No usable point: a non-convex QP, non-finite data or solution, or a solver failure far from a
    solution. Results of FAILED samples are NaN."""


class FailureReason(IntEnum):
    """Per-sample reason of a status other than OK (``NONE`` for OK samples)."""

    NONE = 0
    S_NOT_PSD = 1
    HESSIAN_NOT_PD = 2
    NOT_FINITE = 3
    SOLVER_FAILED = 4
    KKT_VIOLATED = 5
    DEGENERATE = 6
    ILL_CONDITIONED = 7


REASON_TEXT: Dict[int, str] = {
    FailureReason.NONE: "ok",
    FailureReason.S_NOT_PSD: "the QP is not convex: the terminal cost S is not positive semidefinite",
    FailureReason.HESSIAN_NOT_PD: ("the condensed Hessian is not (numerically) positive definite: the QP is not convex, "
                                   "or too ill-conditioned to factor (e.g. an unstable A over a long horizon)"),
    FailureReason.NOT_FINITE: "the QP's data are not finite (overflow: e.g. an unstable A over a long horizon)",
    FailureReason.SOLVER_FAILED: "the solver returned no usable point (failed factorisation or no finite solution)",
    FailureReason.KKT_VIOLATED: "the KKT conditions do not hold at the returned point (residual above accept_tol)",
    FailureReason.DEGENERATE: ("no well-posed active set reproduces the point (linearly dependent or "
                               "ill-conditioned active rows): its derivative cannot be trusted"),
    FailureReason.ILL_CONDITIONED: ("the condensed Hessian is too ill-conditioned (condition number above 1e12, e.g. "
                                    "an unstable A over a long horizon): its solution and derivative cannot be trusted"),
}
"""A sentence per :class:`FailureReason`."""


class MPCSolveError(RuntimeError):
    """Raised by :class:`~torch_rlmpc.mpc.ParametricMPC` with ``on_failure="raise"`` when samples are not OK.

    Attributes:
        indices: the batch indices of the samples that are not OK.
        status: their :class:`SolveStatus` values; ``reasons``: their :class:`FailureReason` values.
    """

    def __init__(self, message: str, indices: Sequence[int] = (), status: Sequence[int] = (),
                 reasons: Sequence[int] = ()):
        super().__init__(message)
        self.indices, self.status, self.reasons = list(indices), list(status), list(reasons)


class MPCSolveWarning(RuntimeWarning):
    """Warned by :class:`~torch_rlmpc.mpc.ParametricMPC` with ``on_failure="warn"`` when samples are not OK."""


def describe_failures(status: Tensor, reason: Optional[Tensor], residual: Optional[Tensor] = None,
                      limit: int = 8) -> Tuple[str, List[int]]:
    """A message naming the samples that are not OK and why, and their indices."""
    st = status.detach().cpu()
    idx = (st != int(SolveStatus.OK)).nonzero().flatten().tolist()
    rs = reason.detach().cpu() if reason is not None else None
    parts = []
    for i in idx[:limit]:
        text = REASON_TEXT.get(int(rs[i]), "unknown") if rs is not None else "see status"
        r = None if residual is None else float(residual[i])
        res = "" if r is None or not math.isfinite(r) else f", residual {r:.3g}"
        parts.append(f"sample {i}: {SolveStatus(int(st[i])).name} ({text}{res})")
    more = f"; and {len(idx) - limit} more" if len(idx) > limit else ""
    return f"{len(idx)} of {st.numel()} MPC solves are not OK: " + "; ".join(parts) + more, idx


@dataclass
class QPSolution:
    """Solution of a batch of structured QPs.

    Attributes:
        u: ``(n, n_u)`` free inputs.
        sigma: ``(n, m2)`` slacks.
        lam: ``(n, m)`` inequality duals (row order of :class:`~torch_rlmpc.problem.RowLayout`; 0 on absent rows).
        status: ``(n,)`` int64, values of :class:`SolveStatus`.
        residual: ``(n,)`` the KKT residual the status was judged by: :func:`kkt_residual`, except
            for exact active-set solutions whose :func:`relative_residual` (times its scale) bounds it
            far below the tolerance, which keep the latter (a backend's own, uncertified solution
            holds its :func:`relative_residual`).
        iterations: iterations used by the backend.
        fallback: ``(n,)`` bool, samples the ``"active"`` backend handed to the interior point (None
            for the other backends).
        reason: ``(n,)`` int64 :class:`FailureReason` (set by :func:`certify`; None before).
        mask: ``(n, m)`` bool, the (normalised, well-posed) active set whose exact solution is the
            point (to ``accept_tol``), where ``exact``; None when unknown. A differentiable solve
            differentiates the system on it.
        exact: ``(n,)`` bool, ``mask`` is well-posed and reproduces the point.
        bound: ``(n,)`` the largest absolute KKT violation of an exact solution (the numerator of
            :func:`relative_residual`; inf where unknown), or None: :func:`certify` skips the scaled
            check where it is far below the tolerance (it bounds every term of that check).
    """

    u: Tensor
    sigma: Tensor
    lam: Tensor
    status: Tensor
    residual: Tensor
    iterations: int
    fallback: Optional[Tensor] = None
    reason: Optional[Tensor] = None
    mask: Optional[Tensor] = None
    exact: Optional[Tensor] = None
    bound: Optional[Tensor] = None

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


def relative_residual(qp: MPCQP, u: Tensor, sigma: Tensor, lam: Tensor, with_bound: bool = False):
    """The solvers' own stopping measure: a relative KKT residual ``(n,)``.

    The maximum of stationarity ``||H z + q + G' lam||_inf``, primal infeasibility
    ``||max(G z - h, 0)||_inf``, dual infeasibility ``||max(-lam, 0)||_inf`` and complementarity
    ``|lam' (h - G z)|``, each divided by ``1 + ||q, w||_inf + ||h||_inf + ||lam||_inf``. Cheap and
    scale-free, it decides when an iteration may stop and which of two points is better; it does not
    decide a status (one huge term of the QP hides a violated bound in it): :func:`kkt_residual` does.
    With ``with_bound`` also returns the numerator (the largest absolute violation), ``(res, bound)``.
    """
    res, num, _ = _relative_parts(qp, u, sigma, lam)
    return (res, num) if with_bound else res


def _relative_parts(qp: MPCQP, u: Tensor, sigma: Tensor, lam: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
    """:func:`relative_residual`, its numerator, and the slacks ``h - G z`` (0 on absent rows)."""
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
        num = torch.stack([stat, prim, dual, comp, absent], dim=-1).amax(-1)
        res = num / scale
        # a non-finite entry of the point makes res NaN or inf (it reaches H u, rho sigma or G' lam)
        bad = ~torch.isfinite(res)
        inf = torch.full_like(res, float("inf"))
        return torch.where(bad, inf, res), torch.where(bad, inf, num), slack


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
        lam_v = _mask_rows(qp, lam)
        gu, gs = qp.GT_times(lam_v)
        Hu = (qp.H @ u.unsqueeze(-1)).squeeze(-1)
        r_u = Hu + qp.q + gu
        r_s = qp.rho * sigma + qp.w + gs
        stat_u = _amax(r_u.abs()) / (1.0 + torch.maximum(torch.maximum(_amax(Hu.abs()), _amax(qp.q.abs())),
                                                         _amax(gu.abs())))
        stat_s = _amax(r_s.abs()) / (1.0 + torch.maximum(torch.maximum(_amax(qp.w.abs()), qp.rho * _amax(sigma.abs())),
                                                         _amax(gs.abs())))
        Tu = (qp.T @ u.unsqueeze(-1)).squeeze(-1)
        n = u.shape[0]
        ub, lb = qp.ub.expand(n, -1), qp.lb.expand(n, -1)
        h = torch.cat([qp.hu, qp.hl, sigma.new_zeros(sigma.shape), ub, -lb], dim=-1)
        Gz = torch.cat([Tu - sigma, -Tu - sigma, -sigma, u, -u], dim=-1)
        st = Tu.abs() + sigma.abs()
        row_scale = 1.0 + torch.cat([st + qp.hu.abs(), st + qp.hl.abs(), sigma.abs(), ub.abs(), lb.abs()], dim=-1)
        slack = _mask_rows(qp, h - Gz)
        lam_scale = 1.0 + _amax(lam_v.abs())
        prim = _amax((-slack).clamp(min=0) / row_scale)
        dual = _amax((-lam_v).clamp(min=0)) / lam_scale
        comp = _amax(lam_v.clamp(min=0) * slack.clamp(min=0) / row_scale) / lam_scale
        absent = _amax((lam - lam_v).abs()) / lam_scale if not qp.all_valid else torch.zeros_like(prim)
        res = torch.stack([stat_u, stat_s, prim, dual, comp, absent], dim=-1).amax(-1)
        finite = torch.isfinite(u).all(-1) & torch.isfinite(sigma).all(-1) & torch.isfinite(lam).all(-1)
        return torch.where(finite & torch.isfinite(res), res, torch.full_like(res, float("inf")))


def status_of(residual: Tensor, accept_tol: float, failed: Optional[Tensor] = None) -> Tensor:
    """``(n,)`` int64 :class:`SolveStatus`: OK at most ``accept_tol``, INACCURATE above, FAILED when
    not finite or ``failed``. (A backend's preliminary status; :func:`certify` decides the final one.)"""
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


def _on_bound(qp: MPCQP, tol: float = BOUND_TOL) -> Tuple[Tensor, Tensor]:
    """Constant state rows sitting on their upper / lower bound (``|h| <= tol``): ``(n, m2)`` bools."""
    const = qp.constant_rows()
    on_up = const & (qp.hu.detach().abs() <= tol)
    on_lo = const & (qp.hl.detach().abs() <= tol) & ~on_up
    if not qp.all_valid:
        on_up = on_up & qp.has_up
        on_lo = on_lo & qp.has_lo
    return on_up, on_lo


def consistent_parts(parts, score_parts, has, const, cup, clo, where):
    """The rule of :func:`normalise` on a mask's five parts ``(up, lo, nn, bu, bl)``, for torch
    tensors and numpy arrays alike (``where`` is ``torch.where`` or ``np.where``): absent rows
    dropped (``has = (has_up, has_lo)``, or None when every row is present), at most one of up/lo and
    of bu/bl (by ``score_parts`` when given, else up and bu win), constant rows decided by the signs
    ``cup = hu < 0``, ``clo = hl < 0``. Returns the five parts."""
    up, lo, nn, bu, bl = parts
    if has is not None:
        up, lo = up & has[0], lo & has[1]
        cup, clo = cup & has[0], clo & has[1]
    if score_parts is not None:
        su, sl, _, sbu, sbl = score_parts
        both = up & lo
        up, lo = up & ~(both & (sl > su)), lo & ~(both & (sl <= su))
        bboth = bu & bl
        bu, bl = bu & ~(bboth & (sbl > sbu)), bl & ~(bboth & (sbl <= sbu))
    else:
        lo = lo & ~up
        bl = bl & ~bu
    up = where(const, cup, up)
    lo = where(const, clo & ~cup, lo)
    nn = where(const, ~(cup | clo), nn)
    return up, lo, nn, bu, bl


def normalise(qp: MPCQP, mask: Tensor, score: Optional[Tensor] = None, half_constant: bool = False) -> Tensor:
    """Make a mask consistent: no absent row, at most one of up/lo per state row and of bu/bl per
    input (by ``score`` when given), constant rows decided by the data, and the nonnegativity row
    active unless the row is in penalty mode.

    With ``half_constant``, a constant row sitting on its bound (``|h| <= BOUND_TOL``, see
    :func:`canonical_duals`) gets both its bound row and its nonnegativity row: the *half* mode of
    :func:`solve_on_active_set`, whose derivative is the mean of the two one-sided derivatives.
    """
    has = None if qp.all_valid else (qp.has_up, qp.has_lo)
    up, lo, nn, bu, bl = consistent_parts(_split(qp, mask), None if score is None else _split(qp, score), has,
                                          qp.constant_rows(), qp.hu < 0, qp.hl < 0, torch.where)
    if half_constant:
        on_up, on_lo = _on_bound(qp)
        up = torch.where(on_up, torch.ones_like(up), torch.where(on_lo, torch.zeros_like(up), up))
        lo = torch.where(on_lo, torch.ones_like(lo), torch.where(on_up, torch.zeros_like(lo), lo))
        nn = nn | on_up | on_lo
    # a free row (neither bound active) has sigma = 0: its nonnegativity row is active
    nn = nn | ~(up | lo)
    return torch.cat([up, lo, nn, bu, bl], dim=-1)


@dataclass
class _System:
    """The reduced KKT system of a batch of QPs on their active sets (see the module docstring)."""

    up: Tensor
    lo: Tensor
    bu: Tensor
    bl: Tensor
    pen: Tensor        # (n, m2) penalty weight of each slack row (1, or 0.5 in half mode)
    eqs: Tensor        # (n, m2) 1.0 on equality-mode rows
    r: Tensor          # (n, m2, n_u) signed T rows
    hr: Tensor         # (n, m2)
    C: Tensor          # (n, m2 + n_u, n_u) all candidate equality rows
    d: Tensor          # (n, m2 + n_u)
    E: Tensor          # (n, m2 + n_u) 1.0 on the equality rows
    Hp: Tensor         # (n, n_u, n_u) the Hessian with the penalty rows' ridge terms
    L: Tensor          # Cholesky factor of Hp
    info: Tensor
    z0: Tensor         # L^-1 (-qv)


def _system(qp: MPCQP, mask: Tensor, half: bool = False) -> _System:
    up, lo, nn, bu, bl = _split(qp, mask)
    dt = qp.H.dtype
    side = up | lo
    sgn = 1.0 - 2.0 * lo.to(dt)                                        # +1 upper, -1 lower
    eq = side & nn
    if half:
        hc = eq & qp.constant_rows()
        eq = eq & ~hc
        pen = (side & ~nn).to(dt) + 0.5 * hc.to(dt)
    else:
        pen = (side & ~nn).to(dt)
    eqs = eq.to(dt)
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
    z0 = torch.linalg.solve_triangular(L, -qv.unsqueeze(-1), upper=False)      # L^-1 (-qv)
    return _System(up=up, lo=lo, bu=bu, bl=bl, pen=pen, eqs=eqs, r=r, hr=hr, C=C, d=d, E=E, Hp=Hp, L=L, info=info,
                   z0=z0)


def _compact(E: Tensor) -> Tuple[Tensor, Tensor, int]:
    """The first kmax columns of a stable sort hold each sample's equality rows: ``(order, valid, kmax)``."""
    counts = E.sum(-1)
    kmax = int(counts.max()) if E.shape[0] > 0 else 0
    order = torch.sort(E, dim=-1, descending=True, stable=True).indices[:, :kmax]      # (n, kmax)
    valid = (torch.arange(kmax, device=E.device).unsqueeze(0) < counts.unsqueeze(-1)).to(E.dtype)
    return order, valid, kmax


PROBES: Dict[Tuple[int, torch.dtype, str], Tensor] = {}


def probe(k: int, dtype: torch.dtype, device) -> Tensor:
    """A fixed generic unit vector of length k (no symmetry a null vector could be orthogonal to)."""
    key = (k, dtype, str(device))
    if key not in PROBES:
        v = torch.frac(torch.arange(1, k + 1, dtype=torch.float64) * 0.6180339887498949 + 0.1) - 0.5
        PROBES[key] = (v / v.norm().clamp(min=1e-300)).to(dtype=dtype, device=device)
    return PROBES[key]


def _well_conditioned(Lf: Tensor, A: Tensor, valid: Optional[Tensor] = None) -> Tensor:
    """``(n,)`` bool: SPD A (Cholesky factor Lf) has an estimated condition number of at most ``1 / RANK_TOL``.

    With a fixed generic unit vector p, ``p' A^-1 p = ||Lf^-1 p||^2 <= 1 / lam_min`` and
    ``max diag(A) <= lam_max``: the estimate ``max diag(A) ||Lf^-1 p||^2`` never exceeds the true
    condition number, so a well-conditioned matrix is never flagged; an ill-conditioned one is caught
    unless p is nearly orthogonal to its weakest direction (the probe has no symmetry: not for
    duplicated rows, whose weakest direction is e_i - e_j). One triangular solve. ``valid`` restricts
    A to its valid coordinates (A block-diagonal with identity padding elsewhere); a sample without
    any valid coordinate is well-conditioned. NaN gives False.
    """
    with torch.no_grad():
        n, k = A.shape[0], A.shape[-1]
        if k == 0 or n == 0:
            return torch.ones(n, dtype=torch.bool, device=A.device)
        dia = A.detach().diagonal(dim1=-2, dim2=-1)
        x = probe(k, A.dtype, A.device)
        if valid is not None:
            x, dia = x * valid, dia * valid
        y = torch.linalg.solve_triangular(Lf.detach(), x.unsqueeze(-1).expand(n, k, 1), upper=False)
        est = dia.abs().amax(-1) * (y * y).sum((-2, -1))
        if valid is None:
            return est <= 1.0 / RANK_TOL
        # the probe restricted to the valid rows is not a unit vector: its squared norm scales the bound
        return (est <= (x * x).sum(-1) / RANK_TOL) | (valid[:, 0] == 0)


class _Factors:
    """The Schur complement factorisation of one :func:`_solve`, to judge its well-posedness on demand."""

    def __init__(self, Ls, S, valid, base):
        self.Ls, self.S, self.valid, self.base = Ls, S, valid, base

    def well(self, sel: Optional[Tensor] = None) -> Tensor:
        """``(n,)`` bool: the factorisations succeeded without regularisation and the Schur complement
        of the equality rows is well conditioned (:func:`_well_conditioned`; the Hessian's own
        conditioning is checked once per solve, :func:`hessian_reason`). Computed for the samples in
        ``sel`` (bool) only, False elsewhere; all by default."""
        if self.Ls is None:
            return self.base if sel is None else self.base & sel
        if sel is None:
            return self.base & _well_conditioned(self.Ls, self.S, self.valid)
        idx = sel.nonzero().squeeze(-1)
        w = torch.zeros_like(self.base)
        w[idx] = self.base[idx] & _well_conditioned(self.Ls[idx], self.S[idx], self.valid[idx])
        return w


def _solve(qp: MPCQP, mask: Tensor, half: bool = False, check: bool = True):
    """:func:`solve_on_active_set` plus well-posedness (:meth:`_Factors.well`).

    Returns ``(u, sigma, lam, ok, well (n,) bool)``; with ``check=False`` the last item is the
    :class:`_Factors`, whose ``well()`` computes it when needed."""
    sy = _system(qp, mask, half)
    dt = qp.H.dtype
    L, info, z0, C, d, E = sy.L, sy.info, sy.z0, sy.C, sy.d, sy.E
    nu = qp.nu
    # compact the equality rows: the first kmax columns of a stable sort hold each sample's active
    # rows (padding rows are masked out), so the Schur complement is (kmax x kmax), not (m2 + n_u)^2
    order, valid, kmax = _compact(E)
    base = (info == 0)
    Ls = S = None
    if kmax == 0:
        u = torch.linalg.solve_triangular(L.transpose(-1, -2), z0, upper=True).squeeze(-1)
        mu = torch.zeros_like(E)
        ok_s = torch.ones_like(info, dtype=torch.bool)
    else:
        Cc = torch.gather(C, 1, order.unsqueeze(-1).expand(-1, -1, nu)) * valid.unsqueeze(-1)
        dc = torch.gather(d, 1, order) * valid
        Z = torch.linalg.solve_triangular(L, Cc.transpose(-1, -2), upper=False)        # (n, n_u, kmax)
        S = Z.transpose(-1, -2) @ Z + torch.diag_embed(1.0 - valid)
        rhs = valid * ((Z.transpose(-1, -2) @ z0).squeeze(-1) - dc)
        Ls, info_s = torch.linalg.cholesky_ex(S)
        bad = info_s != 0
        base = base & ~bad
        if bool(bad.any()):
            # dependent or inconsistent equality rows (too many bounds held at once): a regularised
            # solve gives a point whose huge multipliers send the offending rows to penalty mode at
            # the next update; such a point never passes the KKT check unless it is a solution
            scale = S.detach().diagonal(dim1=-2, dim2=-1).abs().amax(-1).clamp(min=1.0)
            reg = (SCHUR_REG * scale * bad.to(dt)).view(-1, 1, 1) * torch.diag_embed(valid)
            Ls, info_s = torch.linalg.cholesky_ex(S + reg)
        muc = torch.cholesky_solve(rhs.unsqueeze(-1), Ls)                             # (n, kmax, 1)
        u = torch.linalg.solve_triangular(L.transpose(-1, -2), z0 - Z @ muc, upper=True).squeeze(-1)
        mu = torch.zeros_like(E).scatter(1, order, muc.squeeze(-1) * valid)
        ok_s = info_s == 0
    m2 = qp.m2
    pen, eqs, r, hr, w, rho = sy.pen, sy.eqs, sy.r, sy.hr, qp.w, qp.rho
    mu_s, mu_b = mu[:, :m2], mu[:, m2:]
    sigma = pen * ((r @ u.unsqueeze(-1)).squeeze(-1) - hr)
    lam_side = eqs * mu_s + pen * (w + rho * sigma)
    lam_up = lam_side * sy.up.to(dt)
    lam_lo = lam_side * sy.lo.to(dt)
    lam_nn = (1.0 - pen) * (w - eqs * mu_s)
    lam = torch.cat([lam_up, lam_lo, lam_nn, mu_b * sy.bu.to(dt), mu_b * sy.bl.to(dt)], dim=-1)
    ok = (info == 0) & ok_s
    fac = _Factors(Ls, S, valid, base & ok)
    return u, sigma, lam, ok, (fac.well() if check else fac)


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
    u, sigma, lam, ok, _ = _solve(qp, mask)
    return u, sigma, lam, ok


def reduce_active_set(qp: MPCQP, mask: Tensor, lam: Tensor, rank_tol: float = RANK_TOL) -> Tensor:
    """A well-posed active set with the same solution as a degenerate one: ``(n, m)`` bool.

    Crossover of the multipliers to a vertex of the optimal multiplier set (module docstring). The
    multipliers of the equality rows are bounded: an input bound's by ``mu >= 0``, a state row's (in
    equality mode) by ``0 <= mu <= w_j`` (its nonnegativity row carries ``w_j - mu``). Starting from
    the point's duals ``lam``, while the rows strictly inside their bounds are linearly dependent, the
    multipliers move along a null vector of those rows (which keeps stationarity) to the nearest bound;
    a row at a bound leaves the equality set: an input bound is dropped, a state row becomes free
    (``mu = 0``) or a penalty row (``mu = w_j``). Samples whose equality rows are independent are
    returned unchanged. The caller re-solves on the result and checks it (a wrong guess of ``lam``
    costs a flagged sample, never a wrong answer).

    Args:
        qp: n QPs; mask: ``(n, m)`` normalised active sets; lam: ``(n, m)`` duals of the point.
    """
    with torch.no_grad():
        sy = _system(qp, mask)
        n, m2, nu = qp.n, qp.m2, qp.nu
        dt, dev = qp.H.dtype, qp.H.device
        order, valid, kmax = _compact(sy.E)
        if kmax == 0:
            return mask
        L = qp.layout
        lam_side = torch.where(sy.lo, lam[:, L.lo], lam[:, L.up])
        lam_b = torch.where(sy.bl, lam[:, L.bl], lam[:, L.bu])
        mu0 = torch.cat([lam_side, lam_b], dim=-1)
        hi0 = torch.cat([qp.w.expand(n, m2), torch.full((n, nu), float("inf"), dtype=dt, device=dev)], dim=-1)
        Cc = torch.gather(sy.C, 1, order.unsqueeze(-1).expand(-1, -1, nu)) * valid.unsqueeze(-1)
        Z = torch.linalg.solve_triangular(sy.L, Cc.transpose(-1, -2), upper=False)
        S = Z.transpose(-1, -2) @ Z
        hi = torch.gather(hi0, 1, order)
        vb = valid > 0
        mu = torch.minimum(torch.gather(mu0, 1, order).clamp(min=0.0), hi)
        mu = torch.where(vb, mu, torch.zeros_like(mu))
        tau = 1e-9 * (1.0 + _amax(torch.where(torch.isfinite(hi), hi, mu).abs()))                  # (n,)
        diagS = S.diagonal(dim1=-2, dim2=-1)

        def dependent(F):
            Fd = F.to(dt)
            scale = _amax(torch.where(F, diagS, torch.zeros_like(diagS))).clamp(min=torch.finfo(dt).tiny)
            Sf = S * Fd.unsqueeze(-1) * Fd.unsqueeze(-2) + torch.diag_embed((1.0 - Fd) * (2.0 * scale + 1.0).unsqueeze(-1))
            ev, V = torch.linalg.eigh(Sf)
            return F.any(-1) & (ev[:, 0] <= rank_tol * scale), V[:, :, 0] * Fd

        dep, _ = dependent(vb)
        touched = dep.clone()
        if not bool(dep.any()):
            return mask
        inside = vb & (mu > tau.unsqueeze(-1)) & (mu < hi - tau.unsqueeze(-1))
        F = torch.where(touched.unsqueeze(-1), inside, vb)
        inf = torch.full_like(mu, float("inf"))
        for _ in range(kmax):
            dep, v = dependent(F)
            if not bool(dep.any()):
                break
            vmax = _amax(v.abs()).clamp(min=torch.finfo(dt).tiny)
            nz = F & (v.abs() > 1e-10 * vmax.unsqueeze(-1))
            zero = torch.zeros_like(mu)
            tgt_p = torch.where(v > 0, hi, zero)
            tgt_n = torch.where(v > 0, zero, hi)
            safe_v = torch.where(nz, v, torch.ones_like(v))
            tp = torch.where(nz, (tgt_p - mu) / safe_v, inf)
            tn = torch.where(nz, (tgt_n - mu) / safe_v, -inf)
            tp = torch.where(torch.isnan(tp), inf, tp)
            tn = torch.where(torch.isnan(tn), -inf, tn)
            tpos, ip = tp.min(-1)
            tneg, ineg = tn.max(-1)
            use_pos = tpos <= -tneg
            t = torch.where(use_pos, tpos, tneg)
            blk = torch.where(use_pos, ip, ineg)
            go = dep & torch.isfinite(t)
            t = torch.where(go, t, torch.zeros_like(t))
            mu = mu + t.unsqueeze(-1) * v
            target = torch.where(use_pos, tgt_p.gather(1, blk[:, None])[:, 0], tgt_n.gather(1, blk[:, None])[:, 0])
            cur = mu.gather(1, blk[:, None])[:, 0]
            mu = mu.scatter(1, blk[:, None], torch.where(go, target, cur)[:, None])
            hit = torch.zeros_like(F).scatter(1, blk[:, None], go[:, None])
            at_bound = (mu <= tau.unsqueeze(-1)) | (mu >= hi - tau.unsqueeze(-1))
            F = F & ~hit & ~(go.unsqueeze(-1) & at_bound)
            if not bool(go.any()):
                break
        at_hi = vb & ~F & torch.isfinite(hi) & (mu >= 0.5 * hi)
        # back to the rows' order
        keep = torch.zeros(n, m2 + nu, dtype=torch.bool, device=dev).scatter(1, order, F & vb)
        to_pen = torch.zeros_like(keep).scatter(1, order, at_hi)
        was = sy.E > 0
        drop = was & ~keep & touched.unsqueeze(-1)
        up, lo, nn, bu, bl = (t.clone() for t in _split(qp, mask))
        drop_s, pen_s = drop[:, :m2], to_pen[:, :m2] & drop[:, :m2]
        free_s = drop_s & ~pen_s
        up, lo = up & ~free_s, lo & ~free_s
        nn = (nn & ~pen_s) | free_s
        drop_b = drop[:, m2:]
        bu, bl = bu & ~drop_b, bl & ~drop_b
        return torch.cat([up, lo, nn, bu, bl], dim=-1)


def pdas_mask(qp: MPCQP, u: Tensor, sigma: Tensor, lam: Tensor, c: float, slack: Optional[Tensor] = None) -> Tensor:
    """The next active set of the primal-dual active-set rule ``lam + c (G z - h) > 0``, normalised.

    ``slack``: ``h - G z`` if already known (from :func:`_relative_parts`; the same numbers)."""
    score = lam + c * (qp.G_times(u, sigma) - qp.h()) if slack is None else lam - c * slack
    return normalise(qp, score > 0, score)


def refine(qp: MPCQP, u: Tensor, sigma: Tensor, lam: Tensor, residual: Tensor, with_mask: bool = False):
    """Re-solve exactly on the active set of a primal-dual point; keep it where the KKT residual drops.

    ``residual`` and the result's residual are :func:`relative_residual` values.
    Returns ``(u, sigma, lam, residual)`` (new tensors, same shapes), and with ``with_mask`` also
    ``(mask (n, m), exact (n,))``: the active set and where the kept point is its well-posed exact solution.
    """
    with torch.no_grad():
        mask = normalise(qp, active_mask(qp, u, sigma, lam))
        uu, ss, ll, ok, well = _solve(qp, mask)
        res = relative_residual(qp, uu, ss, ll)
        better = ok & (res < residual)
        b = better.unsqueeze(-1)
        out = (torch.where(b, uu, u), torch.where(b, ss, sigma), torch.where(b, ll, lam),
               torch.where(better, res, residual))
        return out + (mask, better & well) if with_mask else out


def hessian_reason(qp: MPCQP) -> Tensor:
    """``(n,)`` int64 :class:`FailureReason` of the QP data alone: NOT_FINITE where a tensor of the QP is
    not finite, HESSIAN_NOT_PD where the condensed Hessian has no Cholesky factor, ILL_CONDITIONED
    where its estimated condition number exceeds ``1 / RANK_TOL``, else NONE. (The Hessian of every
    reduced system is the condensed Hessian plus positive semidefinite penalty terms: at least as
    well conditioned, up to the tiny slack ridge, so this one check covers them all.)"""
    with torch.no_grad():
        R = FailureReason
        L, info = torch.linalg.cholesky_ex(qp.H)
        bad = ~_well_conditioned(L, qp.H) | (info != 0)         # NaN / inf data are not well conditioned
        if not bool(bad.any()):
            return torch.zeros(qp.n, dtype=torch.int64, device=qp.H.device)
        reason = torch.where(bad, torch.full_like(info, int(R.ILL_CONDITIONED)), torch.zeros_like(info))
        reason = torch.where(info != 0, torch.full_like(info, int(R.HESSIAN_NOT_PD)), reason).to(torch.int64)
        return torch.where(_data_finite(qp), reason, torch.full_like(reason, int(R.NOT_FINITE)))


def _data_finite(qp: MPCQP) -> Tensor:
    """``(n,)`` bool: every tensor of the QP is finite."""
    return (torch.isfinite(qp.H).flatten(1).all(-1) & torch.isfinite(qp.q).all(-1)
            & torch.isfinite(qp.T).flatten(1).all(-1) & torch.isfinite(qp.hu).all(-1)
            & torch.isfinite(qp.hl).all(-1) & torch.isfinite(qp.const))




def _exact_near(qp: MPCQP, u: Tensor, sigma: Tensor, lam: Tensor, accept_tol: float, max_iter: int = 3):
    """The exact solution on a well-posed active set near a primal-dual point, where one is found.

    Starts from the point's active set (rows whose dual exceeds their slack: an interior point's
    nearly active rows can be misjudged), re-solves exactly and checks; where that does not pass, on
    the set :func:`reduce_active_set` makes of it (numerically dependent rows at
    :data:`LOOSE_RANK_TOL`); what still does not pass moves by the primal-dual active-set rule, up to
    ``max_iter`` times. Returns ``(u, sigma, lam, mask, certified, residual)``.
    """
    n = qp.n
    mask = normalise(qp, active_mask(qp, u, sigma, lam))
    out_u, out_s, out_l = u.clone(), sigma.clone(), lam.clone()
    out_m = mask.clone()
    out_r = torch.full((n,), float("inf"), dtype=u.dtype, device=u.device)
    certified = torch.zeros(n, dtype=torch.bool, device=u.device)
    idx = torch.arange(n, device=u.device)
    sub, lam_p = qp, lam
    for it in range(max_iter):
        uu, ss, ll, _, well = _solve(sub, mask)
        res = kkt_residual(sub, uu, ss, ll)
        bad = ~(well & (res <= accept_tol))
        if bool(bad.any()):
            k = bad.nonzero().squeeze(-1)
            sk = sub.select(k)
            m1 = reduce_active_set(sk, mask[k], lam_p[k], rank_tol=LOOSE_RANK_TOL)
            changed = (m1 != mask[k]).any(-1)
            if bool(changed.any()):
                c = changed.nonzero().squeeze(-1)
                u2, s2, l2, _, w2 = _solve(sk.select(c), m1[c])
                r2 = kkt_residual(sk.select(c), u2, s2, l2)
                better = w2 & (r2 <= accept_tol)
                if bool(better.any()):
                    t = k[c[better]]
                    uu, ss, ll, well, res, mask = uu.clone(), ss.clone(), ll.clone(), well.clone(), res.clone(), mask.clone()
                    uu[t], ss[t], ll[t], well[t], res[t] = u2[better], s2[better], l2[better], True, r2[better]
                    mask[t] = m1[c[better]]
        good = well & (res <= accept_tol)
        if bool(good.any()):
            g = idx[good]
            out_u[g], out_s[g], out_l[g], out_m[g], out_r[g] = uu[good], ss[good], ll[good], mask[good], res[good]
            certified[g] = True
        rest = ~good & torch.isfinite(res)
        if not bool(rest.any()) or it + 1 == max_iter:
            break
        if not bool(rest.all()):
            sub, uu, ss, ll, idx, lam_p = sub.select(rest), uu[rest], ss[rest], ll[rest], idx[rest], lam_p[rest]
        mask = pdas_mask(sub, uu, ss, ll, 1.0)
    return out_u, out_s, out_l, out_m, certified, out_r


def certify(qp: MPCQP, sol: QPSolution, accept_tol: float, reason: Optional[Tensor] = None) -> QPSolution:
    """The final status of a backend's solution (module docstring: what a status means).

    A sample that is not already the well-posed exact solution on a known active set (``sol.exact``)
    and passing the check is re-solved exactly near its point (:func:`_exact_near`: on its point's
    active set, on the set :func:`reduce_active_set` makes of it where that system is singular, and
    a few primal-dual active-set updates where it does not pass). The sample is certified where that
    system is well-posed and its solution passes :func:`kkt_residual` at ``accept_tol``; its
    solution replaces the backend's point only where that one does not pass (a passing point keeps
    its values and duals, so certifying never moves a good solution). Then:
    OK = exact and passing; FAILED = a preset ``reason`` in :data:`EXCLUDED` (non-convex or non-finite
    data; by default :func:`hessian_reason`), no finite point, or a backend failure whose point does
    not pass; INACCURATE otherwise (residual above ``accept_tol``; passing but not reproducible on a
    well-posed active set: DEGENERATE; or an ILL_CONDITIONED Hessian, whatever the point). Sets
    ``status``, ``reason``, ``mask``, ``exact`` and ``residual``.
    """
    with torch.no_grad():
        n, m = qp.n, qp.m
        dev = qp.H.device
        pre = hessian_reason(qp) if reason is None else reason
        excluded = (pre == 1) | (pre == 2) | (pre == 3)                 # EXCLUDED: no solution to certify
        capped = (pre != 0) & ~excluded                                 # ILL_CONDITIONED: at best INACCURATE
        u, sigma, lam = sol.u, sol.sigma, sol.lam
        exact = sol.exact if sol.exact is not None else torch.zeros(n, dtype=torch.bool, device=dev)
        mask = sol.mask if sol.mask is not None else torch.zeros(n, m, dtype=torch.bool, device=dev)
        if sol.exact is not None and sol.bound is not None:
            # fast path: an exact active-set solution has complementarity to rounding by construction,
            # and its largest absolute violation bounds every other term of the scaled check (whose
            # denominators are at least 1): no need to compute the latter
            fast = exact & (pre == 0) & (sol.bound <= FAST_ACCEPT * accept_tol)
            if bool(fast.all()):
                zeros = torch.zeros(n, dtype=torch.int64, device=dev)
                return sol.replace(status=zeros, reason=zeros.clone(), exact=exact.clone())
        else:
            fast = torch.zeros(n, dtype=torch.bool, device=dev)
        residual = torch.where(fast, sol.residual, kkt_residual(qp, u, sigma, lam))
        finite = torch.isfinite(residual)
        need = ~(exact & (residual <= accept_tol)) & finite & ~excluded
        if bool(need.any()):
            j = need.nonzero().squeeze(-1)
            sub = qp.select(j)
            uu, ss, ll, m0, certified, res = _exact_near(sub, u[j], sigma[j], lam[j], accept_tol)
            # the exact point replaces the backend's only where that one does not pass: a passing
            # point keeps its values and duals (on a degenerate set optimal duals are not unique),
            # and only its differentiation uses the (reduced) set found here
            take = certified & (residual[j] > accept_tol)
            if bool(certified.any()):
                exact, mask = exact.clone(), mask.clone()
                c = j[certified]
                exact[c], mask[c] = True, m0[certified]
            if bool(take.any()):
                t = j[take]
                u, sigma, lam, residual = u.clone(), sigma.clone(), lam.clone(), residual.clone()
                u[t], sigma[t], lam[t], residual[t] = uu[take], ss[take], ll[take], res[take]
        passing = residual <= accept_tol
        ok = exact & passing & (pre == 0) & finite
        was_failed = sol.status == int(SolveStatus.FAILED)
        failed = excluded | ~finite | (was_failed & ~passing)
        R = FailureReason
        rs = torch.full((n,), int(R.DEGENERATE), dtype=torch.int64, device=dev)
        rs = torch.where(~passing, torch.full_like(rs, int(R.KKT_VIOLATED)), rs)
        rs = torch.where(was_failed & ~passing, torch.full_like(rs, int(R.SOLVER_FAILED)), rs)
        rs = torch.where(~finite, torch.full_like(rs, int(R.SOLVER_FAILED)), rs)
        if not bool(finite.all()):
            rs = torch.where(~finite & ~_data_finite(qp), torch.full_like(rs, int(R.NOT_FINITE)), rs)
        rs = torch.where(excluded | (capped & ~failed), pre.to(torch.int64), rs)
        rs = torch.where(ok, torch.zeros_like(rs), rs)
        status = torch.where(ok, torch.full_like(rs, int(SolveStatus.OK)),
                             torch.where(failed, torch.full_like(rs, int(SolveStatus.FAILED)),
                                         torch.full_like(rs, int(SolveStatus.INACCURATE))))
        return sol.replace(u=u, sigma=sigma, lam=lam, residual=residual, status=status, reason=rs,
                           mask=mask, exact=exact & ok)


def _gated(qp: MPCQP, keep: Tensor) -> MPCQP:
    """The QP with autograd cut for the samples not in ``keep``: their gradients are exactly zero,
    whatever (NaN, inf) a backward through their part of a solve computes."""
    if bool(keep.all()):
        return qp
    k1, k2 = keep.view(-1, 1), keep.view(-1, 1, 1)

    def g(t, k):
        return torch.where(k, t, t.detach()) if t.requires_grad else t
    return _dc_replace(qp, H=g(qp.H, k2), q=g(qp.q, k1), w=g(qp.w, k1), T=g(qp.T, k2), hu=g(qp.hu, k1),
                       hl=g(qp.hl, k1))


def polish(qp: MPCQP, sol: QPSolution, tol: Optional[float] = None, accept_tol: float = 1e-6) -> QPSolution:
    """The solution re-solved on its certified active set with autograd on: differentiable in ``qp``'s tensors.

    Only OK samples are differentiated: each is re-solved on the well-posed active set that
    :func:`certify` found for it (constant rows sitting on their bound in the half mode of
    :func:`normalise`, so that the derivative there is the mean of the one-sided ones, as
    :func:`canonical_duals` makes it for the Lagrangian route); this reproduces the point to rounding
    and its derivative is the implicit-function derivative of the QP's solution map. Every other
    sample keeps its point without a gradient path (its gradients are exactly zero, never NaN), and
    the status is not changed: the same inputs give the same status with and without autograd. A
    solution that was not certified yet (``sol.exact`` None) is certified first. ``tol`` is unused
    (kept for compatibility).
    """
    if sol.exact is None or sol.reason is None or sol.mask is None:
        sol = certify(qp, sol, accept_tol)
    ok = sol.status == int(SolveStatus.OK)
    with torch.no_grad():
        base = torch.where(ok.unsqueeze(-1), sol.mask, torch.zeros_like(sol.mask))
        mask = normalise(qp, base, half_constant=True)
    u, sigma, lam, solved, well = _solve(_gated(qp, ok), mask, half=True)
    residual = kkt_residual(qp, u.detach(), sigma.detach(), lam.detach())
    good = ok & solved & well & (residual <= accept_tol)
    k = good.unsqueeze(-1)
    u = torch.where(k, u, sol.u.detach())
    sigma = torch.where(k, sigma, sol.sigma.detach())
    lam = torch.where(k, lam, sol.lam).detach().clamp(min=0.0)
    residual = torch.where(good, residual, sol.residual)
    lost = ok & ~good          # not expected: the same system as certify's, so the same point
    status = torch.where(lost, torch.full_like(sol.status, int(SolveStatus.INACCURATE)), sol.status)
    reason = torch.where(lost, torch.full_like(sol.reason, int(FailureReason.DEGENERATE)), sol.reason)
    return sol.replace(u=u, sigma=sigma, lam=lam, residual=residual, status=status, reason=reason)


def canonical_duals(qp: MPCQP, sol: QPSolution, tol: float = BOUND_TOL) -> QPSolution:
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
    on_up, on_lo = _on_bound(qp, tol)
    if not bool((on_up | on_lo).any()):
        return sol
    lam = sol.lam.clone()
    lup, llo, lnn = lam[:, :m2], lam[:, m2:2 * m2], lam[:, 2 * m2:3 * m2]
    half = 0.5 * (lup + llo + lnn)
    lup.copy_(torch.where(on_up, half, lup))
    llo.copy_(torch.where(on_lo, half, llo))
    lnn.copy_(torch.where(on_up | on_lo, half, lnn))
    return sol.replace(lam=lam)
