"""The primal-dual active-set loop of :func:`~torch_rlmpc.solvers.active_set.solve_active`, compiled.

One QP at a time, in machine code (numba): the same steps as the batched torch loop, on the same
equations, with no per-operation dispatch. Per QP and iteration:

1. the active set made consistent (:func:`torch_rlmpc.qp.masks.normalise`'s rule);
2. the exact solve on it (the reduced system of :mod:`torch_rlmpc.qp.reduced`: the slack rows'
   modes, ``Hp``, its Cholesky factor, the Schur complement of the equality rows with the same
   ridge where it is singular, the condition estimate with the same probe);
3. the solvers' relative KKT residual (:func:`torch_rlmpc.qp.residuals.relative_parts`);
4. passed (factorised and ``res <= tol``): done; not factorised: handed back (DAQP, then the interior
   point, as the torch loop does); otherwise the next set by ``lam - c (h - G z) > 0``.

What differs from the torch loop is the rounding (a factorisation and products written as loops,
not batched LAPACK and BLAS calls): values agree to about 1e-13 relative, and the pass/fail of a
sample can differ only where its residual sits at ``tol`` to rounding. With ``flips`` (the host
entry's ``ActiveSetBackend.host_flips``) a QP the rule leaves unsolved gets a second phase the torch
loop has not: from its warm start again, one row changed per solve (:func:`pdas_batch`).

The kernel is compiled at its first call (a few seconds; cached on disk next to this file, so a
later process loads it). Without numba the module imports, :data:`AVAILABLE` is False and the
backend keeps its torch loop.
"""
from __future__ import annotations

import numpy as np
import torch

from torch_rlmpc.qp.jit import AVAILABLE, njit
from torch_rlmpc.qp.reduced import PROBE_PHI
from torch_rlmpc.qp.tolerances import RANK_TOL, SCHUR_REG
from torch_rlmpc.solvers.arrays import QPArrays
from torch_rlmpc.transforms import numpy_of


@njit(cache=True)
def _cholesky(A, L, k):
    """Lower Cholesky factor of ``A[:k, :k]`` into the lower triangle of ``L[:k, :k]`` (reads A's lower
    triangle; the upper triangles are neither read nor written: :func:`_forward` and :func:`_backward`
    read the lower); False where a pivot is not positive."""
    for j in range(k):
        d = A[j, j]
        for p in range(j):
            d -= L[j, p] * L[j, p]
        if not d > 0.0:
            return False
        ljj = np.sqrt(d)
        L[j, j] = ljj
        for i in range(j + 1, k):
            s = A[i, j]
            for p in range(j):
                s -= L[i, p] * L[j, p]
            L[i, j] = s / ljj
    return True


@njit(cache=True)
def _forward(L, b, k):
    """``L^-1 b`` in place (``L[:k, :k]`` lower triangular, ``b (k,)``)."""
    for i in range(k):
        s = b[i]
        for p in range(i):
            s -= L[i, p] * b[p]
        b[i] = s / L[i, i]


@njit(cache=True)
def _backward(L, b, k):
    """``L'^-1 b`` in place."""
    for i in range(k - 1, -1, -1):
        s = b[i]
        for p in range(i + 1, k):
            s -= L[p, i] * b[p]
        b[i] = s / L[i, i]


@njit(cache=True)
def _normalise(mask, score, use_score, up_ok, lo_ok, const, cup, clo, m2, nu):
    """:func:`torch_rlmpc.qp.masks.normalise`'s rule on one QP's ``mask (m,)`` in place (``score (m,)``
    decides a doubly held row where ``use_score``)."""
    for j in range(m2):
        up = mask[j] and up_ok[j]
        lo = mask[m2 + j] and lo_ok[j]
        if use_score:
            if up and lo:                        # (NaN scores keep both, as the torch rule)
                up, lo = not score[m2 + j] > score[j], not score[m2 + j] <= score[j]
        elif up:
            lo = False
        nn = mask[2 * m2 + j]
        if const[j]:
            cu = cup[j] and up_ok[j]
            cl = clo[j] and lo_ok[j]
            up = cu
            lo = cl and not cu
            nn = not (cu or cl)
        mask[j] = up
        mask[m2 + j] = lo
        mask[2 * m2 + j] = nn or not (up or lo)
    b0 = 3 * m2
    for k in range(nu):
        bu = mask[b0 + k]
        bl = mask[b0 + nu + k]
        if bu and bl:
            if use_score:
                bu, bl = not score[b0 + nu + k] > score[b0 + k], not score[b0 + nu + k] <= score[b0 + k]
            else:
                bl = False
        mask[b0 + k] = bu
        mask[b0 + nu + k] = bl


@njit(cache=True)
def _system(H, q, w, rho, T, hu, hl, ub, lb, mask, m2, nu, work):
    """The reduced system of ``mask (m,)`` (:func:`torch_rlmpc.qp.reduced.system_parts`) into ``work``:
    the slack rows' penalty weights ``pen``, signs ``sg`` and right-hand sides ``hr``, ``Hp``,
    ``z0 = -qv``, the equality rows ``C`` and their right-hand sides ``d`` (state rows in equality
    mode, then held input bounds: the compact order). Returns their number."""
    Hp, L, C, S, Ls, pen, hr, sg, d, z0, mu, y, rows = work
    npen = 0
    for j in range(m2):
        up, lo, nn = mask[j], mask[m2 + j], mask[2 * m2 + j]
        pen[j] = 1.0 if ((up or lo) and not nn) else 0.0
        sg[j] = -1.0 if lo else 1.0
        hr[j] = hl[j] if lo else hu[j]
        if pen[j] != 0.0:
            rows[npen] = j                      # the penalised rows, in order
            npen += 1
    for a in range(nu):          # the lower triangle (all that _cholesky reads; Hp is symmetric)
        for b in range(a + 1):
            s = 0.0
            for r in range(npen):
                j = rows[r]
                s += T[j, a] * (pen[j] * T[j, b])
            Hp[a, b] = H[a, b] + rho * s
    for a in range(nu):
        s = 0.0
        for r in range(npen):
            j = rows[r]
            s += (pen[j] * (w[j] - rho * hr[j])) * (sg[j] * T[j, a])
        z0[a] = -(q[a] + s)
    ke = 0
    for j in range(m2):
        if (mask[j] or mask[m2 + j]) and mask[2 * m2 + j]:
            for a in range(nu):
                C[ke, a] = sg[j] * T[j, a]
            d[ke] = hr[j]
            ke += 1
    b0 = 3 * m2
    for k in range(nu):
        bu, bl = mask[b0 + k], mask[b0 + nu + k]
        if bu or bl:
            for a in range(nu):
                C[ke, a] = 0.0
            C[ke, k] = -1.0 if bl else 1.0
            d[ke] = -lb[k] if bl else ub[k]
            ke += 1
    return ke


@njit(cache=True)
def _assemble(w, rho, T, mask, m2, nu, u, sig, lam, work):
    """The slacks ``sig (m2,)`` and duals ``lam (m,)`` of the solution ``u`` and the equality rows'
    multipliers ``work``'s ``mu`` (:func:`torch_rlmpc.qp.reduced.assemble`, :func:`~torch_rlmpc.qp.reduced.duals`)."""
    Hp, L, C, S, Ls, pen, hr, sg, d, z0, mu, y, rows = work
    e = 0
    for j in range(m2):
        s = 0.0
        for a in range(nu):
            s += sg[j] * T[j, a] * u[a]
        sig[j] = pen[j] * (s - hr[j])
        eq = (mask[j] or mask[m2 + j]) and mask[2 * m2 + j]
        mus = 0.0
        if eq:
            mus = mu[e]
            e += 1
        side = (1.0 if eq else 0.0) * mus + pen[j] * (w[j] + rho * sig[j])
        lam[j] = side if mask[j] else 0.0
        lam[m2 + j] = side if mask[m2 + j] else 0.0
        lam[2 * m2 + j] = (1.0 - pen[j]) * (w[j] - (1.0 if eq else 0.0) * mus)
    b0 = 3 * m2
    for k in range(nu):
        bu, bl = mask[b0 + k], mask[b0 + nu + k]
        mub = 0.0
        if bu or bl:
            mub = mu[e]
            e += 1
        lam[b0 + k] = mub if bu else 0.0
        lam[b0 + nu + k] = mub if bl else 0.0


@njit(cache=True)
def _solve_on(H, q, w, rho, T, hu, hl, ub, lb, mask, m2, nu, u, sig, lam, work):
    """The exact solution on the active set ``mask (m,)`` (the reduced system, module docstring):
    fills ``u (nu,)``, ``sig (m2,)``, ``lam (m,)``; returns ``(ok, well)``: both factorisations
    succeeded (with the ridge where the Schur complement is singular), and no ridge was needed and
    the Schur complement is well conditioned."""
    Hp, L, C, S, Ls, pen, hr, sg, d, z0, mu, y, rows = work
    ke = _system(H, q, w, rho, T, hu, hl, ub, lb, mask, m2, nu, work)
    if not _cholesky(Hp, L, nu):
        return False, False
    _forward(L, z0, nu)
    well = True
    if ke == 0:
        for a in range(nu):
            y[a] = z0[a]
    else:
        for e in range(ke):                                  # Z = L^-1 C' (nu x ke), made in place as Z' (C's rows)
            _forward(L, C[e], nu)
        Z = C
        dmax = 0.0
        for e in range(ke):                                  # S = Z'Z (its lower triangle), mu = Z' z0 - d
            for f in range(e + 1):
                s = 0.0
                for a in range(nu):
                    s += Z[e, a] * Z[f, a]
                S[e, f] = s
            s = 0.0
            for a in range(nu):
                s += Z[e, a] * z0[a]
            mu[e] = s - d[e]
            dmax = max(dmax, abs(S[e, e]))
        if not _cholesky(S, Ls, ke):
            well = False                                     # the ridge (reduced.schur_ridge)
            for e in range(ke):
                S[e, e] += SCHUR_REG * max(dmax, 1.0)
            if not _cholesky(S, Ls, ke):
                return False, False
        else:
            # the condition estimate: max |diag S| p' S^-1 p <= |p|^2 / RANK_TOL, p the probe
            pp = 0.0
            for e in range(ke):
                v = (e + 1) * PROBE_PHI + 0.1          # (reduced.probe's entries)
                y[e] = v - np.floor(v) - 0.5
                pp += y[e] * y[e]
            _forward(Ls, y, ke)
            quad = 0.0
            for e in range(ke):
                quad += y[e] * y[e]
            well = dmax * quad <= pp / RANK_TOL
        _forward(Ls, mu, ke)
        _backward(Ls, mu, ke)
        for a in range(nu):
            s = z0[a]
            for e in range(ke):
                s -= Z[e, a] * mu[e]
            y[a] = s
    _backward(L, y, nu)
    for a in range(nu):
        u[a] = y[a]
        if not np.isfinite(u[a]):
            well = False
    _assemble(w, rho, T, mask, m2, nu, u, sig, lam, work)
    return True, well


@njit(cache=True)
def _residual(H, q, w, rho, T, hu, hl, ub, lb, valid, all_valid, u, sig, lam, m2, nu, slack, dscale):
    """:func:`torch_rlmpc.qp.residuals.relative_parts` of one QP: ``(res, num)``, ``slack (m,)`` filled
    (``h - G z``, 0 on absent rows); ``dscale`` its data part ``1 + max(|q|, |w|) + |h|``."""
    b0 = 3 * m2
    num = 0.0
    lmax = 0.0
    comp = 0.0
    m = 3 * m2 + 2 * nu
    for i in range(m):
        lv = lam[i] if (all_valid or valid[i]) else 0.0
        if abs(lv) > lmax:
            lmax = abs(lv)
        if -lv > num:
            num = -lv
        if not (all_valid or valid[i]):
            if abs(lam[i]) > num:
                num = abs(lam[i])
    for j in range(m2):                  # the state rows' net duals (slack holds them for the loop below)
        lu = lam[j] if (all_valid or valid[j]) else 0.0
        ll = lam[m2 + j] if (all_valid or valid[m2 + j]) else 0.0
        slack[j] = lu - ll
    for a in range(nu):
        s = q[a]
        for b in range(nu):
            s += H[a, b] * u[b]
        g = 0.0
        for j in range(m2):
            g += slack[j] * T[j, a]
        lbu = lam[b0 + a] if (all_valid or valid[b0 + a]) else 0.0
        lbl = lam[b0 + nu + a] if (all_valid or valid[b0 + nu + a]) else 0.0
        r = s + g + lbu - lbl
        if abs(r) > num or not np.isfinite(r):
            num = abs(r)
    for j in range(m2):
        lu = lam[j] if (all_valid or valid[j]) else 0.0
        ll = lam[m2 + j] if (all_valid or valid[m2 + j]) else 0.0
        ln = lam[2 * m2 + j] if (all_valid or valid[2 * m2 + j]) else 0.0
        r = rho * sig[j] + w[j] - lu - ll - ln
        if abs(r) > num or not np.isfinite(r):
            num = abs(r)
        tu = 0.0
        for a in range(nu):
            tu += T[j, a] * u[a]
        slack[j] = hu[j] - (tu - sig[j])
        slack[m2 + j] = hl[j] - (-tu - sig[j])
        slack[2 * m2 + j] = 0.0 - (-sig[j])
    for a in range(nu):
        slack[b0 + a] = ub[a] - u[a]
        slack[b0 + nu + a] = -lb[a] - (-u[a])
    for i in range(m):
        if not (all_valid or valid[i]):
            slack[i] = 0.0
        if -slack[i] > num:
            num = -slack[i]
        lv = lam[i] if (all_valid or valid[i]) else 0.0
        comp += lv * slack[i]
    if abs(comp) > num or not np.isfinite(comp):
        num = abs(comp)
    res = num / (dscale + lmax)
    if not np.isfinite(res):
        return np.inf, np.inf
    return res, num


@njit(cache=True)
def _rows_and_scale(q, w, T, hu, hl, ub, lb, const, cup, clo, m2, nu) -> float:
    """One QP's constant state rows and the signs of their right-hand sides, into ``const``, ``cup``,
    ``clo (m2,)`` (what the normalisation reads), and the residual's data scale
    ``1 + max |[q, w]| + max |[hu, hl, ub, lb]|`` (:func:`_residual`)."""
    for j in range(m2):
        s = 0.0
        for a in range(nu):
            s += abs(T[j, a])
        const[j] = s == 0.0
        cup[j] = hu[j] < 0.0
        clo[j] = hl[j] < 0.0
    dq = 0.0
    for a in range(nu):
        dq = max(dq, abs(q[a]))
    for j in range(m2):
        dq = max(dq, abs(w[j]))
    dh = 0.0
    for j in range(m2):
        dh = max(dh, abs(hu[j]), abs(hl[j]))
    for a in range(nu):
        dh = max(dh, abs(ub[a]), abs(lb[a]))
    return 1.0 + dq + dh


@njit(cache=True)
def _flip(trial, score) -> bool:
    """Change the one row of ``trial (m,)`` whose ``score (m,)`` (``lam - c slack``: positive where the
    rule holds the row) disagrees with it by the most, in place; False where none disagrees."""
    best, size = -1, 0.0
    for p in range(trial.shape[0]):
        if (score[p] > 0.0) != trial[p] and abs(score[p]) > size:
            best, size = p, abs(score[p])
    if best < 0:
        return False
    trial[best] = not trial[best]
    return True


@njit(cache=True)
def _second_start(trial, trial0, score0, limit, up_ok, lo_ok, const, cup, clo, m2, nu) -> int:
    """The second phase's first set, into ``trial``: the rule's first set ``trial0`` (its solve, the
    phase's first, is the rule's as it was) with one row changed by its scores ``score0``
    (:func:`_flip`), normalised. Returns the phase's limit: 1 where no row disagrees."""
    for p in range(trial.shape[0]):
        trial[p] = trial0[p]
    if limit > 1:
        if not _flip(trial, score0):
            return 1
        _normalise(trial, score0, False, up_ok, lo_ok, const, cup, clo, m2, nu)
    return limit


@njit(cache=True)
def pdas_batch(H, q, w, rho, T, hu, hl, ub, lb, valid, all_valid, mask, tol, c, max_iter, flips):
    """The active-set loop over a batch of n QPs (:class:`~torch_rlmpc.qp.condensed.MPCQP`'s arrays:
    ``H (n or 1, nu, nu)``, ``q (n, nu)``, ``w (n or 1, m2)``, ``T (n or 1, m2, nu)``, ``hu``, ``hl (n, m2)``,
    ``ub``, ``lb (nu,)``, ``valid (m,)``), from the warm starts ``mask (n, m)`` (edited in place: on
    return each solved QP's active set).

    A QP that the rule does not solve in ``max_iter`` exact solves starts again from its warm start
    for at most ``flips`` more, changing one row per solve: the row whose score ``lam - c slack``
    disagrees with the set by the most (:func:`_flip`); the first, on the warm start's set, is the
    rule's first, not made again. (The rule changes every disagreeing row at once, which from a
    guess a row or two off can wander: ``ActiveSetBackend.host_flips`` gives the measurements.)

    Returns, per QP, the solution ``u (n, nu)``, ``sig (n, m2)``, ``lam (n, m)``, its residual ``res (n,)``
    and numerator ``num (n,)`` (inf where unsolved), ``solved (n,)`` (it passed), ``exact (n,)``
    (well-posed), its slacks ``slk (n, m)`` (``h - G z``, 0 on absent rows) and the exact solves of the
    longest-running QP. A QP whose reduced system does not factor stops there unsolved, as in the
    torch loop. (The outputs are made here: a call from Python costs one dispatch, no allocations.)"""
    n, m2, nu = q.shape[0], T.shape[1], T.shape[2]
    m = 3 * m2 + 2 * nu
    K = m2 + nu
    u = np.zeros((n, nu))
    sig = np.zeros((n, m2))
    lam = np.zeros((n, m))
    res = np.full(n, np.inf)
    num = np.full(n, np.inf)
    solved = np.zeros(n, dtype=np.bool_)
    exact = np.zeros(n, dtype=np.bool_)
    slk = np.zeros((n, m))
    most = 0
    work = (np.empty((nu, nu)), np.empty((nu, nu)), np.empty((K, nu)), np.empty((K, K)),
            np.empty((K, K)), np.empty(m2), np.empty(m2), np.empty(m2), np.empty(K), np.empty(nu), np.empty(K),
            np.empty(max(nu, K)), np.empty(m2, dtype=np.int64))
    up_ok = np.empty(m2, dtype=np.bool_)
    lo_ok = np.empty(m2, dtype=np.bool_)
    for j in range(m2):
        up_ok[j] = all_valid or valid[j]
        lo_ok[j] = all_valid or valid[m2 + j]
    const = np.empty(m2, dtype=np.bool_)
    cup = np.empty(m2, dtype=np.bool_)
    clo = np.empty(m2, dtype=np.bool_)
    slack = np.empty(m)
    score = np.empty(m)
    trial = np.empty(m, dtype=np.bool_)
    score0 = np.empty(m)                            # the warm start's set and scores (the second phase's start)
    trial0 = np.empty(m, dtype=np.bool_)
    for i in range(n):
        Hi = H[i if H.shape[0] > 1 else 0]          # (arrays of a shared theta: leading dimension 1)
        Ti = T[i if T.shape[0] > 1 else 0]
        wi = w[i if w.shape[0] > 1 else 0]
        qi, hui, hli = q[i], hu[i], hl[i]
        dscale = _rows_and_scale(qi, wi, Ti, hui, hli, ub, lb, const, cup, clo, m2, nu)
        total, first = 0, False               # (first: the warm start's set factorised, and did not pass)
        for single in (False, True):          # the rule, then (unsolved) one row at a time
            limit = flips if single else max_iter
            if solved[i] or limit <= 0 or (single and not first):
                break
            it = 0
            if single:                        # its first solve is the rule's first: taken as it was
                it = 1
                limit = _second_start(trial, trial0, score0, limit, up_ok, lo_ok, const, cup, clo, m2, nu)
            else:
                for p in range(m):
                    trial[p] = mask[i, p]
                _normalise(trial, score, False, up_ok, lo_ok, const, cup, clo, m2, nu)
            while it < limit:
                it += 1
                ok, well = _solve_on(Hi, qi, wi, rho, Ti, hui, hli, ub, lb, trial, m2, nu, u[i], sig[i], lam[i],
                                     work)
                if not ok:
                    break
                r, nm = _residual(Hi, qi, wi, rho, Ti, hui, hli, ub, lb, valid, all_valid, u[i], sig[i], lam[i],
                                  m2, nu, slack, dscale)
                if r <= tol:
                    solved[i] = True
                    exact[i] = well
                    res[i], num[i] = r, nm
                    for p in range(m):
                        slk[i, p] = slack[p]
                    break
                for p in range(m):
                    score[p] = lam[i, p] - c * slack[p]
                if it == 1 and not single:
                    first = True
                    for p in range(m):
                        trial0[p], score0[p] = trial[p], score[p]
                if it < limit:
                    if single:
                        if not _flip(trial, score):
                            break
                        _normalise(trial, score, False, up_ok, lo_ok, const, cup, clo, m2, nu)
                    else:
                        for p in range(m):
                            trial[p] = score[p] > 0.0
                        _normalise(trial, score, True, up_ok, lo_ok, const, cup, clo, m2, nu)
            total += it
        most = max(most, total)
        for p in range(m):
            mask[i, p] = trial[p]
    return u, sig, lam, res, num, solved, exact, slk, most


def solve_arrays(qp, mask: np.ndarray, tol: float, c: float, max_iter: int, flips: int = 0):
    """:func:`pdas_batch` on a QP's numpy arrays (the small path's
    :class:`~torch_rlmpc.qp.small_qp.SmallQP`, or the :class:`~torch_rlmpc.solvers.arrays.QPArrays` of an
    :class:`~torch_rlmpc.qp.condensed.MPCQP`) from the warm starts ``mask (n, m)`` bool (normalised or not):
    ``(u (n, n_u), sigma (n, m2), lam (n, m), residual (n,), bound (n,), solved (n,), exact (n,),
    active (n, m), iterations, slack (n, m))``, iterations the exact solves of the longest-running QP.
    Unsolved QPs have an infinite residual and bound. ``flips``: the second phase's solves (0: none)."""
    act = np.array(mask, dtype=np.bool_)
    w = qp.w
    if w.ndim == 1:
        w = w[None]
    a = np.ascontiguousarray
    u, sig, lam, res, num, solved, exact, slk, iters = pdas_batch(
        a(qp.H), a(qp.q), a(w), float(qp.rho), a(qp.T), a(qp.hu), a(qp.hl), a(qp.ub), a(qp.lb), a(qp.valid),
        bool(qp.all_valid), act, float(tol), float(c), int(max_iter), int(flips))
    return u, sig, lam, res, num, solved, exact, act, iters, slk


def solve_batch(qp, mask, tol: float, c: float, max_iter: int, flips: int = 0):
    """:func:`solve_arrays` on a torch :class:`~torch_rlmpc.qp.condensed.MPCQP` (CPU, float64) and a
    ``mask (n, m)`` bool tensor: the same tuple, its arrays as tensors (their memory)."""
    out = solve_arrays(QPArrays(qp), numpy_of(mask), tol, c, max_iter, flips)
    return tuple(torch.from_numpy(o) for o in out[:8]) + (out[8],)
