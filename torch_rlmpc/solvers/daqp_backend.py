"""DAQP (a compiled dual active-set solver made for embedded MPC) on the dense form, one QP at a time.

Only the active set is taken from DAQP: its solutions are accurate to about 1e-8, and the exact
solve on its active set (:func:`torch_rlmpc.qp.kkt.solve_on_active_set`) gives values and duals to
rounding. Used by the ``"daqp"`` backend and by the ``"active"`` backend for its stragglers, on both
entries: :func:`daqp_active_sets` for a torch :class:`~torch_rlmpc.qp.condensed.MPCQP` (every row a
general row of DAQP's), :func:`daqp_active_sets_host` for the small path's numpy
:class:`~torch_rlmpc.qp.small_qp.SmallQP` (input bounds and slack nonnegativity as DAQP's simple
bounds, the theta part cached per theta). The two formulations are not one yet: the torch entry's
dense form holds the bound rows as general rows, and DAQP's active sets (hence the iterates of
degenerate QPs) differ between them; both end in the same exact solve and the same check.
"""
from __future__ import annotations

from typing import Optional, Tuple

import numpy as np
import torch
from torch import Tensor

from torch_rlmpc.qp.kkt import active_mask
from torch_rlmpc.qp.condensed import MPCQP, dense_form, rows_times
from torch_rlmpc.qp.masks import active_rows
from torch_rlmpc.qp.small_qp import Consts, SmallQP, dense_of
from torch_rlmpc.qp.tolerances import DAQP_INF
from torch_rlmpc.transforms import numpy_of
from torch_rlmpc.validation import dense_chunk, dense_qp_bytes


def daqp_active_sets(qp: MPCQP) -> Tuple[Tensor, Tensor]:
    """Active sets found by DAQP, one QP at a time: ``(mask (n, m) bool, found (n,) bool)``.

    The dense form is made for a chunk of QPs at a time (:func:`~torch_rlmpc.validation.dense_chunk`):
    it is ``3 N nb`` rows by ``N nb`` columns per QP, and the whole batch's could exceed the memory
    the solve was estimated to need."""
    import daqp
    n = qp.n
    z = np.zeros((n, qp.nz))
    found = np.zeros(n, dtype=bool)
    lam_full = torch.zeros(n, qp.m, dtype=qp.H.dtype, device=qp.H.device)
    step = dense_chunk(n, dense_qp_bytes(qp.nz, qp.m))
    for start in range(0, n, step):              # the dense form of a chunk at a time (its memory is bounded)
        chunk = qp.select(slice(start, min(n, start + step)))
        Hd, qd, Gd, hd = (numpy_of(t) for t in chunk.dense())     # (also under torch.func.grad)
        lower = np.full(hd.shape[1], -DAQP_INF)
        lam = np.zeros(hd.shape)
        for c in range(chunk.n):
            x, _, exitflag, info = daqp.solve(Hd[c], qd[c], Gd[c], hd[c], lower)
            if exitflag >= 1 and x is not None:
                i = start + c
                z[i], lam[c], found[i] = x, np.maximum(np.asarray(info["lam"]), 0.0), True
        del Hd, Gd
        lam_full[start:start + chunk.n] = chunk.full_duals(torch.as_tensor(lam, dtype=qp.H.dtype, device=qp.H.device))
    dev, dt = qp.H.device, qp.H.dtype
    uu, ss = qp.split(torch.as_tensor(z, dtype=dt, device=dev))
    mask = active_mask(qp, uu, ss, lam_full)
    return mask, torch.as_tensor(found, device=dev)


def _daqp_dense(qp: SmallQP, i: int):
    """DAQP's form of QP ``i``'s theta part: ``(Hd (nz, nz), Ad (k, nz), lower (nz + k,))``, nz = n_u + m2
    and k the present state rows (cached on a shared theta's
    :class:`~torch_rlmpc.qp.small_qp.Param`):
    :func:`~torch_rlmpc.qp.condensed.dense_form`'s Hessian and state rows.

    The slacks' nonnegativity and the input bounds are DAQP's simple bounds; the state rows its
    general rows (absent ones left out)."""
    if qp.param is not None and qp.param.daqp is not None:
        return qp.param.daqp
    k = qp.k
    m2 = k.m2
    vu, vl = k.has_up, k.has_lo
    if qp.param is not None:
        Hd, Gd = dense_of(qp.param)         # the cached dense form (its zeroed absent rows are not taken)
    else:
        pi = 0 if qp.H.shape[0] == 1 else i
        Hd, Gd = dense_form(qp.H[pi:pi + 1], qp.T[pi:pi + 1], k.rho)
        Hd, Gd = Hd[0], Gd[0]
    Ad = np.ascontiguousarray(np.concatenate([Gd[:m2][vu], Gd[m2:2 * m2][vl]], 0))
    out = (Hd, Ad, _daqp_rows(k)[3])
    if qp.param is not None:
        qp.param.daqp = out
    return out


def daqp_active_sets_host(qp: SmallQP) -> Tuple[np.ndarray, np.ndarray]:
    """DAQP's active sets, one QP at a time (:func:`daqp_active_set_host`): ``(mask (n, m), found (n,))``."""
    mask = np.zeros((qp.n, qp.k.m), dtype=bool)
    found = np.zeros(qp.n, dtype=bool)
    rows = _daqp_rows(qp.k)
    for i in range(qp.n):
        mi = daqp_active_set_host(qp, i, rows)
        if mi is not None:
            mask[i], found[i] = mi, True
    return mask, found


def daqp_active_set_host(qp: SmallQP, i: int = 0, rows: Optional[tuple] = None) -> Optional[np.ndarray]:
    """DAQP's active set of QP ``i``, cold (measured: DAQP warm-started from the failed guess was
    slower, 346-366 vs 268-296 us per QP): ``mask (m,)``, or None where DAQP finds none. The rows whose
    dual exceeds their slack (:func:`~torch_rlmpc.qp.masks.active_rows`, as the torch path reads DAQP's
    point). A single QP's ``dh`` (:func:`~torch_rlmpc.qp.small_qp.one_rhs`) gives its ``[q, w]`` and
    ``h`` where made (DAQP leaves its inputs as they are). ``rows``: :func:`_daqp_rows` of the kind, if known."""
    import daqp
    k = qp.k
    nz = k.n_u + k.m2
    src, sgn, upper0, _ = _daqp_rows(k) if rows is None else rows
    p = qp.param
    Hd, Ad, lower = p.daqp if p is not None and p.daqp is not None else _daqp_dense(qp, i)   # (its cache, inline)
    dh = qp.dh
    upper = np.concatenate([upper0, qp.hu[i][k.has_up], qp.hl[i][k.has_lo]])
    qd = dh[:nz] if dh is not None else np.concatenate([qp.q[i], k.w])
    x, _, exitflag, info = daqp.solve(Hd, qd, Ad, upper, lower)
    if exitflag < 1 or x is None:
        return None
    full = np.maximum(sgn * np.asarray(info["lam"])[src], 0.0)      # the duals in the rows' order
    if p is not None:                                                # G z in one product (absent rows 0)
        Gz = (p.dense if p.dense is not None else dense_of(p))[1] @ x
    else:
        Gz = rows_times(qp.T[min(i, qp.T.shape[0] - 1)], x[None, :k.n_u], x[None, k.n_u:])[0]
    h = dh[nz:] if dh is not None else np.concatenate([qp.hu[i], qp.hl[i], k.hconst])
    return active_rows(qp, full, h - Gz)


def _daqp_rows(k: Consts) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Where each row's dual sits in DAQP's multipliers (simple bounds on ``z = [u, sigma]``, then the
    present state rows) and its sign, the simple bounds' upper ends ``[ub, DAQP_INF]`` and every
    row's lower end ``[lb, 0, -DAQP_INF]``: ``(src (m,), sign (m,), upper0 (nz,), lower (nz + k,))``, k
    the present state rows; absent rows read a zero sign (cached on ``k``: the kind's alone)."""
    out = k.__dict__.get("_daqp_rows")
    if out is None:
        m2, n_u, nz = k.m2, k.n_u, k.n_u + k.m2
        vu, vl = k.valid[:m2], k.valid[m2:2 * m2]
        nvu = int(vu.sum())
        src, sgn = np.zeros(k.m, dtype=np.int64), np.zeros(k.m)
        src[:m2][vu], sgn[:m2][vu] = nz + np.arange(nvu), 1.0
        src[m2:2 * m2][vl], sgn[m2:2 * m2][vl] = nz + nvu + np.arange(int(vl.sum())), 1.0
        src[2 * m2:3 * m2], sgn[2 * m2:3 * m2] = n_u + np.arange(m2), -1.0
        src[3 * m2:3 * m2 + n_u], sgn[3 * m2:3 * m2 + n_u] = np.arange(n_u), 1.0
        src[3 * m2 + n_u:], sgn[3 * m2 + n_u:] = np.arange(n_u), -1.0
        lower = np.concatenate([k.lb, np.zeros(m2), np.full(nvu + int(vl.sum()), -DAQP_INF)])
        out = k.__dict__["_daqp_rows"] = (src, sgn, np.concatenate([k.ub, np.full(m2, DAQP_INF)]), lower)
    return out
