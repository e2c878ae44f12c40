"""Active sets (masks over the rows of :class:`~torch_rlmpc.problem.RowLayout`): the active set of a
point, the rule that makes a mask consistent, and the primal-dual active-set update.
"""
from __future__ import annotations

from typing import Optional, Tuple

from torch import Tensor

from torch_rlmpc.qp.condensed import MPCQP
from torch_rlmpc.qp.tolerances import BOUND_TOL
from torch_rlmpc.qp.xp import namespace_of


def split_mask(qp: MPCQP, v: Tensor) -> Tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The parts ``(up, lo, nn, bu, bl)`` of ``v (n, m)`` (views): ``(n, m2)`` three times, ``(n, n_u)`` twice."""
    L = qp.layout
    return namespace_of(v).split_cols(v, (L.m2, L.m2, L.m2, L.n_u, L.n_u))


def active_rows(qp: MPCQP, lam: Tensor, slack: Tensor) -> Tensor:
    """Rows whose dual exceeds their slack ``h - G z`` (present rows only): ``(n, m)`` bool."""
    act = lam > slack
    return act & qp.valid if not qp.all_valid else act


def active_mask(qp: MPCQP, u: Tensor, sigma: Tensor, lam: Tensor) -> Tensor:
    """The active set of a primal-dual point: rows whose dual exceeds their slack, ``(n, m)`` bool."""
    return active_rows(qp, lam, qp.h() - qp.G_times(u, sigma))


def on_bound(qp: MPCQP, tol: float = BOUND_TOL) -> Tuple[Tensor, Tensor]:
    """Constant state rows sitting on their upper / lower bound (``|h| <= tol``): ``(n, m2)`` bools
    (torch or numpy, as the QP's arrays)."""
    const = qp.constant_rows()
    on_up = const & (abs(qp.hu) <= tol)
    on_lo = const & (abs(qp.hl) <= tol) & ~on_up
    if not qp.all_valid:
        on_up = on_up & qp.has_up
        on_lo = on_lo & qp.has_lo
    return on_up, on_lo


def canonical_lam(qp: MPCQP, lam: Tensor, tol: float = BOUND_TOL) -> Tensor:
    """The duals of :func:`torch_rlmpc.qp.kkt.canonical_duals`: a constant row on its bound gets half the
    total of its bound row, the other bound row and its nonnegativity row on each (``lam`` itself
    when no row is on its bound)."""
    on_up, on_lo = on_bound(qp, tol)
    either = on_up | on_lo
    xp = namespace_of(lam)
    if not bool(xp.any_last(xp.any_last(either))):       # (either (n, m2): any of all)
        return lam
    m2 = qp.m2
    lup, llo, lnn = lam[:, :m2], lam[:, m2:2 * m2], lam[:, 2 * m2:3 * m2]
    half = 0.5 * (lup + llo + lnn)
    return xp.cat([xp.where(on_up, half, lup), xp.where(on_lo, half, llo), xp.where(either, half, lnn),
                   lam[:, 3 * m2:]], -1)


def consistent_parts(parts, score_parts, has, const, cup, clo):
    """The rule of :func:`normalise` on a mask's five parts ``(up, lo, nn, bu, bl)``, for torch
    tensors and numpy arrays alike (the namespace is ``const``'s, ``(n, m2)`` bool): absent rows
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
    where = namespace_of(const).where
    up = where(const, cup, up)
    lo = where(const, clo & ~cup, lo)
    nn = where(const, ~(cup | clo), nn)
    return up, lo, nn, bu, bl


def normalise(qp: MPCQP, mask: Tensor, score: Optional[Tensor] = None, half_constant: bool = False) -> Tensor:
    """Make a mask consistent: no absent row, at most one of up/lo per state row and of bu/bl per
    input (by ``score`` when given), constant rows decided by the data, and the nonnegativity row
    active unless the row is in penalty mode. ``mask``, ``score``: ``(n, m)``; torch or numpy, as the QP's arrays.

    With ``half_constant``, a constant row sitting on its bound (``|h| <= BOUND_TOL``, see
    :func:`canonical_duals`) gets both its bound row and its nonnegativity row: the *half* mode of
    :func:`solve_on_active_set`, whose derivative is the mean of the two one-sided derivatives.
    """
    has = None if qp.all_valid else (qp.has_up, qp.has_lo)
    up, lo, nn, bu, bl = consistent_parts(split_mask(qp, mask), None if score is None else split_mask(qp, score), has,
                                          qp.constant_rows(), qp.hu < 0, qp.hl < 0)
    if half_constant:
        on_up, on_lo = on_bound(qp)
        up, lo = on_up | (up & ~on_lo), on_lo | (lo & ~on_up)       # (on_up and on_lo are disjoint)
        nn = nn | on_up | on_lo
    # a free row (neither bound active) has sigma = 0: its nonnegativity row is active
    nn = nn | ~(up | lo)
    return namespace_of(qp.hu).cat([up, lo, nn, bu, bl], -1)


def pdas_mask(qp: MPCQP, u: Tensor, sigma: Tensor, lam: Tensor, c: float, slack: Optional[Tensor] = None) -> Tensor:
    """The next active set of the primal-dual active-set rule ``lam + c (G z - h) > 0``, normalised.

    ``slack``: ``h - G z`` if already known (from :func:`relative_parts`; the same numbers)."""
    score = lam + c * (qp.G_times(u, sigma) - qp.h()) if slack is None else lam - c * slack
    return normalise(qp, score > 0, score)
