"""The small-batch path: the same QPs built and solved in numpy and DAQP's C solver, no torch per operation.

At batch 1 the torch path costs torch's per-operation overhead (some hundred small tensor
operations), not arithmetic: a 10-input QP needs a 10 x 10 factorisation and a few matrix products.
Here the condensed QP (:func:`torch_rlmpc.qp.build_qp`'s arithmetic) is built in numpy, solved
exactly on the warm-start active set (the reduced KKT system of :mod:`torch_rlmpc.kkt`, the same
equations); what does not pass gets DAQP's active set and the same exact solve (without DAQP: up to
the backend's ``max_iter`` updates by the primal-dual active-set rule).

The path only returns results it can certify the way :func:`torch_rlmpc.kkt.certify` does on its
fast path: every sample the exact solution on a well-posed active set (the same condition estimate
of the Schur complement), with a relative KKT residual at most the backend's ``tol`` and a largest
absolute violation at most half its ``accept_tol``, a Hessian that factors with an estimated
condition number at most 1e12 and a PSD S. Anything else (a degenerate or ill-conditioned set, a
non-convex or non-finite QP, a straggler DAQP does not settle) returns None and the caller solves the
whole batch on the torch path, which owns every other status. Values, actions, duals and statuses
are then those of the torch path (the same unique solution of a strictly convex QP with independent
active rows; tests compare them to 1e-9).

J_Q (:func:`value_jacobian_small`) is the Lagrangian sensitivity of the *uncondensed* problem, with
the costates of the dynamics from a backward recursion: ``dL/dtheta`` of the condensed Lagrangian
equals it for any primal-dual point (the costates zero the state derivative of the uncondensed
Lagrangian, which is the condensed one where the dynamics hold), so it equals the torch route's
autograd of the condensed Lagrangian to rounding.

When it is used (:func:`eligible`): no autograd needed, a CPU batch of at most
:data:`SMALL_BATCH_MAX` problems and :data:`SMALL_WORK_MAX` free inputs in all, a backend that
declares ``small_batch`` (``active``, ``daqp``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Tuple

import numpy as np
import torch
from torch import Tensor

from . import masks
from .kkt import QPSolution
from .masks import active_rows, canonical_lam, pdas_mask
from .reduced import assemble, compact, duals, compacted, condition_ok, probe_np, schur_ridge, system_parts
from .problem import LinearMPCProblem
from .qp import (MPCQP, condensed_costs, data_finite, dense_form, inputs_of, objective_of, rows_rhs, rows_times,
                 rows_transpose_times, s_psd_matrix, slacks_of, state_rows, trajectory_of)
from .result import LazyResult
from .residuals import relative_parts
from .xp import NP
from .tolerances import BOUND_TOL, DAQP_INF, FAST_ACCEPT

SMALL_BATCH_MAX = 32
"""Largest batch solved on this path (0 turns the path off)."""
SMALL_WORK_MAX = 480
"""Largest batch x free inputs (n x N nu) solved on this path. Measured crossover with the batched
torch path along closed-loop trajectories (one thread, README's speed section): the paper's QPs
(10 inputs) are faster here up to batch 64 (0.4x the torch path's time), the point mass's
(40 inputs) up to about 16 (0.5x at 8, 1.05x at 16, 1.5x at 32)."""


class _Decline(Exception):
    """This batch is not for the small path (the torch path solves it)."""


def eligible(n: int, device, backend, needs_grad: bool, problem: Optional[LinearMPCProblem] = None) -> bool:
    """Whether a batch of ``n`` problems goes to the small path: no autograd needed, CPU, a backend
    that declares ``small_batch``, ``n <= SMALL_BATCH_MAX`` and ``n N nu <= SMALL_WORK_MAX``."""
    work = n * (problem.horizon * problem.nu if problem is not None else 1)
    return (not needs_grad and 1 <= n <= SMALL_BATCH_MAX and work <= SMALL_WORK_MAX
            and getattr(backend, "small_batch", False) and torch.device(device).type == "cpu")


def routes_small(n: int, device, backend, problem: LinearMPCProblem, needs_grad: bool,
                 small_batch: Optional[bool]) -> bool:
    """The one dispatch rule (solve_mpc, value_jacobian): whether a batch goes to this path.
    ``small_batch`` False forces the torch path; True this path wherever it is allowed (a CPU batch,
    a backend that declares ``small_batch``, no autograd); None: :func:`eligible` decides."""
    if small_batch is False or needs_grad:
        return False
    if eligible(n, device, backend, False, problem):
        return True
    return bool(small_batch) and getattr(backend, "small_batch", False) and torch.device(device).type == "cpu"


@dataclass
class _Consts:
    """The problem's fixed data of one QP kind (V or Q) as numpy arrays, cached on the problem."""

    N: int
    nx: int
    nu: int
    steps: int
    n_u: int
    offset: int
    disc: np.ndarray        # (N+1,)
    Qc: np.ndarray          # (nx, nx)
    Rc: np.ndarray          # (nu, nu)
    Rk: np.ndarray          # (n_u, n_u) kron(diag(2 gamma^i), R) of the free inputs
    bidx: np.ndarray        # (nb,)
    w: np.ndarray           # (m2,)
    xu_f: np.ndarray        # (nb,) finite upper bounds (0 where infinite)
    xl_f: np.ndarray
    finite: tuple           # (fin_u, fin_l) (nb,) bools: the state bounds that are finite
    all_finite: bool
    ub: np.ndarray          # (n_u,)
    lb: np.ndarray
    valid: np.ndarray       # (m,) bool
    hconst: np.ndarray      # (m2 + 2 n_u,) the right-hand sides of the nn, bu and bl rows
    wmax: float             # max |w| (0 without slacks)
    all_valid: bool
    m2: int
    m: int
    rho: float
    slices: dict
    tidx: np.ndarray        # (N+1, steps): which power A^k B is block (i, j) of T (N: zero)
    layout: object          # the RowLayout
    bounded: tuple
    tensors: tuple          # w, ub, lb as tensors


def _consts(pb: LinearMPCProblem, fixed: bool) -> _Consts:
    key = ("small", fixed)
    c = pb._cache.get(key)
    if c is not None:
        return c
    N, nx, nu = pb.horizon, pb.nx, pb.nu
    steps = N - 1 if fixed else N
    disc = pb.gamma ** np.arange(N + 1, dtype=np.float64)
    offset = 1 if fixed else 0
    Rc = np.array(pb.input_cost, dtype=np.float64)
    bidx = np.array(pb.bounded, dtype=np.int64)
    nb = len(bidx)
    w = (disc[:N, None] * np.array(pb.slack_weight)[bidx][None, :]).reshape(N * nb)
    xl, xu = np.array(pb.x_lower)[bidx], np.array(pb.x_upper)[bidx]
    layout = pb.rows(fixed)
    c = _Consts(N=N, nx=nx, nu=nu, steps=steps, n_u=steps * nu, offset=offset, disc=disc,
                Qc=np.array(pb.state_cost, dtype=np.float64), Rc=Rc,
                Rk=np.kron(np.diag(2.0 * disc[offset:N]), Rc) if steps else np.zeros((0, 0)),
                bidx=bidx, w=w, xu_f=np.where(np.isfinite(xu), xu, 0.0), xl_f=np.where(np.isfinite(xl), xl, 0.0),
                finite=(np.isfinite(xu), np.isfinite(xl)), all_finite=bool(np.isfinite(xu).all() and np.isfinite(xl).all()),
                ub=np.tile(np.array(pb.u_upper), steps), lb=np.tile(np.array(pb.u_lower), steps),
                valid=np.array(layout.valid),
                wmax=float(np.abs(w).max()) if w.size else 0.0,
                hconst=rows_rhs(NP, np.zeros((1, layout.m2)), np.zeros((1, layout.m2)),
                                np.tile(np.array(pb.u_upper, dtype=np.float64), steps),
                                np.tile(np.array(pb.u_lower, dtype=np.float64), steps))[0, 2 * layout.m2:],
                all_valid=all(layout.valid), m2=layout.m2, m=layout.m,
                rho=float(pb.slack_ridge), slices=dict(pb.param_slices), layout=layout,
                tidx=np.array([[i - 1 - (j + offset) if j + offset < i else N for j in range(steps)]
                               for i in range(N + 1)], dtype=np.int64).reshape(N + 1, steps), bounded=pb.bounded,
                tensors=(torch.from_numpy(w.copy()), torch.from_numpy(np.tile(np.array(pb.u_upper), steps)),
                         torch.from_numpy(np.tile(np.array(pb.u_lower), steps))))
    pb._cache[key] = c
    return c


@dataclass
class _QP:
    """The condensed QP in numpy (:class:`torch_rlmpc.qp.MPCQP`'s fields). Arrays of the parameters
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
    k: _Consts
    theta: np.ndarray       # (n1, p)
    action: Optional[np.ndarray]
    param: Optional["_Param"] = None   # the shared theta's cache, when built from it

    @property
    def n(self) -> int:
        return self.q.shape[0]

    # the fields and row products of :class:`~torch_rlmpc.qp.MPCQP` that the shared formulas read
    w = property(lambda self: self.k.w)
    rho = property(lambda self: self.k.rho)
    ub = property(lambda self: self.k.ub)
    lb = property(lambda self: self.k.lb)
    valid = property(lambda self: self.k.valid)
    all_valid = property(lambda self: self.k.all_valid)
    m2 = property(lambda self: self.k.m2)
    nu = property(lambda self: self.k.n_u)
    layout = property(lambda self: self.k.layout)
    has_up = property(lambda self: self.k.valid[:self.k.m2])
    has_lo = property(lambda self: self.k.valid[self.k.m2:2 * self.k.m2])

    def constant_rows(self) -> np.ndarray:
        return self.const_rows

    def h(self) -> np.ndarray:
        return rows_rhs(NP, self.hu, self.hl, self.k.ub, self.k.lb)

    def G_times(self, u: np.ndarray, sigma: np.ndarray) -> np.ndarray:
        return rows_times(NP, self.T, u, sigma)

    def GT_times(self, lam: np.ndarray):
        return rows_transpose_times(self.T, lam, self.k.m2, self.k.n_u)


def build(theta: np.ndarray, state: np.ndarray, action: Optional[np.ndarray], pb: LinearMPCProblem) -> _QP:
    """The condensed QPs of ``theta (n1, p)`` (n1 = 1: shared by the batch, or n), ``state (n, nx)``
    and ``action (n, nu)`` or None. The trajectory maps by powers of A (one batched product per
    step, not :func:`torch_rlmpc.qp.build_qp`'s differentiable recursion), then the same
    :func:`~torch_rlmpc.qp.condensed_costs` and :func:`~torch_rlmpc.qp.state_rows`."""
    k = _consts(pb, action is not None)
    N, nx, nu, n_u, off = k.N, k.nx, k.nu, k.n_u, k.offset
    n1, n = theta.shape[0], state.shape[0]
    sl = k.slices
    A = theta[:, sl["A"]].reshape(n1, nx, nx)
    Bm = theta[:, sl["B"]].reshape(n1, nx, nu)
    bvec = theta[:, sl["b"]]
    S = theta[:, sl["S"]].reshape(n1, nx, nx)
    f = theta[:, sl["f"]]
    fx, fu = f[:, :nx], f[:, nx:]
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
    H, q, const, Ts, cs = condensed_costs(Tfull, c, S, fx, fu, theta[:, sl["V0"]][:, 0], action, k.Qc, k.Rc,
                                  k.Rk[None] if k.steps else None, k.disc, off)
    bidx = k.bidx
    x_up = k.xu_f + theta[:, sl["x_ub"]][:, bidx]
    x_lo = k.xl_f + theta[:, sl["x_lb"]][:, bidx]
    T, hu, hl = state_rows(NP, Ts, cs, x_up, x_lo, bidx, None if k.all_finite else k.finite)
    return _QP(H=H, q=q, const=np.broadcast_to(const, (n,)).copy(), T=T, hu=hu, hl=hl, c=c, Tfull=Tfull,
               const_rows=np.abs(T).sum(-1) == 0, k=k, theta=theta, action=action)


# ---- a shared theta: its QP data once, the state's part as affine maps ---------------------------

PARAM_CACHE = 8
"""Parameter sets whose QP data are kept per problem and QP kind (the policy and update solves of a run share one)."""
MASK_CACHE = 512
"""Active sets whose factorised reduced KKT system is kept per parameter set."""


@dataclass
class _Param:
    """The QP data of one theta that do not depend on the state (and action), and affine maps
    ``e -> data`` for those that do (``e = s`` for V, ``e = [s; a]`` for Q): the QP data are affine
    in ``e`` and the constant quadratic, so ``c = c0 + e Ce`` etc. hold exactly (to rounding)."""

    qp0: _QP                # the QP at e = 0 (H, T, Tfull, const_rows with a leading 1)
    Ce: np.ndarray          # (ne, (N+1) nx)
    Qe: np.ndarray          # (ne, n_u)
    Hue: np.ndarray         # (ne, m2)
    Hle: np.ndarray         # (ne, m2)
    Kq: np.ndarray          # (ne, ne)
    kl: np.ndarray          # (ne,)
    declined: bool          # the data checks failed (the torch path owns this theta)
    ops: dict               # active set (bytes) -> _Operator
    daqp: Optional[tuple] = None   # DAQP's form of the theta part (see _daqp_dense)
    tensors: Optional[tuple] = None   # H, T, Tfull as tensors (see _theta_tensors)
    norm: dict = field(default_factory=dict)   # normalised warm starts of single QPs
    dense: Optional[tuple] = None   # (Hd (nz, nz), Gd (m, nz)) for the single-QP residual
    cr: Optional[np.ndarray] = None   # indices of the constant state rows


def _param(theta1: np.ndarray, pb: LinearMPCProblem, fixed: bool) -> _Param:
    store = pb._cache.setdefault(("small-param", fixed), {})
    key = theta1.tobytes()
    hit = store.get(key)
    if hit is not None:
        return hit
    k = _consts(pb, fixed)
    nx, nu = k.nx, k.nu
    ne = nx + (nu if fixed else 0)
    E = np.concatenate([np.zeros((1, ne)), np.eye(ne)], 0)
    qb = build(theta1, E[:, :nx], E[:, nx:] if fixed else None, pb)
    flat_c = qb.c.reshape(ne + 1, -1)
    qp0 = _QP(H=qb.H, q=qb.q[:1], const=qb.const[:1], T=qb.T, hu=qb.hu[:1], hl=qb.hl[:1], c=qb.c[:1],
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
    p = _Param(cr=np.flatnonzero(qb.const_rows[0]), qp0=qp0, Ce=Ce, Qe=qb.q[1:] - qb.q[:1], Hue=qb.hu[1:] - qb.hu[:1], Hle=qb.hl[1:] - qb.hl[:1],
               Kq=Kq, kl=c1 - np.diagonal(Kq), declined=False, ops={})
    try:
        check_data(qp0)
    except _Decline:
        p.declined = True
    if len(store) >= PARAM_CACHE:
        store.pop(next(iter(store)))
    store[key] = p
    return p


def build_shared(p: _Param, state: np.ndarray, action: Optional[np.ndarray]) -> _QP:
    """The QPs of a batch sharing the theta of ``p``: ``state (n, nx)``, ``action (n, nu)`` or None."""
    q0 = p.qp0
    e = state if action is None else np.concatenate([state, action], -1)
    n = e.shape[0]
    const = q0.const + e @ p.kl + ((e @ p.Kq) * e).sum(-1)
    return _QP(H=q0.H, q=q0.q + e @ p.Qe, const=const, T=q0.T, hu=q0.hu + e @ p.Hue, hl=q0.hl + e @ p.Hle,
               c=(q0.c.reshape(1, -1) + e @ p.Ce).reshape(n, *q0.c.shape[1:]), Tfull=q0.Tfull,
               const_rows=q0.const_rows, k=q0.k, theta=q0.theta, action=action, param=p)


# ---- checks before solving ----------------------------------------------------------------------

def check_data(qp: _QP) -> None:
    """Raise :class:`_Decline` unless every QP is finite and convex with a well-conditioned Hessian
    and a PSD S (the torch path gives the FAILED / INACCURATE statuses and their reasons)."""
    k = qp.k
    if not data_finite(qp, NP).all():
        raise _Decline
    try:
        np.linalg.cholesky(s_psd_matrix(qp.theta[:, k.slices["S"]].reshape(-1, k.nx, k.nx), NP))
        np.linalg.cholesky(qp.H)
    except np.linalg.LinAlgError:
        raise _Decline from None
    n_u = k.n_u
    if n_u:
        p = probe_np(n_u)
        y = np.linalg.solve(qp.H, np.broadcast_to(p, qp.H.shape[:-1])[..., None])[..., 0]
        if not condition_ok(np.diagonal(qp.H, 0, -2, -1), (p * y).sum(-1), xp=NP).all():
            raise _Decline


# ---- the reduced KKT system on an active set (reduced.system / reduced.solve_reduced in numpy) ---------------

def normalise(qp: _QP, mask: np.ndarray, score: Optional[np.ndarray] = None) -> np.ndarray:
    """:func:`torch_rlmpc.kkt.normalise` (without the half mode): ``(n, m)`` bool."""
    if score is None and qp.n == 1 and qp.param is not None:
        # a warm start of one QP: the result depends on the mask and the signs of the constant rows only
        cr = qp.const_rows[0]
        key = mask.tobytes() + (qp.hu[0][cr] < 0).tobytes() + (qp.hl[0][cr] < 0).tobytes()
        out = qp.param.norm.get(key)
        if out is None:
            out = masks.normalise(qp, mask, xp=NP)
            if len(qp.param.norm) >= MASK_CACHE:
                qp.param.norm.pop(next(iter(qp.param.norm)))
            qp.param.norm[key] = out
        return out
    return masks.normalise(qp, mask, score, xp=NP)


def solve_on(qp: _QP, mask: np.ndarray):
    """The exact solution on the active sets ``mask (n, m)``: ``(u, sigma, lam, well (n,) bool)``.

    The reduced system of :mod:`torch_rlmpc.reduced` (:func:`~torch_rlmpc.reduced.system_parts`,
    :func:`~torch_rlmpc.reduced.compact`, :func:`~torch_rlmpc.reduced.assemble`, the same ridge and
    condition estimate), factorised by numpy's batched LU solves. ``well``: the Schur complement of
    the equality rows is well conditioned; where it is not, the point is meaningless."""
    if qp.n == 1 and qp.param is not None:
        out = _solve_cached(qp, mask)
        if out is not None:
            return out
    n = qp.n
    sy = system_parts(qp, mask, xp=NP)
    Hp, qv = sy.Hp, sy.qv
    order, valid, kmax = compact(sy.E, NP)
    if kmax == 0:
        u = np.linalg.solve(Hp, -qv[..., None])[..., 0]
        mu = np.zeros_like(sy.E)
        well = np.ones(n, dtype=bool)
    else:
        Cc, dc = compacted(sy, order, valid, NP)                         # (n, kmax, n_u), (n, kmax)
        Y = np.linalg.solve(Hp, np.concatenate([-qv[..., None], Cc.transpose(0, 2, 1)], axis=-1))
        y0, W = Y[..., :1], Y[..., 1:]                                   # Hp^-1 (-qv), Hp^-1 Cc'
        Sm = Cc @ W
        ii = np.arange(kmax)
        Sm[:, ii, ii] += 1.0 - valid
        rhs = valid * (Cc @ y0)[..., 0] - dc
        p = probe_np(kmax) * valid
        bad = np.zeros(n, dtype=bool)
        try:
            Z = np.linalg.solve(Sm, np.stack([rhs, p], axis=-1))         # (n, kmax, 2)
        except np.linalg.LinAlgError:
            for i in range(n):
                try:
                    np.linalg.cholesky(Sm[i])
                    np.linalg.solve(Sm[i], rhs[i])
                except np.linalg.LinAlgError:
                    bad[i] = True
            Sm[:, ii, ii] += schur_ridge(Sm, bad, valid, NP)
            Z = np.linalg.solve(Sm, np.stack([rhs, p], axis=-1))
        muc = Z[..., 0]
        well = (condition_ok(Sm.diagonal(0, -2, -1) * valid, (p * Z[..., 1]).sum(-1), (p * p).sum(-1), NP)
                | (valid[:, 0] == 0)) & ~bad
        u = (y0 - W @ muc[..., None])[..., 0]
        mu = NP.put_cols(sy.E, order, muc * valid)
    sigma, lam = assemble(qp, sy, u, mu, NP)
    return u, sigma, lam, well & np.isfinite(u).all(-1)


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


def _operator(p: "_Param", mask: np.ndarray) -> Optional[_Operator]:
    """The factorised system of active set ``mask (m,)`` for the theta of ``p`` (cached); None where a
    factorisation fails (a degenerate set: the vectorised :func:`solve_on` regularises it)."""
    key = mask.tobytes()
    op = p.ops.get(key, False)
    if op is not False:
        return op
    from scipy.linalg import lapack
    qp = p.qp0
    k = qp.k
    m2, n_u = k.m2, k.n_u
    sy = system_parts(qp, mask[None], xp=NP)
    up, lo, bu, bl, pen, eqs, r = sy.up[0], sy.lo[0], sy.bu[0], sy.bl[0], sy.pen[0], sy.eqs[0], sy.r[0]
    e_idx = np.flatnonzero(sy.E[0])                     # the equality rows (state rows, then input bounds)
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
                well = bool(condition_ok(np.diagonal(Sm)[None], np.array([pr @ y]), pr @ pr, NP)[0])
            else:
                LS = None
        if LS is not None or not C.shape[0]:
            # reduced.duals in index form: its constant part (sigma = 0, mu = 0) and where mu and
            # the penalty rows' slacks enter
            lam0 = duals(qp, sy, np.zeros((1, m2)), np.zeros((1, m2 + n_u)), NP)[0]
            p_idx = np.flatnonzero(pen)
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


def _solve_cached(qp: _QP, mask: np.ndarray):
    """:func:`solve_on` for one QP of a cached theta, by its cached factorisation; None if there is none."""
    op = _operator(qp.param, mask[0])
    if op is None:
        return None
    k = qp.k
    h_ul = np.concatenate([qp.hu[0], qp.hl[0]])
    q = qp.q[0]
    if op.p_idx.size:
        hr_p = h_ul[op.p_pos]
        q = q + op.rpp @ (op.w_p - k.rho * hr_p)
    y0 = _potrs(op.LH, -q)
    ns = op.s_idx.size
    if op.LS is not None:
        d = op.d0.copy()
        d[:ns] = h_ul[op.s_pos]
        mu_c = _potrs(op.LS, op.C @ y0 - d)
        u = y0 - op.W @ mu_c
    else:
        mu_c = op.d0
        u = y0
    lam = op.lam0.copy()
    sigma = np.zeros(k.m2)
    if ns:
        lam[op.pos_side] = mu_c[:ns]
        lam[op.pos_nn] -= mu_c[:ns]
    if op.b_idx.size:
        lam[op.pos_b] = mu_c[ns:]
    if op.p_idx.size:
        sp = op.r[op.p_idx] @ u - hr_p
        sigma[op.p_idx] = sp
        lam[op.pos_pen] += k.rho * sp
    return u[None], sigma[None], lam[None], np.array([op.well and bool(np.isfinite(u).all())])


def _potrs(L: np.ndarray, b: np.ndarray) -> np.ndarray:
    from scipy.linalg import lapack
    x, _ = lapack.dpotrs(L, b, lower=1)
    return x


def _select(qp: _QP, j: np.ndarray) -> _QP:
    shared = qp.H.shape[0] == 1 and qp.n != 1
    pj = slice(None) if shared else j
    return _QP(H=qp.H[pj], q=qp.q[j], const=qp.const[j], T=qp.T[pj], hu=qp.hu[j], hl=qp.hl[j], c=qp.c[j],
               Tfull=qp.Tfull[pj], const_rows=qp.const_rows[pj], k=qp.k, theta=qp.theta[pj],
               action=None if qp.action is None else qp.action[j], param=qp.param)


def _daqp_dense(qp: _QP, i: int):
    """DAQP's form of QP ``i``'s theta part: ``(Hd, Ad, lower)`` (cached on a shared theta's :class:`_Param`):
    :func:`~torch_rlmpc.qp.dense_form`'s Hessian and state rows.

    The slacks' nonnegativity and the input bounds are DAQP's simple bounds; the state rows its
    general rows (absent ones left out)."""
    if qp.param is not None and qp.param.daqp is not None:
        return qp.param.daqp
    k = qp.k
    m2 = k.m2
    vu, vl = k.valid[:m2], k.valid[m2:2 * m2]
    pi = 0 if qp.H.shape[0] == 1 else i
    Hd, Gd = dense_form(NP, qp.H[pi:pi + 1], qp.T[pi:pi + 1], k.rho)
    Hd, Gd = Hd[0], Gd[0]
    Ad = np.ascontiguousarray(np.concatenate([Gd[:m2][vu], Gd[m2:2 * m2][vl]], 0))
    lower = np.concatenate([k.lb, np.zeros(m2), np.full(int(vu.sum()) + int(vl.sum()), -DAQP_INF)])
    out = (Hd, Ad, lower)
    if qp.param is not None:
        qp.param.daqp = out
    return out


def _daqp_masks(qp: _QP) -> Tuple[np.ndarray, np.ndarray]:
    """DAQP's active sets, one QP at a time, cold (measured: DAQP warm-started from the failed guess
    was slower, 346-366 vs 268-296 us per QP): ``(mask (n, m), found (n,))``. The rows whose dual
    exceeds their slack (:func:`~torch_rlmpc.masks.active_rows`, as the torch path reads DAQP's point)."""
    import daqp
    k = qp.k
    n, m2 = qp.n, k.m2
    vu, vl = k.valid[:m2], k.valid[m2:2 * m2]
    src, sgn = _daqp_rows(k)
    mask = np.zeros((n, k.m), dtype=bool)
    found = np.zeros(n, dtype=bool)
    inf_s = np.full(m2, DAQP_INF)
    for i in range(n):
        Hd, Ad, lower = _daqp_dense(qp, i)
        upper = np.concatenate([k.ub, inf_s, qp.hu[i][vu], qp.hl[i][vl]])
        qd = np.concatenate([qp.q[i], k.w])
        x, _, exitflag, info = daqp.solve(Hd, qd, Ad, upper, lower)
        if exitflag < 1 or x is None:
            continue
        full = np.maximum(sgn * np.asarray(info["lam"])[src], 0.0)      # the duals in the rows' order
        z_u, z_s = x[None, :k.n_u], x[None, k.n_u:]
        slack = np.concatenate([qp.hu[i], qp.hl[i], k.hconst]) - rows_times(NP, qp.T[min(i, qp.T.shape[0] - 1)], z_u, z_s)[0]
        mask[i] = active_rows(qp, full, slack)
        found[i] = True
    return mask, found


def _daqp_rows(k: _Consts) -> Tuple[np.ndarray, np.ndarray]:
    """Where each row's dual sits in DAQP's multipliers (simple bounds on ``z = [u, sigma]``, then the
    present state rows) and its sign: ``(src (m,), sign (m,))``; absent rows read a zero sign."""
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
        out = k.__dict__["_daqp_rows"] = (src, sgn)
    return out


SMALL_TRIES = 1
"""Exact solves (the warm start, then primal-dual active-set updates) before a QP of the small path
goes to DAQP (measured: see the README's speed section)."""


def solve_qp(qp: _QP, warm: Optional[np.ndarray], tol: float, accept_tol: float, max_iter: int, c: float,
             use_daqp: bool):
    """Certified exact solutions of every QP of the batch, or :class:`_Decline`.

    Tries the warm start (or the unconstrained solution), then DAQP's active set (without DAQP: up
    to ``max_iter`` primal-dual active-set updates). One QP of a cached theta takes the same steps on
    the factorisations cached per active set (:func:`solve_on`) and the dense residual.
    Returns ``(u, sigma, lam, mask, residual, bound, iterations, slack)``."""
    n = qp.n
    mask = normalise(qp, np.zeros((n, qp.k.m), dtype=bool) if warm is None else warm)
    tries = min(int(max_iter), SMALL_TRIES) if use_daqp else int(max_iter)
    pieces = []                     # (indices into the batch or None for all of it, the parts solved there)
    idx = None
    sub = qp
    iters = 0
    # the path taken depends on the inputs only, never on what the caches hold: a resumed run
    # repeats its solves bit for bit (a skip of warm starts "from another theta", keyed on the
    # solves seen before, was measured 9% faster in learning and removed for this reason)
    for it in range(max(tries, 1)):
        iters = it + 1
        u, s, lam, well = solve_on(sub, mask)
        res, num, slack = _residual(sub, u, s, lam)
        passed = well & (res <= tol)
        if passed.all():
            pieces.append((idx, (u, s, lam, mask, res, num, slack)))
            sub = None
            break
        if passed.any():
            go = ~passed
            at = np.arange(n) if idx is None else idx
            pieces.append((at[passed], tuple(p[passed] for p in (u, s, lam, mask, res, num, slack))))
            sub, u, s, lam, slack, idx, mask = _select(sub, go), u[go], s[go], lam[go], slack[go], at[go], mask[go]
        if it + 1 < tries:
            mask = pdas_mask(sub, u, s, lam, c, slack, xp=NP)
    if sub is not None:
        if not use_daqp:
            raise _Decline
        guess, found = _daqp_masks(sub)
        if not found.all():
            raise _Decline
        guess = normalise(sub, guess)
        u, s, lam, well = solve_on(sub, guess)
        res, num, slack = _residual(sub, u, s, lam)
        if not (well & (res <= tol)).all():
            raise _Decline
        pieces.append((idx, (u, s, lam, guess, res, num, slack)))
    if len(pieces) == 1 and pieces[0][0] is None:
        out = pieces[0][1]          # one piece covering the batch in order (always for one QP)
    else:
        out = [np.empty((n,) + p.shape[1:], dtype=p.dtype) for p in pieces[0][1]]
        for at, parts in pieces:
            for o, p in zip(out, parts):
                o[at] = p
    u, s, lam, mask, res, num, slack = out
    if not (num <= FAST_ACCEPT * accept_tol).all():
        raise _Decline              # the scaled check decides this one (torch path)
    return u, s, lam, mask, res, num, iters, slack


def _residual(qp: _QP, u, s, lam):
    """:func:`torch_rlmpc.residuals.relative_parts` (one QP of a cached theta: :func:`_one_residual`)."""
    if qp.n == 1 and qp.param is not None:
        res, num, slack = _one_residual(qp, u[0], s[0], lam[0])
        return np.array([res]), np.array([num]), slack[None]
    return relative_parts(qp, u, s, lam, NP)


def _dense(p: _Param):
    """``(Hd (nz, nz), Gd (m, nz))``: the theta's QP in dense form (absent rows zero), cached."""
    if p.dense is None:
        qp = p.qp0
        Hd, Gd = dense_form(NP, qp.H, qp.T, qp.k.rho)
        Gd = Gd[0]
        Gd[~qp.k.valid] = 0.0
        p.dense = (Hd[0], np.ascontiguousarray(Gd))
    return p.dense


def _one_residual(qp: _QP, u, sigma, lam):
    """:func:`torch_rlmpc.residuals.relative_parts` of one QP of a cached theta, on 1-D arrays and the
    dense form (the same terms; 68 vs 160 us per call measured on a loaded machine, the single QP's
    hot loop): ``(res, numerator, slack (m,))`` as floats and an array."""
    k = qp.k
    Hd, Gd = _dense(qp.param)
    z = np.concatenate([u, sigma])
    qd = np.concatenate([qp.q[0], k.w])
    r = Hd @ z + qd + lam @ Gd
    h = np.concatenate([qp.hu[0], qp.hl[0], k.hconst])      # qp.h()[0], in one call
    slack = h - Gd @ z
    num = max(float(np.abs(r).max()) if r.size else 0.0, -float(slack.min()), -float(lam.min()),
              abs(float(lam @ slack)), 0.0)
    if not k.all_valid:                     # a dual on an absent row (Gd's zero rows) is an error
        num = max(num, float(np.abs(lam[~k.valid]).max()))
    scale = 1.0 + max(float(np.abs(qd).max()) if qd.size else 0.0, 0.0) + float(np.abs(h).max()) \
        + float(np.abs(lam).max())
    res = num / scale
    if not np.isfinite(res):
        return float("inf"), float("inf"), slack
    return res, num, slack


def canonical_duals(qp: _QP, lam: np.ndarray) -> np.ndarray:
    """:func:`torch_rlmpc.kkt.canonical_duals` (:func:`~torch_rlmpc.masks.canonical_lam`) in numpy."""
    if qp.n == 1 and qp.param is not None:
        cr = qp.param.cr                   # one QP of a cached theta: its constant rows are known
        if not (np.abs(qp.hu[0, cr]) <= BOUND_TOL).any() and not (np.abs(qp.hl[0, cr]) <= BOUND_TOL).any():
            return lam
    return canonical_lam(qp, lam, BOUND_TOL, NP)


# ---- the result ----------------------------------------------------------------------------------

def _t(a: np.ndarray, n: Optional[int] = None) -> Tensor:
    t = torch.from_numpy(np.ascontiguousarray(a))
    return t.expand(n, *t.shape[1:]) if (n is not None and t.shape[0] != n) else t


def _theta_tensors(qp: _QP, n: int):
    """``H, T, Tfull`` as tensors of batch n (a shared theta's made once)."""
    p = qp.param
    if p is None:
        return _t(qp.H, n), _t(qp.T, n), _t(qp.Tfull, n)
    if p.tensors is None:
        p.tensors = (_t(qp.H), _t(qp.T), _t(qp.Tfull))
    return tuple(t.expand(n, *t.shape[1:]) for t in p.tensors)


def _result(qp: _QP, pb: LinearMPCProblem, u, sigma, lam, mask, residual, bound, iters, fallback: bool,
            dtype: torch.dtype, slack: Optional[np.ndarray] = None):
    """The :class:`~torch_rlmpc.result.LazyResult` of certified solutions (every sample OK).

    Value, action, inputs, status, residual, reason and the active set are made at once; the
    predicted states, slacks, the QP and the raw solution when first read (the same tensors the
    batched path gives, made only for a caller that reads them)."""
    k = qp.k
    n = qp.n
    lam = canonical_duals(qp, lam)
    if slack is None:
        slack = qp.h() - qp.G_times(u, sigma)
    active = active_rows(qp, lam, slack)
    value = objective_of(qp.H, qp.q, k.w, k.rho, qp.const, u, sigma)
    inputs = _t(inputs_of(NP, u, qp.action, k.nu))
    value_t, res_t = _t(value), _t(residual)
    if dtype != torch.float64:
        inputs, value_t, res_t = inputs.to(dtype), value_t.to(dtype), res_t.to(dtype)
    zeros_i = torch.zeros(n, dtype=torch.int64)
    return LazyResult(value=value_t, action=inputs[:, 0, :], inputs=inputs, status=zeros_i, residual=res_t,
                      reason=zeros_i, active_cache=_t(active), make=_lazy_parts,
                      args=(qp, u, sigma, lam, mask, residual, bound, iters, fallback, dtype))


def _lazy_parts(qp: _QP, u, sigma, lam, mask, residual, bound, iters, fallback, dtype):
    """``(states, slacks, MPCQP, QPSolution)`` of a :class:`~torch_rlmpc.result.LazyResult`."""
    k = qp.k
    n = qp.n
    states = trajectory_of(qp.c, qp.Tfull, u)
    sl = slacks_of(NP, sigma, k.bounded, k.N, k.nx)
    H_t, T_t, Tfull_t = _theta_tensors(qp, n)
    w_t, ub_t, lb_t = k.tensors
    tq = MPCQP(H=H_t, q=_t(qp.q), w=w_t.expand(n, -1), rho=k.rho, const=_t(qp.const), T=T_t,
               hu=_t(qp.hu), hl=_t(qp.hl), ub=ub_t, lb=lb_t, layout=k.layout, c=_t(qp.c),
               Tfull=Tfull_t, bounded=k.bounded, nu_step=k.nu,
               fixed_action=None if qp.action is None else _t(qp.action))
    zeros_i = torch.zeros(n, dtype=torch.int64)
    sol = QPSolution(u=_t(u), sigma=_t(sigma), lam=_t(lam), status=zeros_i, residual=_t(residual),
                     iterations=iters, fallback=torch.zeros(n, dtype=torch.bool) if fallback else None,
                     reason=zeros_i.clone(), mask=_t(mask), exact=torch.ones(n, dtype=torch.bool), bound=_t(bound))
    states_t, slacks_t = _t(states), _t(sl)
    if dtype != torch.float64:
        states_t, slacks_t = states_t.to(dtype), slacks_t.to(dtype)
    return states_t, slacks_t, tq, sol


def _np(t: Tensor) -> np.ndarray:
    t = t.detach()
    if t.dtype != torch.float64:
        t = t.to(torch.float64)
    return t.numpy() if t.is_contiguous() else np.ascontiguousarray(t.numpy())


def _numpy_inputs(theta: Tensor, state: Tensor, action: Optional[Tensor]):
    th = theta.detach()
    if th.shape[0] > 1 and (th.stride(0) == 0 or bool((th == th[:1]).all())):
        th = th[:1]
    return _np(th), _np(state), None if action is None else _np(action)


def _warm(warm_start, n: int, m: int, backend) -> Optional[np.ndarray]:
    if warm_start is None or not getattr(backend, "warm_start", False):
        return None
    if not isinstance(warm_start, Tensor) or tuple(warm_start.shape) != (n, m):
        from .active_set import check_warm_start
        check_warm_start(_Shape(n, m), warm_start)       # raises the usual error
    w = warm_start.detach()
    if w.dtype != torch.bool or w.device.type != "cpu":
        w = w.to(device="cpu", dtype=torch.bool)
    return w.numpy()


@dataclass
class _Shape:
    n: int
    m: int


def _solve_np(theta, state, action, problem, backend, warm_start):
    th, s, a = _numpy_inputs(theta, state, action)
    if th.shape[0] == 1:
        p = _param(th, problem, a is not None)
        if p.declined:
            raise _Decline
        qp = build_shared(p, s, a)
        # a sum of finite numbers that overflows declines too (harmless: the torch path decides)
        if not np.isfinite(qp.q.sum() + qp.hu.sum() + qp.hl.sum() + qp.const.sum()):
            raise _Decline
    else:
        qp = build(th, s, a, problem)
        check_data(qp)
    warm = _warm(warm_start, qp.n, qp.k.m, backend)
    out = solve_qp(qp, warm, backend.tol, backend.accept_tol, getattr(backend, "max_iter", 0),
                   getattr(backend, "c", 1.0), getattr(backend, "use_daqp", True))
    return qp, out


def solve_small(theta: Tensor, state: Tensor, action: Optional[Tensor], problem: LinearMPCProblem, backend,
                warm_start: Optional[Tensor] = None):
    """The small-batch path of :func:`torch_rlmpc.functional.solve_mpc` (same arguments, no autograd).

    Args:
        theta: ``(n, p)``; state: ``(n, nx)``; action: ``(n, nu)`` or None; warm_start: ``(n, m)`` bool or None.
    Returns:
        :class:`~torch_rlmpc.functional.MPCResult` (every sample OK, float64 tensors, or theta's
        dtype), or None when the batch needs the torch path (see the module docstring).
    """
    try:
        qp, (u, s, lam, mask, res, bound, iters, slack) = _solve_np(theta, state, action, problem, backend, warm_start)
    except _Decline:
        return None
    return _result(qp, problem, u, s, lam, mask, res, bound, iters, backend.name == "active", theta.dtype, slack)


def lagrangian_jacobian(qp: _QP, u: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """``dL/dtheta (n, p)`` at ``(u, lam)`` by the costates of the uncondensed problem.

    With x the predicted states and u_i all inputs (u_0 = a for Q), the costates
    ``p_N = 2 gamma^N S_sym x_N``, ``p_i = 2 gamma^i Q x_i + gamma^i f_x + A' p_{i+1} + (lam_up_i - lam_lo_i)``
    (1 <= i < N, the state rows' duals placed on their coordinates) zero the state derivative of the
    uncondensed Lagrangian; then ``dL/dA = sum_i p_{i+1} x_i'``, ``dL/dB = sum_i p_{i+1} u_i'``,
    ``dL/db = sum_i p_{i+1}``, ``dL/df = sum_i gamma^i [x_i; u_i]``, ``dL/dS = gamma^N x_N x_N'``,
    ``dL/dV0 = 1``, ``dL/dx_ub = -sum_i lam_up_i``, ``dL/dx_lb = sum_i lam_lo_i``.
    """
    k = qp.k
    n, N, nx, nu, m2 = qp.n, k.N, k.nx, k.nu, k.m2
    sl = k.slices
    th = np.broadcast_to(qp.theta, (n, qp.theta.shape[1]))
    A = th[:, sl["A"]].reshape(n, nx, nx)
    S = th[:, sl["S"]].reshape(n, nx, nx)
    fx = th[:, sl["f"]][:, :nx]
    K = N + 1
    x = trajectory_of(qp.c, qp.Tfull, u)
    uu = inputs_of(NP, u, qp.action, nu)
    nb, bidx = len(k.bidx), k.bidx
    lup = lam[:, :m2].reshape(n, N, nb)
    llo = lam[:, m2:2 * m2].reshape(n, N, nb)
    if not k.all_valid:
        lup = lup * k.valid[:m2].reshape(N, nb)
        llo = llo * k.valid[m2:2 * m2].reshape(N, nb)
    dlam = np.zeros((n, N, nx))
    dlam[:, :, bidx] = lup - llo
    disc = k.disc
    S_sym = 0.5 * (S + S.transpose(0, 2, 1))
    P = np.empty((n, K, nx))                    # P[:, i] = p_i, i = 1..N
    P[:, N] = 2.0 * disc[N] * np.matmul(S_sym, x[:, N, :, None])[..., 0]
    At = A.transpose(0, 2, 1)
    xQ = x @ k.Qc                               # (n, K, nx)
    for i in range(N - 1, 0, -1):
        P[:, i] = (2.0 * disc[i]) * xQ[:, i] + disc[i] * fx + np.matmul(At, P[:, i + 1, :, None])[..., 0] + dlam[:, i]
    Pn = P[:, 1:]                               # p_{i+1}, i = 0..N-1: (n, N, nx)
    xs = x[:, :N]
    J = np.zeros((n, th.shape[1]))
    J[:, sl["V0"]] = 1.0
    dn = disc[:N].reshape(1, N, 1)
    J[:, sl["f"]] = np.concatenate([(dn * xs).sum(1), (dn * uu).sum(1)], axis=-1)
    J[:, sl["S"]] = (disc[N] * x[:, N, :, None] * x[:, N, None, :]).reshape(n, nx * nx)
    J[:, sl["A"]] = np.matmul(Pn.transpose(0, 2, 1), xs).reshape(n, nx * nx)
    J[:, sl["B"]] = np.matmul(Pn.transpose(0, 2, 1), uu).reshape(n, nx * nu)
    J[:, sl["b"]] = Pn.sum(1)
    xub = np.zeros((n, nx))
    xlb = np.zeros((n, nx))
    xub[:, bidx] = -lup.sum(1)
    xlb[:, bidx] = llo.sum(1)
    J[:, sl["x_ub"]] = xub
    J[:, sl["x_lb"]] = xlb
    return J


def value_jacobian_small(theta: Tensor, state: Tensor, action: Optional[Tensor], problem: LinearMPCProblem,
                         backend, warm_start: Optional[Tensor] = None):
    """The small-batch path of :func:`torch_rlmpc.jacobians.value_jacobian` (the Lagrangian route).

    Args:
        theta: ``(n, p)``; state: ``(n, nx)``; action: ``(n, nu)`` or None; warm_start: ``(n, m)`` bool or None.
    Returns:
        ``(values (n,), J (n, p), result)`` as the torch route gives them, or None when the batch
        needs the torch path.
    """
    try:
        qp, (u, s, lam, mask, res, bound, iters, slack) = _solve_np(theta, state, action, problem, backend, warm_start)
    except _Decline:
        return None
    result = _result(qp, problem, u, s, lam, mask, res, bound, iters, backend.name == "active", torch.float64, slack)
    J = torch.from_numpy(lagrangian_jacobian(qp, u, canonical_duals(qp, lam)))
    value = result.value
    if theta.dtype != torch.float64:
        value, J = value.to(theta.dtype), J.to(theta.dtype)
        result = _result(qp, problem, u, s, lam, mask, res, bound, iters, backend.name == "active", theta.dtype, slack)
    return value, J, result
