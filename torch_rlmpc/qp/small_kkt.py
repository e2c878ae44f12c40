"""The small path's KKT arithmetic on the host: exact solves on active sets (the reduced system of
:mod:`torch_rlmpc.qp.reduced`, factorised by numpy and LAPACK) and the KKT residual of a point, in numpy.

These are the host forms of :func:`torch_rlmpc.qp.kkt.solve_reduced` and
:func:`torch_rlmpc.qp.residuals.relative_parts` (the same formulas, written once over an array namespace
where they can be; the cached factorisations of one theta's QP are the host's own). What iterates
them is a solver's: the backends' host entries (``solve_host``, :mod:`torch_rlmpc.solvers`) return a
:class:`HostSolution`.

One QP of a cached theta (the controller in the loop) has its own forms on 1-D arrays and floats:
:func:`normalise_one`, :func:`solve_one`, :func:`residual_one`, reading the QP's dense ``[q, w, h]``
made once (``SmallQP.dh``); :func:`normalise`, :func:`solve_on` and :func:`residual` call them for
such a QP in a batch of one.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np
from scipy.linalg import lapack

from torch_rlmpc.qp import masks
from torch_rlmpc.qp.reduced import (assemble, compact, compacted, condition_ok, duals, probe_np, schur_ridge,
                                    system_parts)
from torch_rlmpc.qp.residuals import relative_parts
from torch_rlmpc.qp.small_qp import MASK_CACHE, Param, SmallQP, dense_of, lu_solve, one_rhs, rall, rmax, rmin, rsum
from torch_rlmpc.qp.xp import NP


@dataclass
class HostSolution:
    """What a backend's small-batch host entry returns: certified exact solutions of every QP of a
    :class:`~torch_rlmpc.qp.small_qp.SmallQP` batch of n (the host form of
    :class:`~torch_rlmpc.qp.status.QPSolution`, every sample OK).

    Attributes:
        u: ``(n, n_u)`` free inputs; sigma: ``(n, m2)`` slacks; lam: ``(n, m)`` duals (not yet canonical).
        mask: ``(n, m)`` bool, the active set each solution is exact on.
        residual: ``(n,)`` relative KKT residual; bound: ``(n,)`` its numerator (largest absolute violation).
        iterations: exact solves of the longest-running sample.
        slack: ``(n, m)`` ``h - G z`` at the solution.
        fallback: whether the backend reports a ``fallback (n,)`` mask (all False here), as its torch
            entry's :class:`~torch_rlmpc.qp.status.QPSolution` does.
    """

    u: np.ndarray
    sigma: np.ndarray
    lam: np.ndarray
    mask: np.ndarray
    residual: np.ndarray
    bound: np.ndarray
    iterations: int
    slack: np.ndarray
    fallback: bool = False


def normalise(qp: SmallQP, mask: np.ndarray, score: Optional[np.ndarray] = None) -> np.ndarray:
    """:func:`torch_rlmpc.qp.kkt.normalise` (without the half mode): ``(n, m)`` bool."""
    if score is None and qp.n == 1 and qp.param is not None:
        one_rhs(qp)
        return normalise_one(qp, mask)[0]
    return masks.normalise(qp, mask, score)


def normalise_one(qp: SmallQP, mask: np.ndarray) -> Tuple[np.ndarray, bytes]:
    """:func:`normalise` of a warm start ``mask (1, m)`` of one QP of a cached theta (``qp.dh`` made):
    ``(mask (1, m), its bytes)`` (the key of its factorisation, :func:`solve_one`). The result depends
    on the mask and the signs of the constant rows only: it is kept by those."""
    p = qp.param
    key = mask.tobytes() + (qp.dh[p.cr_h] < 0).tobytes()
    out = p.norm.get(key)
    if out is None:
        out = masks.normalise(qp, mask)
        out = (out, out.tobytes())
        if len(p.norm) >= MASK_CACHE:
            p.norm.pop(next(iter(p.norm)))
        p.norm[key] = out
    return out


def solve_on(qp: SmallQP, mask: np.ndarray):
    """The exact solution on the active sets ``mask (n, m)``: ``(u, sigma, lam, well (n,) bool)``.

    The reduced system of :mod:`torch_rlmpc.qp.reduced` (:func:`~torch_rlmpc.qp.reduced.system_parts`,
    :func:`~torch_rlmpc.qp.reduced.compact`, :func:`~torch_rlmpc.qp.reduced.assemble`, the same ridge and
    condition estimate), factorised by numpy's batched LU solves. ``well``: the Schur complement of
    the equality rows is well conditioned; where it is not, the point is meaningless."""
    if qp.n == 1 and qp.param is not None:
        out = _solve_cached(qp, mask)
        if out is not None:
            return out
    n = qp.n
    sy = system_parts(qp, mask)
    Hp, qv = sy.Hp, sy.qv
    order, valid, kmax = compact(sy.E)
    if kmax == 0:
        u = lu_solve(Hp, -qv[..., None])[..., 0]
        mu = np.zeros(sy.E.shape, dtype=sy.E.dtype)        # (np.zeros_like and np.ones: Python frames)
        well = np.zeros(n, dtype=bool)
        well[:] = True
    else:
        Cc, dc = compacted(sy, order, valid)                         # (n, kmax, n_u), (n, kmax)
        Y = lu_solve(Hp, np.concatenate([-qv[..., None], Cc.transpose(0, 2, 1)], axis=-1))
        y0, W = Y[..., :1], Y[..., 1:]                                   # Hp^-1 (-qv), Hp^-1 Cc'
        Sm = Cc @ W
        ii = np.arange(kmax)
        Sm[:, ii, ii] += 1.0 - valid
        rhs = valid * (Cc @ y0)[..., 0] - dc
        p = probe_np(kmax) * valid
        bad = np.zeros(n, dtype=bool)
        rp = np.concatenate([rhs[..., None], p[..., None]], axis=-1)     # (n, kmax, 2): np.stack's, in one call
        try:
            Z = lu_solve(Sm, rp)
        except np.linalg.LinAlgError:
            for i in range(n):
                try:
                    np.linalg.cholesky(Sm[i])
                    np.linalg.solve(Sm[i], rhs[i])
                except np.linalg.LinAlgError:
                    bad[i] = True
            Sm[:, ii, ii] += schur_ridge(Sm, bad, valid)
            Z = lu_solve(Sm, rp)
        muc = Z[..., 0]
        well = (condition_ok(Sm.diagonal(0, -2, -1) * valid, rsum(p * Z[..., 1], -1), rsum(p * p, -1))
                | (valid[:, 0] == 0)) & ~bad
        u = (y0 - W @ muc[..., None])[..., 0]
        mu = NP.put_cols(sy.E, order, muc * valid)
    sigma, lam = assemble(qp, sy, u, mu)
    return u, sigma, lam, well & rall(np.isfinite(u), -1)


@dataclass
class _Operator:
    """The reduced KKT system of one active set of one theta, factorised (see :func:`solve_on`)."""

    up: np.ndarray          # (m2,) bool, and lo, bu, bl likewise
    lo: np.ndarray
    bu: np.ndarray
    bl: np.ndarray
    pen: np.ndarray         # (m2,) float
    eqs: np.ndarray         # (m2,) float
    r: np.ndarray           # (m2, n_u) signed T rows
    rp: np.ndarray          # (n_u, m2) r' diag(pen)
    LH: np.ndarray          # Cholesky factor of Hp
    s_idx: np.ndarray       # equality-mode state rows
    b_idx: np.ndarray       # held input bounds
    C: np.ndarray           # (k, n_u) the equality rows
    bval: np.ndarray        # (len(b_idx),) their bound values
    W: np.ndarray           # (n_u, k) Hp^-1 C'
    LS: Optional[np.ndarray]  # Cholesky factor of the Schur complement C Hp^-1 C'
    well: bool
    p_idx: np.ndarray       # penalty-mode state rows, and where their data and duals sit:
    p_pos: np.ndarray       # ... their right-hand side in [hu; hl]
    pos_pen: np.ndarray     # ... their dual in lam
    rpp: np.ndarray         # (n_u, len(p_idx)) their signed T rows, transposed
    w_p: np.ndarray         # their weights
    s_pos: np.ndarray       # the equality rows' right-hand side in [hu; hl]
    pos_side: np.ndarray    # ... their dual in lam (up or lo block)
    pos_nn: np.ndarray      # ... their nonnegativity row in lam
    pos_b: np.ndarray       # the held input bounds' duals in lam
    d0: np.ndarray          # (k,) the equality rows' right-hand sides with the state rows' left 0
    lam0: np.ndarray        # (m,) the duals' constant part (w on free rows' nn, on equality rows' nn, on penalty rows)


def _operator(p: "Param", mask: np.ndarray, key: Optional[bytes] = None) -> Optional[_Operator]:
    """The factorised system of active set ``mask (m,)`` (``key``: its bytes, if known) for the theta of
    ``p`` (cached); None where a factorisation fails (a degenerate set: the vectorised :func:`solve_on`
    regularises it)."""
    if key is None:
        key = mask.tobytes()
    op = p.ops.get(key, False)
    if op is not False:
        return op
    qp = p.qp0
    k = qp.k
    m2, n_u = k.m2, k.n_u
    sy = system_parts(qp, mask[None])
    up, lo, bu, bl, pen, eqs, r = sy.up[0], sy.lo[0], sy.bu[0], sy.bl[0], sy.pen[0], sy.eqs[0], sy.r[0]
    e_idx = sy.E[0].nonzero()[0]                        # the equality rows (state rows, then input bounds)
    s_idx, b_idx = e_idx[e_idx < m2], e_idx[e_idx >= m2] - m2
    C, bval = sy.C[0][e_idx], sy.d[0][m2 + b_idx]
    LH, info = lapack.dpotrf(sy.Hp[0], lower=1, clean=1)
    op = None
    if info == 0:
        W, _ = lapack.dpotrs(LH, C.T.copy(), lower=1) if C.shape[0] else (np.zeros((n_u, 0)), 0)
        LS, well = None, True
        if C.shape[0]:
            Sm = C @ W
            LS, info_s = lapack.dpotrf(Sm, lower=1, clean=1)
            if info_s == 0:
                pr = probe_np(C.shape[0])
                y, _ = lapack.dpotrs(LS, pr, lower=1)
                well = bool(condition_ok(Sm.diagonal()[None], np.array([pr @ y]), pr @ pr)[0])
            else:
                LS = None
        if LS is not None or not C.shape[0]:
            # reduced.duals in index form: its constant part (sigma = 0, mu = 0) and where mu and
            # the penalty rows' slacks enter
            lam0 = duals(qp, sy, np.zeros((1, m2)), np.zeros((1, m2 + n_u)))[0]
            p_idx = pen.nonzero()[0]          # (one call: np.flatnonzero of a 1-D array)
            lo_i = lo.astype(np.int64)
            pos_pen = p_idx + m2 * lo_i[p_idx]
            op = _Operator(up=up, lo=lo, bu=bu, bl=bl, pen=pen, eqs=eqs, r=r, rp=(r * pen[:, None]).T, LH=LH,
                           s_idx=s_idx, b_idx=b_idx, C=C, bval=bval, W=W, LS=LS, well=well,
                           p_idx=p_idx, p_pos=p_idx + m2 * lo_i[p_idx], pos_pen=pos_pen,
                           rpp=np.ascontiguousarray(r[p_idx].T), w_p=k.w[p_idx],
                           s_pos=s_idx + m2 * lo_i[s_idx], pos_side=s_idx + m2 * lo_i[s_idx], pos_nn=2 * m2 + s_idx,
                           pos_b=np.where(bl[b_idx], 3 * m2 + n_u + b_idx, 3 * m2 + b_idx),
                           d0=np.concatenate([np.zeros(len(s_idx)), bval]), lam0=lam0)
    if len(p.ops) >= MASK_CACHE:
        p.ops.pop(next(iter(p.ops)))
    p.ops[key] = op
    return op


def _solve_cached(qp: SmallQP, mask: np.ndarray):
    """:func:`solve_on` for one QP of a cached theta, by its cached factorisation; None if there is none."""
    key = mask[0].tobytes()
    if _operator(qp.param, mask[0], key) is None:
        return None
    one_rhs(qp)
    z, lam, well = solve_one(qp, mask[0], key)      # (its factorisation found again by the key)
    n_u = qp.k.n_u
    return z[:n_u][None], z[n_u:][None], lam[None], np.array([well])


def solve_one(qp: SmallQP, mask: np.ndarray, key: Optional[bytes] = None) -> Tuple[np.ndarray, np.ndarray, bool]:
    """:func:`solve_on` of one QP of a cached theta (``qp.dh`` made) on ``mask (m,)`` (``key``: its bytes),
    on 1-D arrays, by the factorisation cached for the set: ``(z (n_u + m2,) = [u, sigma], lam (m,), well)``."""
    op = qp.param.ops.get(key, False) if key is not None else False       # (_operator's lookup, inline)
    if op is False:
        op = _operator(qp.param, mask, key)
    if op is None:                  # (a degenerate set: the vectorised form regularises it)
        u, sigma, lam, well = solve_on(qp, mask[None])
        return np.concatenate([u[0], sigma[0]]), lam[0], bool(well[0])
    k = qp.k
    n_u = k.n_u
    dh = qp.dh
    h_ul = dh[n_u + k.m2:]                              # [hu, hl, ...]: where s_pos and p_pos index
    q = dh[:n_u]
    if op.p_idx.size:
        hr_p = h_ul[op.p_pos]
        q = q + op.rpp @ (op.w_p - k.rho * hr_p)
    y0 = lapack.dpotrs(op.LH, -q, lower=1)[0] if n_u else -q   # (no free inputs: Q(s, a) at horizon 1)
    ns = op.s_idx.size
    z = np.zeros(n_u + k.m2)                            # [u, sigma]
    if op.LS is not None:
        if not op.b_idx.size:
            d = h_ul[op.s_pos]
        elif ns:
            d = op.d0.copy()
            d[:ns] = h_ul[op.s_pos]
        else:
            d = op.d0
        mu_c = lapack.dpotrs(op.LS, op.C @ y0 - d, lower=1)[0]
        z[:n_u] = y0 - op.W @ mu_c
    else:
        mu_c = op.d0
        z[:n_u] = y0
    u = z[:n_u]
    lam = op.lam0.copy()
    if ns:
        lam[op.pos_side] = mu_c[:ns]
        lam[op.pos_nn] -= mu_c[:ns]
    if op.b_idx.size:
        lam[op.pos_b] = mu_c[ns:]
    if op.p_idx.size:
        sp = op.r[op.p_idx] @ u - hr_p
        z[n_u + op.p_idx] = sp
        lam[op.pos_pen] += k.rho * sp
    return z, lam, op.well and bool(rall(np.isfinite(u)))


def all_true(b: np.ndarray) -> bool:
    """``b.all()`` for a (n,) bool array: one QP's element, else the reduction ``b.all()`` calls (not its
    two Python frames)."""
    return bool(b[0]) if b.shape[0] == 1 else bool(rall(b))


def residual(qp: SmallQP, u, s, lam):
    """:func:`torch_rlmpc.qp.residuals.relative_parts` (one QP of a cached theta: :func:`residual_one`):
    ``(res (n,), numerator (n,), slack (n, m))`` of ``u (n, n_u)``, ``s (n, m2)``, ``lam (n, m)``."""
    if qp.n == 1 and qp.param is not None:
        one_rhs(qp)
        res, num, slack = residual_one(qp, np.concatenate([u[0], s[0]]), lam[0])
        return np.array([res]), np.array([num]), slack[None]
    return relative_parts(qp, u, s, lam)


def residual_one(qp: SmallQP, z, lam):
    """:func:`torch_rlmpc.qp.residuals.relative_parts` of one QP of a cached theta (``qp.dh`` made), on
    ``z (n_u + m2,) = [u, sigma]``, ``lam (m,)`` and the dense form (the same terms; 68 vs 160 us per
    call measured on a loaded machine, the single QP's hot loop): ``(res, numerator, slack (m,))`` as
    floats and an array."""
    k = qp.k
    p = qp.param
    Hd, Gd = p.dense if p.dense is not None else dense_of(p)
    dh = qp.dh
    nz = k.n_u + k.m2
    qd, h = dh[:nz], dh[nz:]                # [q, w] and qp.h()[0]
    r = Hd @ z + qd + lam @ Gd
    slack = h - Gd @ z
    num = max(float(rmax(np.abs(r))) if r.size else 0.0, -float(rmin(slack)), -float(rmin(lam)),
              abs(float(lam @ slack)), 0.0)
    if not k.all_valid:                     # a dual on an absent row (Gd's zero rows) is an error
        num = max(num, float(rmax(np.abs(lam[~k.valid]))))
    s0 = qp.scale0
    if s0 is None:                          # 1 + max|qd| + max|h| (the same sums in the same order)
        s0 = qp.scale0 = 1.0 + (float(rmax(np.abs(qd))) if qd.size else 0.0) + float(rmax(np.abs(h)))
    res = num / (s0 + float(rmax(np.abs(lam))))
    if not math.isfinite(res):
        return float("inf"), float("inf"), slack
    return res, num, slack
