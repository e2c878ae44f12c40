"""DAQP (a compiled dual active-set solver made for embedded MPC), one QP at a time: one formulation.

Only the active set is taken from DAQP: its solutions are accurate to about 1e-8, and the exact
solve on its active set gives values and duals to rounding. Used by the ``"daqp"`` backend and by
the ``"active"`` backend for its stragglers, on both entries, in one formulation: per QP, the
variables ``z = [u, sigma]`` with the input bounds and the slacks' nonnegativity as DAQP's simple
bounds and the present state rows as its general rows (:func:`daqp_active_set_host`). The host
entry passes the small path's :class:`~torch_rlmpc.qp.small_qp.SmallQP` (with a shared theta's
dense form cached), the torch entry (:func:`daqp_active_sets`) the numpy views of its
:class:`~torch_rlmpc.qp.condensed.MPCQP` (:class:`~torch_rlmpc.solvers.arrays.QPArrays`).
"""
from __future__ import annotations

from typing import Optional, Tuple

import numpy as np
import torch
from torch import Tensor

from torch_rlmpc.qp.condensed import MPCQP, dense_form, rows_rhs, rows_times
from torch_rlmpc.qp.masks import active_rows
from torch_rlmpc.qp.small_qp import dense_of
from torch_rlmpc.qp.tolerances import DAQP_INF
from torch_rlmpc.solvers.arrays import QPArrays
from torch_rlmpc.validation import dense_chunk, dense_qp_bytes


def daqp_active_sets(qp: MPCQP) -> Tuple[Tensor, Tensor]:
    """Active sets found by DAQP for a torch QP, one QP at a time (:func:`daqp_active_sets_host` on
    its :class:`~torch_rlmpc.solvers.arrays.QPArrays`): ``(mask (n, m) bool, found (n,) bool)`` on
    the QP's device."""
    mask, found = daqp_active_sets_host(QPArrays(qp))
    dev = qp.H.device
    return torch.from_numpy(mask).to(dev), torch.from_numpy(found).to(dev)


def _daqp_dense(qp, i: int, rows):
    """DAQP's form of QP ``i``'s theta part: ``(Hd (nz, nz), Ad (k, nz), lower (nz + k,))``, nz = n_u + m2
    and k the present state rows (cached on a shared theta's :class:`~torch_rlmpc.qp.small_qp.Param`):
    :func:`~torch_rlmpc.qp.condensed.dense_form`'s Hessian and state rows. ``qp``: a
    :class:`~torch_rlmpc.qp.small_qp.SmallQP` or :class:`~torch_rlmpc.solvers.arrays.QPArrays`.

    The slacks' nonnegativity and the input bounds are DAQP's simple bounds; the state rows its
    general rows (absent ones left out)."""
    p = qp.param
    if p is not None and p.daqp is not None:
        return p.daqp
    m2 = qp.m2
    if p is not None:
        Hd, Gd = dense_of(p)                # the cached dense form (its zeroed absent rows are not taken)
    else:
        pi = 0 if qp.H.shape[0] == 1 else i
        Hd, Gd = dense_form(qp.H[pi:pi + 1], qp.T[pi:pi + 1], qp.rho)
        Hd, Gd = Hd[0], Gd[0]
    Ad = np.ascontiguousarray(np.concatenate([Gd[:m2][qp.has_up], Gd[m2:2 * m2][qp.has_lo]], 0))
    out = (Hd, Ad, rows[3])
    if p is not None:
        p.daqp = out
    return out


def daqp_active_sets_host(qp) -> Tuple[np.ndarray, np.ndarray]:
    """DAQP's active sets, one QP at a time: ``(mask (n, m), found (n,))``. ``qp``: a
    :class:`~torch_rlmpc.qp.small_qp.SmallQP` or :class:`~torch_rlmpc.solvers.arrays.QPArrays`.

    A shared theta's QPs (the small path's ``param``) read its cached form
    (:func:`daqp_active_set_host`); QPs with their own theta part have their forms made a chunk at a
    time (:func:`~torch_rlmpc.validation.dense_chunk`: the dense form is ``m`` by ``nz`` per QP), and
    their slacks and active rows read once for the chunk: the same numbers as one QP at a time (the
    forms are copies of H and T; the products are the same per QP)."""
    m = qp.valid.shape[0]
    n, m2, nu = qp.n, qp.m2, qp.nu
    nz = nu + m2
    mask = np.zeros((n, m), dtype=bool)
    found = np.zeros(n, dtype=bool)
    rows = _daqp_rows(qp)
    if qp.param is not None:
        for i in range(n):
            mi = daqp_active_set_host(qp, i, rows)
            if mi is not None:
                mask[i], found[i] = mi, True
        return mask, found
    import daqp
    src, sgn, upper0, lower = rows
    w = qp.w if qp.w.ndim == 2 else qp.w[None]
    shared = qp.H.shape[0] == 1                 # (a theta part of leading dimension 1, shared by the batch)
    step = n if shared else dense_chunk(n, dense_qp_bytes(nz, m))
    for start in range(0, n, step):
        stop = min(n, start + step)
        th = slice(0, 1) if shared else slice(start, stop)
        Hd, Gd = dense_form(qp.H[th], qp.T[th], qp.rho)
        # C-contiguous rows: DAQP reads its arrays' memory as C-ordered (a strided view, such as a
        # row of a concatenation along axis 1, gives it another problem)
        c = np.ascontiguousarray
        Ad = c(np.concatenate([Gd[:, :m2][:, qp.has_up], Gd[:, m2:2 * m2][:, qp.has_lo]], 1))
        del Gd
        qd = c(np.concatenate([qp.q[start:stop], np.broadcast_to(w[:1] if w.shape[0] == 1 else w[start:stop],
                                                                  (stop - start, m2))], 1))
        upper = c(np.concatenate([np.broadcast_to(upper0, (stop - start, nz)), qp.hu[start:stop][:, qp.has_up],
                                  qp.hl[start:stop][:, qp.has_lo]], 1))
        X = np.zeros((stop - start, nz))
        lam = np.zeros((stop - start, m))
        for r in range(stop - start):
            j = 0 if shared else r
            x, _, exitflag, info = daqp.solve(Hd[j], qd[r], Ad[j], upper[r], lower)
            if exitflag >= 1 and x is not None:
                X[r], lam[r], found[start + r] = x, np.maximum(sgn * np.asarray(info["lam"])[src], 0.0), True
        del Hd, Ad
        T = qp.T[th] if not shared else qp.T[:1]
        slack = (rows_rhs(qp.hu[start:stop], qp.hl[start:stop], qp.ub, qp.lb)
                 - rows_times(T, X[:, :nu], X[:, nu:]))
        mask[start:stop] = active_rows(qp, lam, slack) & found[start:stop, None]
    return mask, found


def daqp_active_set_host(qp, i: int = 0, rows: Optional[tuple] = None) -> Optional[np.ndarray]:
    """DAQP's active set of QP ``i`` (a :class:`~torch_rlmpc.qp.small_qp.SmallQP` or
    :class:`~torch_rlmpc.solvers.arrays.QPArrays`), cold (measured: DAQP warm-started from the failed
    guess was slower, 346-366 vs 268-296 us per QP): ``mask (m,)``, or None where DAQP finds none. The
    rows whose dual exceeds their slack (:func:`~torch_rlmpc.qp.masks.active_rows`). A single QP's
    ``dh`` (:func:`~torch_rlmpc.qp.small_qp.one_rhs`) gives its ``[q, w]`` and ``h`` where made (DAQP
    leaves its inputs as they are). ``rows``: :func:`_daqp_rows` of the QP, if known."""
    import daqp
    nu, m2 = qp.nu, qp.m2
    nz = nu + m2
    src, sgn, upper0, _ = _daqp_rows(qp) if rows is None else rows
    p = qp.param
    Hd, Ad, lower = p.daqp if p is not None and p.daqp is not None else _daqp_dense(qp, i, rows or _daqp_rows(qp))
    dh = qp.dh
    upper = np.concatenate([upper0, qp.hu[i][qp.has_up], qp.hl[i][qp.has_lo]])
    w = qp.w
    qd = dh[:nz] if dh is not None else np.concatenate([qp.q[i], w if w.ndim == 1 else w[min(i, w.shape[0] - 1)]])
    x, _, exitflag, info = daqp.solve(Hd, qd, Ad, upper, lower)
    if exitflag < 1 or x is None:
        return None
    full = np.maximum(sgn * np.asarray(info["lam"])[src], 0.0)      # the duals in the rows' order
    if p is not None:                                                # G z in one product (absent rows 0)
        Gz = (p.dense if p.dense is not None else dense_of(p))[1] @ x
    else:
        Gz = rows_times(qp.T[min(i, qp.T.shape[0] - 1)], x[None, :nu], x[None, nu:])[0]
    h = dh[nz:] if dh is not None else rows_rhs(qp.hu[i:i + 1], qp.hl[i:i + 1], qp.ub, qp.lb)[0]
    return active_rows(qp, full, h - Gz)


def _daqp_rows(qp) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Where each row's dual sits in DAQP's multipliers (simple bounds on ``z = [u, sigma]``, then the
    present state rows) and its sign, the simple bounds' upper ends ``[ub, DAQP_INF]`` and every
    row's lower end ``[lb, 0, -DAQP_INF]``: ``(src (m,), sign (m,), upper0 (nz,), lower (nz + k,))``, k
    the present state rows; absent rows read a zero sign. Made once per row layout and input bounds,
    what they are a function of (a :class:`~torch_rlmpc.qp.small_qp.SmallQP`'s and a torch QP's,
    :class:`~torch_rlmpc.solvers.arrays.QPArrays`, alike)."""
    key = (qp.layout, qp.ub.tobytes(), qp.lb.tobytes())
    out = _ROWS.get(key)
    if out is None:
        m2, n_u, nz, m = qp.m2, qp.nu, qp.nu + qp.m2, qp.valid.shape[0]
        vu, vl = qp.valid[:m2], qp.valid[m2:2 * m2]
        nvu = int(vu.sum())
        src, sgn = np.zeros(m, dtype=np.int64), np.zeros(m)
        src[:m2][vu], sgn[:m2][vu] = nz + np.arange(nvu), 1.0
        src[m2:2 * m2][vl], sgn[m2:2 * m2][vl] = nz + nvu + np.arange(int(vl.sum())), 1.0
        src[2 * m2:3 * m2], sgn[2 * m2:3 * m2] = n_u + np.arange(m2), -1.0
        src[3 * m2:3 * m2 + n_u], sgn[3 * m2:3 * m2 + n_u] = np.arange(n_u), 1.0
        src[3 * m2 + n_u:], sgn[3 * m2 + n_u:] = np.arange(n_u), -1.0
        lower = np.concatenate([qp.lb, np.zeros(m2), np.full(nvu + int(vl.sum()), -DAQP_INF)])
        out = (src, sgn, np.concatenate([qp.ub, np.full(m2, DAQP_INF)]), lower)
        if len(_ROWS) >= ROWS_CACHE:
            _ROWS.pop(next(iter(_ROWS)))
        _ROWS[key] = out
    return out


ROWS_CACHE = 16
"""Row maps (:func:`_daqp_rows`) kept, by row layout and input bounds."""
_ROWS: dict = {}
