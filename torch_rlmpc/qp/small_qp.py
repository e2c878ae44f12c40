"""The small path's QPs: :func:`torch_rlmpc.qp.condensed.condensed_data` in numpy (the cached :class:`Consts`,
:func:`power_maps`), and a shared theta's cache.

:class:`SmallQP` carries :class:`~torch_rlmpc.qp.condensed.MPCQP`'s field names, so the formulas written once
over an array namespace (:mod:`torch_rlmpc.qp.xp`) read it as they read the torch QP.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Optional

import numpy as np
import torch

from torch_rlmpc.problem import LinearMPCProblem
from torch_rlmpc.qp.jit import njit
from torch_rlmpc.qp.condensed import (QPConstants, condensed_data, data_finite, dense_form, qp_constants, rows_rhs,
                                      rows_times, rows_transpose_times, s_psd_matrix)
from torch_rlmpc.qp.reduced import condition_ok, probe_np


# ``a.sum(axis)``, ``a.all(axis)``, ``a.any()`` are these reductions behind two Python frames (numpy's
# ``_methods``): the small path's hot code calls them directly (the same values, a third of the calls;
# ``axis`` defaults to 0, which is all of a 1-D array)
rsum, rall, rany = np.add.reduce, np.logical_and.reduce, np.logical_or.reduce


def all_true(b: np.ndarray) -> bool:
    """``b.all()`` for a (n,) bool array: one QP's element, else the reduction ``b.all()`` calls (not its
    two Python frames)."""
    return bool(b[0]) if b.shape[0] == 1 else bool(rall(b))


def _lapack_gufuncs():
    """``(lu_solve, cholesky)``: :func:`numpy.linalg.solve` and :func:`numpy.linalg.cholesky` for float64
    stacks ``a (..., k, k)`` and ``b (..., k, r)`` of a's rank, by the LAPACK gufuncs they call, with the
    same signature and error object (the same floats; LinAlgError alike), without their ~20 Python-level
    checks and conversions per call (the small path's inputs are float64 arrays already). numpy's own
    functions where those internals are not numpy 1's."""
    if np.lib.NumpyVersion(np.__version__) >= "2.0.0":
        return np.linalg.solve, np.linalg.cholesky
    try:
        from numpy.linalg import _umath_linalg
        from numpy.linalg import linalg as la
        s_ext = la.get_linalg_error_extobj(la._raise_linalgerror_singular)
        c_ext = la.get_linalg_error_extobj(la._raise_linalgerror_nonposdef)
        g_solve, g_chol = _umath_linalg.solve, _umath_linalg.cholesky_lo
    except (ImportError, AttributeError):
        return np.linalg.solve, np.linalg.cholesky

    def lu_solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return g_solve(a, b, signature="dd->d", extobj=s_ext)

    def cholesky(a: np.ndarray) -> np.ndarray:
        return g_chol(a, signature="d->d", extobj=c_ext)
    return lu_solve, cholesky


lu_solve, cholesky = _lapack_gufuncs()


class Decline(Exception):
    """This batch is not for the small path (the torch path solves it)."""


@dataclass
class Consts(QPConstants):
    """:class:`~torch_rlmpc.qp.condensed.QPConstants` as numpy arrays, and the host path's own fixed data
    of the QP kind, cached on the problem."""

    valid: np.ndarray       # (m,) bool
    hconst: np.ndarray      # (m2 + 2 n_u,) the right-hand sides of the nn, bu and bl rows
    all_valid: bool
    m2: int
    m: int
    rho: float
    tidx: np.ndarray        # (N+1, steps): which power A^k B is block (i, j) of T (N: zero)
    layout: object          # the RowLayout
    bounded: tuple
    tensors: tuple          # w, ub, lb as tensors
    has_up: np.ndarray      # (m2,) bool: valid[:m2], the present upper state rows
    has_lo: np.ndarray      # (m2,) bool: valid[m2:2 m2], the present lower state rows
    s_checks: dict = field(default_factory=dict, repr=False, compare=False)   # S bytes -> s_psd's answer


def consts(pb: LinearMPCProblem, fixed: bool) -> Consts:
    """The QP kind's :class:`Consts` (cached on the problem): :func:`~torch_rlmpc.qp.condensed.qp_constants`
    in numpy, and the host path's own fields."""
    key = ("small", fixed)
    c = pb._cache.get(key)
    if c is not None:
        return c
    base = qp_constants(pb, fixed, np.empty(0))
    N, steps, offset = base.N, base.steps, base.offset
    layout = pb.rows(fixed)
    valid = np.array(layout.valid)
    c = Consts(**{f.name: getattr(base, f.name) for f in fields(QPConstants)}, valid=valid,
               hconst=rows_rhs(np.zeros((1, layout.m2)), np.zeros((1, layout.m2)), base.ub, base.lb)[0, 2 * layout.m2:],
               all_valid=all(layout.valid), m2=layout.m2, m=layout.m, rho=float(pb.slack_ridge), layout=layout,
               tidx=np.array([[i - 1 - (j + offset) if j + offset < i else N for j in range(steps)]
                              for i in range(N + 1)], dtype=np.int64).reshape(N + 1, steps), bounded=pb.bounded,
               tensors=(torch.from_numpy(base.w.copy()), torch.from_numpy(base.ub.copy()),
                        torch.from_numpy(base.lb.copy())), has_up=valid[:layout.m2],
               has_lo=valid[layout.m2:2 * layout.m2])
    pb._cache[key] = c
    return c


@dataclass
class SmallQP:
    """The condensed QP in numpy (:class:`torch_rlmpc.qp.condensed.MPCQP`'s fields). Arrays of the parameters
    alone (``H``, ``T``, ``Tfull``) have a leading dimension of 1 when the batch shares one theta."""

    H: np.ndarray           # (n1, n_u, n_u)
    q: np.ndarray           # (n, n_u)
    const: np.ndarray       # (n,)
    T: np.ndarray           # (n1, m2, n_u)
    hu: np.ndarray          # (n, m2)
    hl: np.ndarray          # (n, m2)
    c: np.ndarray           # (n, N+1, nx)
    Tfull: np.ndarray       # (n1, N+1, nx, n_u)
    const_rows: np.ndarray  # (n1, m2) bool: rows that do not depend on u
    k: Consts
    theta: np.ndarray       # (n1, p)
    action: Optional[np.ndarray]
    param: Optional["Param"] = None   # the shared theta's cache, when built from it
    # a single QP's dense linear term and right-hand side, ``(n_u + m2 + m,)``: ``[q, w, hu, hl, hconst]``
    # (DAQP's ``[qd, h]`` and the canonical duals' constant rows; :func:`one_rhs`), made once per QP
    dh: Optional[np.ndarray] = field(default=None, repr=False, compare=False)
    n: int = field(init=False, repr=False, compare=False)   # the batch, q.shape[0]

    def __post_init__(self):
        # the batch and the fields of :class:`~torch_rlmpc.qp.condensed.MPCQP` that the shared formulas
        # read, as plain attributes (the kind's, ``k``'s): a property would cost a call per read
        k = self.k
        self.n = self.q.shape[0]
        self.w, self.rho, self.ub, self.lb, self.nu = k.w, k.rho, k.ub, k.lb, k.n_u
        self.valid, self.all_valid, self.has_up, self.has_lo = k.valid, k.all_valid, k.has_up, k.has_lo
        self.m2, self.layout = k.m2, k.layout

    def constant_rows(self) -> np.ndarray:
        return self.const_rows

    def memo(self, name: str, make, *args):
        """``make(*args)``: :meth:`~torch_rlmpc.qp.condensed.MPCQP.memo`'s interface (nothing kept here)."""
        return make(*args)

    def h(self) -> np.ndarray:
        """:func:`~torch_rlmpc.qp.condensed.rows_rhs` ``(n, m)``: ``[hu, hl]`` and the constant rest
        ``k.hconst`` (made by it), placed in one array."""
        n, m2 = self.n, self.k.m2
        out = np.empty((n, self.k.m))
        out[:, :m2] = self.hu
        out[:, m2:2 * m2] = self.hl
        out[:, 2 * m2:] = self.k.hconst
        return out

    def G_times(self, u: np.ndarray, sigma: np.ndarray) -> np.ndarray:
        return rows_times(self.T, u, sigma)

    def GT_times(self, lam: np.ndarray):
        return rows_transpose_times(self.T, lam, self.k.m2, self.k.n_u)


def one_rhs(qp: SmallQP) -> np.ndarray:
    """``qp.dh`` of a single QP ``(n_u + m2 + m,)``: ``[q, w, hu, hl, hconst]``, made when first asked for."""
    if qp.dh is None:
        k = qp.k
        qp.dh = np.concatenate([qp.q[0], k.w, qp.hu[0], qp.hl[0], k.hconst])
    return qp.dh


def power_maps(A: np.ndarray, Bm: np.ndarray, bvec: np.ndarray, state: np.ndarray, action: Optional[np.ndarray],
               k: Consts):
    """The trajectory maps by powers of A, one batched product per step (not
    :func:`~torch_rlmpc.qp.condensed.recursion_maps`' recursion): ``c (n, N+1, nx)``, ``Tfull (n1, N+1, nx, n_u)``
    from ``A (n1, nx, nx)``, ``Bm (n1, nx, nu)``, ``bvec (n1, nx)``."""
    N, nx, nu, n_u = k.N, k.nx, k.nu, k.n_u
    n1 = A.shape[0]
    # powers P_i = A^i; x_i = P_i s + sum_{j<i} P_j b + sum_{t<i} P_{i-1-t} B u_t
    P = np.empty((n1, N + 1, nx, nx))
    P[:, 0] = np.eye(nx)
    for i in range(N):
        P[:, i + 1] = A @ P[:, i]
    AB = np.concatenate([P[:, :N] @ Bm[:, None], np.zeros((n1, 1, nx, nu))], axis=1)     # (n1, N+1, nx, nu)
    Tfull = AB[:, k.tidx].transpose(0, 1, 3, 2, 4).reshape(n1, N + 1, nx, n_u)
    Pb = np.matmul(P[:, :N], bvec[:, None, :, None])[..., 0]                          # (n1, N, nx)
    cb = np.concatenate([np.zeros((n1, 1, nx)), np.cumsum(Pb, axis=1)], axis=1)
    c = np.matmul(P, state[:, None, :, None])[..., 0] + cb                          # (n, N+1, nx)
    if action is not None:
        c[:, 1:] += np.matmul(AB[:, :N], action[:, None, :, None])[..., 0]
    return c, Tfull


def build(theta: np.ndarray, state: np.ndarray, action: Optional[np.ndarray], pb: LinearMPCProblem) -> SmallQP:
    """The condensed QPs of ``theta (n1, p)`` (n1 = 1: shared by the batch, or n), ``state (n, nx)``
    and ``action (n, nu)`` or None: :func:`~torch_rlmpc.qp.condensed.condensed_data` on the cached
    :class:`Consts`, with :func:`power_maps`."""
    k = consts(pb, action is not None)
    H, q, const, T, hu, hl, c, Tfull = condensed_data(theta, state, action, k, power_maps)
    return from_arrays(H, q, const, T, hu, hl, c, Tfull, k, theta, action)


def from_arrays(H, q, const, T, hu, hl, c, Tfull, k: Consts, theta: np.ndarray, action: Optional[np.ndarray]) -> SmallQP:
    """A :class:`SmallQP` of condensed arrays (:class:`SmallQP`'s shapes; ``const`` broadcast to ``(n,)``),
    the kind's :class:`Consts` ``k`` and the ``theta (n1, p)`` whose S (at ``k.slices["S"]``) the data check reads."""
    n = q.shape[0]
    const = const.copy() if const.shape == (n,) else np.broadcast_to(const, (n,)).copy()
    return SmallQP(H=H, q=q, const=const, T=T, hu=hu, hl=hl, c=c, Tfull=Tfull,
                   const_rows=rsum(np.abs(T), -1) == 0, k=k, theta=theta, action=action)


PARAM_CACHE = 8
"""Parameter sets whose QP data are kept per problem and QP kind (the policy and update solves of a run share one)."""


@dataclass
class Param:
    """The QP data of one theta that do not depend on the state (and action), and affine maps
    ``e -> data`` for those that do (``e = s`` for V, ``e = [s; a]`` for Q): the QP data are affine
    in ``e`` and the constant quadratic, so ``c = c0 + e Ce`` etc. hold exactly (to rounding)."""

    qp0: SmallQP                # the QP at e = 0 (H, T, Tfull, const_rows with a leading 1)
    Ce: np.ndarray          # (ne, (N+1) nx)
    Qe: np.ndarray          # (ne, n_u)
    Hue: np.ndarray         # (ne, m2)
    Hle: np.ndarray         # (ne, m2)
    Kq: np.ndarray          # (ne, ne)
    kl: np.ndarray          # (ne,)
    declined: bool          # the data checks failed (the torch path owns this theta)
    daqp: Optional[tuple] = None   # DAQP's form of the theta part (see _daqp_dense)
    tensors: Optional[tuple] = None   # H, T, Tfull as tensors (see _theta_tensors)
    dense: Optional[tuple] = None   # (Hd (nz, nz), Gd (m, nz)): DAQP's form and its G z
    cr: Optional[np.ndarray] = None   # indices of the constant state rows
    cr_h: Optional[np.ndarray] = None   # ... of their hu, then hl, entries in a single QP's ``dh``
    c0: Optional[np.ndarray] = None     # (1, (N+1) nx) qp0.c, flat


def shared_param(theta1: np.ndarray, pb: LinearMPCProblem, fixed: bool) -> Param:
    store = pb._cache.setdefault(("small-param", fixed), {})
    key = theta1.tobytes()
    hit = store.get(key)
    if hit is not None:
        return hit
    # the cache owns its theta: the caller's array may view a tensor that is edited in place later,
    # and the entry is found again by value (the key), so it must keep the values it was built from
    theta1 = np.array(theta1, dtype=np.float64, copy=True)
    k = consts(pb, fixed)
    nx, nu = k.nx, k.nu
    ne = nx + (nu if fixed else 0)
    E = np.concatenate([np.zeros((1, ne)), np.eye(ne)], 0)
    qb = build(theta1, E[:, :nx], E[:, nx:] if fixed else None, pb)
    flat_c = qb.c.reshape(ne + 1, -1)
    qp0 = SmallQP(H=qb.H, q=qb.q[:1], const=qb.const[:1], T=qb.T, hu=qb.hu[:1], hl=qb.hl[:1], c=qb.c[:1],
              Tfull=qb.Tfull, const_rows=qb.const_rows, k=k, theta=theta1, action=None if not fixed else qb.action[:1])
    # the constant's quadratic part from the state map: x_i = c0_i + e Ce_i
    N = k.N
    Ce = (flat_c[1:] - flat_c[:1])                                      # (ne, (N+1) nx)
    Ci = Ce.reshape(ne, N + 1, nx).transpose(1, 0, 2)                   # (N+1, ne, nx)
    S = theta1[0, k.slices["S"]].reshape(nx, nx)
    S_sym = 0.5 * (S + S.T)
    Kq = np.einsum("i,iak,kl,ibl->ab", k.disc[:N], Ci[:N], k.Qc, Ci[:N]) + k.disc[N] * Ci[N] @ S_sym @ Ci[N].T
    if fixed:
        Kq[nx:, nx:] += k.Rc
    c1 = qb.const[1:] - qb.const[0]                                     # const(e_j) - k0 = kl_j + K_jj
    cr = qb.const_rows[0].nonzero()[0]      # np.flatnonzero of the 1-D row mask, in one call
    nz = k.n_u + k.m2
    p = Param(cr=cr, cr_h=np.concatenate([nz + cr, nz + k.m2 + cr]), c0=flat_c[:1], qp0=qp0, Ce=Ce, Qe=qb.q[1:] - qb.q[:1], Hue=qb.hu[1:] - qb.hu[:1], Hle=qb.hl[1:] - qb.hl[:1],
               Kq=Kq, kl=c1 - Kq.diagonal(), declined=False)
    try:
        check_data(qp0)
    except Decline:
        p.declined = True
    if len(store) >= PARAM_CACHE:
        store.pop(next(iter(store)))
    store[key] = p
    return p


def build_shared(p: Param, state: np.ndarray, action: Optional[np.ndarray]) -> SmallQP:
    """The QPs of a batch sharing the theta of ``p``: ``state (n, nx)``, ``action (n, nu)`` or None."""
    q0 = p.qp0
    e = state if action is None else np.concatenate([state, action], -1)
    n = e.shape[0]
    q, hu, hl, c, ekl, quad = affine_data(e, q0.q, p.Qe, q0.hu, p.Hue, q0.hl, p.Hle, p.c0, p.Ce, p.kl, p.Kq)
    qp = SmallQP(H=q0.H, q=q, const=q0.const + ekl + rsum(quad, -1), T=q0.T, hu=hu, hl=hl,
                 c=c.reshape(n, *q0.c.shape[1:]), Tfull=q0.Tfull, const_rows=q0.const_rows, k=q0.k,
                 theta=q0.theta, action=action, param=p)
    if n == 1:
        one_rhs(qp)                 # (read by DAQP and the canonical duals of the one QP)
    return qp


@njit(cache=True)
def affine_data(e, q0, Qe, hu0, Hue, hl0, Hle, c0, Ce, kl, Kq):
    """The data of a shared theta's QPs that depend on ``e (n, ne)`` (``s``, or ``[s; a]``), from the
    maps of its :class:`Param`: ``(q0 + e Qe, hu0 + e Hue, hl0 + e Hle, c0 + e Ce, e kl, (e Kq) * e)``.
    The products are BLAS's, as numpy's ``@`` calls them, so the floats are numpy's; the constant's
    quadratic part is summed by the caller (numpy's order of summation). Compiled where numba is
    installed (one call in place of a dozen numpy operations): the same code either way
    (:mod:`torch_rlmpc.qp.jit`)."""
    return (q0 + np.dot(e, Qe), hu0 + np.dot(e, Hue), hl0 + np.dot(e, Hle), c0 + np.dot(e, Ce), np.dot(e, kl),
            np.dot(e, Kq) * e)


def check_data(qp: SmallQP, theta_checked: bool = False) -> None:
    """Raise :class:`Decline` unless every QP is finite and convex with a well-conditioned Hessian
    and a PSD S (the torch path gives the FAILED / INACCURATE statuses and their reasons).
    ``theta_checked``: :func:`check_theta` passed already for these QPs' theta (the SQP's QPs of one
    solve share one: the per-QP checks alone remain)."""
    k = qp.k
    if not rall(data_finite(qp)):
        raise Decline
    if not theta_checked and not s_psd(qp.theta[:, k.slices["S"]], k):     # (check_theta, without its frame)
        raise Decline
    try:
        cholesky(qp.H)
    except np.linalg.LinAlgError:
        raise Decline from None
    n_u = k.n_u
    if n_u:
        p = probe_np(n_u)
        y = lu_solve(qp.H, p[None, :, None])[..., 0]                 # (n1, n_u): H^-1 p, p broadcast
        if not rall(condition_ok(qp.H.diagonal(0, -2, -1), rsum(p * y, -1))):
            raise Decline


def check_theta(qp: SmallQP) -> None:
    """The part of :func:`check_data` that reads theta alone: raise :class:`Decline` unless every S
    of ``qp.theta (n1, p)`` is PSD (:func:`s_psd`)."""
    if not s_psd(qp.theta[:, qp.k.slices["S"]], qp.k):
        raise Decline


S_CACHE = 64
"""Parameter sets whose S check (:func:`s_psd`) is kept per QP kind."""


def s_psd(S: np.ndarray, k: Consts) -> bool:
    """Whether every S of ``S (n1, nx nx)`` (flat, theta's S part) is PSD by
    :func:`~torch_rlmpc.qp.condensed.s_psd_matrix`'s Cholesky test. The answer of a single S is kept
    by its bytes (a function of its values alone: the SQP checks one theta's S at every iteration)."""
    key = S.tobytes() if S.shape[0] == 1 else None
    store = k.s_checks
    ok = store.get(key) if key is not None else None
    if ok is None:
        try:
            cholesky(s_psd_matrix(S.reshape(-1, k.nx, k.nx)))
            ok = True
        except np.linalg.LinAlgError:
            ok = False
        if key is not None:
            if len(store) >= S_CACHE:
                store.pop(next(iter(store)))
            store[key] = ok
    return ok


def select_qp(qp: SmallQP, j: np.ndarray) -> SmallQP:
    shared = qp.H.shape[0] == 1 and qp.n != 1
    pj = slice(None) if shared else j
    return SmallQP(H=qp.H[pj], q=qp.q[j], const=qp.const[j], T=qp.T[pj], hu=qp.hu[j], hl=qp.hl[j], c=qp.c[j],
               Tfull=qp.Tfull[pj], const_rows=qp.const_rows[pj], k=qp.k, theta=qp.theta[pj],
               action=None if qp.action is None else qp.action[j], param=qp.param)


def dense_of(p: Param):
    """``(Hd (nz, nz), Gd (m, nz))``: the theta's QP in dense form (absent rows zero), cached."""
    if p.dense is None:
        qp = p.qp0
        Hd, Gd = dense_form(qp.H, qp.T, qp.k.rho)
        Gd = Gd[0]
        Gd[~qp.k.valid] = 0.0
        p.dense = (Hd[0], np.ascontiguousarray(Gd))
    return p.dense
