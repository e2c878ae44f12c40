"""The MPC of a :class:`~torch_rlmpc.problem.LinearMPCProblem` as a condensed, batched QP; no solver code.

The states are eliminated: ``x_i = c_i + T_i u`` with ``c_i`` and ``T_i`` computed from
``(A, B, b, s)``, so the QP's variables are ``z = [u, sigma]``: the free inputs ``u`` (time-major,
``nu`` per step) and the slacks ``sigma`` (one per time step ``i < N`` and bounded state coordinate).
For Q(s, a) the first input is fixed, ``u_0 = a``: it is substituted into the data, so its bounds
disappear.

The condensed data are not affine in theta (powers of A appear), which is fine: gradients are taken
by autograd through this builder (per-sample parameter copies), not through a constant Jacobian.

The build is written once, :func:`condensed_data` on :func:`qp_constants`, over the namespace of its
arrays (torch or numpy, :mod:`torch_rlmpc.qp.xp`). Its two callers differ only in what their paths need
alone: :func:`build_qp` (torch, differentiable, theta per sample) passes :func:`recursion_maps`, the
step-by-step recursion whose autograd graph the gradients are those of, and returns an :class:`MPCQP`;
:func:`torch_rlmpc.qp.small_qp.build` (the host path) passes the batched powers of A and caches the
constants and a shared theta's parts. The two trajectory maps round differently (``A (A B)`` against
``(A A) B``), so each path keeps its own to keep its results to the bit.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

from torch_rlmpc.problem import LinearMPCProblem, RowLayout
from torch_rlmpc.qp.tolerances import S_PSD_TOL
from torch_rlmpc.qp.xp import namespace_of
from torch_rlmpc.transforms import outside_transforms


@dataclass
class MPCQP:
    """The condensed QP of a batch of n problems, in structured form.

    Variables ``z = [u (n, n_u), sigma (n, m2)]``. Objective::

        1/2 u' H u + q' u + w' sigma + rho/2 ||sigma||^2 + const

    Rows (dense ``G z <= h``, in this order; ``lam`` follows it; see :class:`RowLayout`):
    ``up: T u - sigma <= hu``, ``lo: -T u - sigma <= hl``, ``nn: -sigma <= 0``,
    ``bu: u <= ub``, ``bl: -u <= -lb``. Rows of infinite bounds are absent (``valid`` False): their
    entries of ``hu``/``hl`` are 0 placeholders, their duals are 0, and no check counts them.
    """

    H: Tensor          # (n, n_u, n_u)
    q: Tensor          # (n, n_u)
    w: Tensor          # (n, m2)
    rho: float
    const: Tensor      # (n,)
    T: Tensor          # (n, m2, n_u): the bounded state rows x_{i,k}, i < N, as functions of u
    hu: Tensor         # (n, m2)
    hl: Tensor         # (n, m2)
    ub: Tensor         # (n_u,) upper input bounds of the free inputs
    lb: Tensor         # (n_u,) lower input bounds
    layout: RowLayout
    c: Tensor          # (n, N+1, nx): state offsets, x = c + Tfull u
    Tfull: Tensor      # (n, N+1, nx, n_u)
    bounded: Tuple[int, ...]  # the state coordinates that have slacks
    nu_step: int       # inputs per time step
    fixed_action: Optional[Tensor] = None  # (n, nu) when u_0 is imposed (Q), else None

    MEMO = ("_h_memo", "_const_memo", "_scale_memo")
    """The names of the values of the QP's data alone that :meth:`memo` keeps."""

    @functools.cached_property
    def n(self) -> int:
        """Number of QPs (read once: the QP's tensors are not replaced by others of another size)."""
        return self.H.shape[0]

    @functools.cached_property
    def nu(self) -> int:
        """Number of free inputs ``n_u`` (the u part of z; read once, as :attr:`n`)."""
        return self.H.shape[-1]

    def memo(self, name: str, make, *args):
        """``make(*args)``, a value of the QP's data alone (``name`` in :data:`MEMO`): kept on the QP where
        made without autograd, and passed on by :meth:`select` (the QP's tensors are not edited in
        place); made anew where autograd is on (so that it carries the gradient)."""
        if torch.is_grad_enabled():
            return make(*args)
        d = self.__dict__
        v = d.get(name)
        if v is None:
            v = d[name] = make(*args)
        return v

    @property
    def m2(self) -> int:
        return self.layout.m2

    @property
    def nz(self) -> int:
        return self.nu + self.m2

    @property
    def m(self) -> int:
        return self.layout.m

    @property
    def has_up(self) -> Tensor:
        """``(m2,)`` bool: the slack coordinate has an upper bound row."""
        return self._valid[: self.m2]

    @property
    def has_lo(self) -> Tensor:
        return self._valid[self.m2: 2 * self.m2]

    @property
    def valid(self) -> Tensor:
        """``(m,)`` bool: rows that exist (False for infinite bounds)."""
        return self._valid

    @property
    def _valid(self) -> Tensor:
        v = getattr(self, "_valid_t", None)
        if v is None:
            v = torch.tensor(self.layout.valid, dtype=torch.bool, device=self.H.device)
            object.__setattr__(self, "_valid_t", v)
        return v

    @property
    def all_valid(self) -> bool:
        return self.layout.all_valid

    def h(self) -> Tensor:
        """Right-hand side of all rows, ``(n, m)`` (0 on absent rows)."""
        return self.memo("_h_memo", rows_rhs, self.hu, self.hl, self.ub, self.lb)

    def G_times(self, u: Tensor, sigma: Tensor) -> Tensor:
        """``G z`` for ``z = [u, sigma]``: ``(n, m)`` (absent rows included, as if they existed)."""
        return rows_times(self.T, u, sigma)

    def GT_times(self, lam: Tensor) -> Tuple[Tensor, Tensor]:
        """``G' lam`` split into its u part ``(n, n_u)`` and sigma part ``(n, m2)``."""
        return rows_transpose_times(self.T, lam, self.m2, self.nu)

    def objective(self, u: Tensor, sigma: Tensor) -> Tensor:
        """The QP objective (ridge and constant included) at ``(u, sigma)``: ``(n,)``."""
        return objective_of(self.H, self.q, self.w, self.rho, self.const, u, sigma)

    def lagrangian(self, u: Tensor, sigma: Tensor, lam: Tensor) -> Tensor:
        """``L = objective + lam' (G z - h)``: ``(n,)``. Its theta-gradient at a KKT point is dV/dtheta;
        :func:`torch_rlmpc.qp.sensitivity.lagrangian_jacobian` writes it out (autograd of this is its test oracle)."""
        r = self.G_times(u, sigma) - self.h()
        if not self.all_valid:
            r = torch.where(self.valid, r, torch.zeros_like(r))
        return self.objective(u, sigma) + (lam * r).sum(-1)

    def constant_rows(self) -> Tensor:
        """``(n, m2)`` bool: state rows that do not depend on the free inputs (x_0 = s, and x_1 for Q)."""
        return self.memo("_const_memo", _constant_rows, self.T)

    def select(self, idx: Tensor) -> "MPCQP":
        """The sub-batch ``idx`` (an index or boolean tensor over the n problems) as a new MPCQP (with
        the selected rows of the values :meth:`memo` kept, where autograd is off)."""
        fa = None if self.fixed_action is None else self.fixed_action[idx]
        out = MPCQP(H=self.H[idx], q=self.q[idx], w=self.w[idx], rho=self.rho, const=self.const[idx],
                    T=self.T[idx], hu=self.hu[idx], hl=self.hl[idx], ub=self.ub, lb=self.lb, layout=self.layout,
                    c=self.c[idx], Tfull=self.Tfull[idx], bounded=self.bounded, nu_step=self.nu_step,
                    fixed_action=fa)
        if not torch.is_grad_enabled():
            d, od = self.__dict__, out.__dict__
            for name in self.MEMO:
                v = d.get(name)
                if v is not None:
                    od[name] = v[idx]
        return out

    def split(self, z: Tensor) -> Tuple[Tensor, Tensor]:
        """``z (n, nz)`` -> ``(u (n, n_u), sigma (n, m2))``."""
        return z[:, : self.nu], z[:, self.nu:]

    def dense(self) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
        """The same QP as dense tensors for generic solvers: ``min 1/2 z' Hd z + qd' z s.t. Gd z <= hd``.

        Only the rows that exist are included (``valid``; see :meth:`full_duals` to map their duals
        back). Returns ``Hd (n, nz, nz)``, ``qd (n, nz)``, ``Gd (n, m_valid, nz)``, ``hd (n, m_valid)``
        (the constant is left out; add ``const``).
        """
        Hd, Gd = dense_form(self.H, self.T, self.rho)
        qd = torch.cat([self.q, self.w], dim=-1)
        hd = self.h()
        if not self.all_valid:
            Gd, hd = Gd[:, self.valid], hd[:, self.valid]
        return Hd, qd, Gd, hd

    def full_duals(self, lam_dense: Tensor) -> Tensor:
        """Duals of :meth:`dense`'s rows ``(n, m_valid)`` placed in the full row order ``(n, m)``."""
        if self.all_valid:
            return lam_dense
        out = lam_dense.new_zeros(lam_dense.shape[0], self.m)
        out[:, self.valid] = lam_dense
        return out

    def trajectory(self, u: Tensor) -> Tensor:
        """Predicted states ``x_0..x_N`` for free inputs ``u (n, n_u)``: ``(n, N+1, nx)``."""
        return trajectory_of(self.c, self.Tfull, u)

    def inputs(self, u: Tensor) -> Tensor:
        """All inputs ``u_0..u_{N-1}`` (the imposed u_0 included): ``(n, N, nu)``."""
        return inputs_of(u, self.fixed_action, self.nu_step)

    def slacks(self, sigma: Tensor, nx: int) -> Tensor:
        """Slacks per time step and state coordinate ``(n, N, nx)`` (0 where a coordinate has none)."""
        return slacks_of(sigma, self.bounded, self.c.shape[1] - 1, nx)


# ---- the solution's parts (objective, trajectories), written once for torch and numpy -----------

def objective_of(H, q, w, rho: float, const, u, sigma):
    """``1/2 u' H u + q' u + w' sigma + rho/2 ||sigma||^2 + const``: ``(n,)``."""
    rsum = namespace_of(u).sum_last                 # .sum(-1) (numpy's without its Python frame)
    quad = 0.5 * (u[:, None, :] @ H @ u[..., None]).reshape(-1)
    return quad + rsum(q * u) + rsum(w * sigma) + 0.5 * rho * rsum(sigma * sigma) + const


def trajectory_of(c, Tfull, u):
    """Predicted states ``c + Tfull u``: ``(n, N+1, nx)`` (Tfull's leading dimension 1 or n)."""
    n1, K, nx, n_u = Tfull.shape
    return c + (Tfull.reshape(n1, K * nx, n_u) @ u[..., None]).reshape(u.shape[0], K, nx)


def inputs_of(u, action, nu: int):
    """All inputs ``(n, N, nu)``: the imposed first one (``action (n, nu)``, or None) and the free ones ``u (n, n_u)``."""
    if action is not None:
        u = namespace_of(u).cat([action, u], -1)
    return u.reshape(u.shape[0], -1, nu)


def slacks_of(sigma, bounded, N: int, nx: int):
    """Slacks per time step and state coordinate ``(n, N, nx)`` of ``sigma (n, N nb)`` (0 where a coordinate has none)."""
    n, nb = sigma.shape[0], len(bounded)
    if nb == nx:
        return sigma.reshape(n, N, nb)
    out = namespace_of(sigma).zeros((n, N, nx), sigma)
    if nb:
        out[:, :, list(bounded)] = sigma.reshape(n, N, nb)
    return out


def _constant_rows(T):
    """:meth:`MPCQP.constant_rows` of ``T (n, m2, n_u)``: ``(n, m2)`` bool."""
    return T.detach().abs().sum(-1) == 0


# ---- the rows G z <= h, written once for torch and numpy (the namespace is the arrays') ----------

def rows_rhs(hu, hl, ub, lb):
    """``h (n, m)``: ``[hu, hl, 0, ub, -lb]`` (0 on absent rows: their hu / hl are 0 placeholders) of
    ``hu``, ``hl (n, m2)``, ``ub``, ``lb (n_u,)``."""
    n, xp = hu.shape[0], namespace_of(hu)
    return xp.cat([hu, hl, xp.zeros_like(hu), xp.broadcast_to(ub, (n,) + tuple(ub.shape)),
                   -xp.broadcast_to(lb, (n,) + tuple(lb.shape))], -1)


def rows_times(T, u, sigma):
    """``G z (n, m)`` for ``z = [u (n, n_u), sigma (n, m2)]``, ``T (n or 1, m2, n_u)`` (absent rows included,
    as if they existed)."""
    Tu = (T @ u[..., None])[..., 0]
    return namespace_of(u).cat([Tu - sigma, -Tu - sigma, -sigma, u, -u], -1)


def rows_transpose_times(T, lam, m2: int, nu: int):
    """``G' lam`` as its u part ``(n, n_u)`` and sigma part ``(n, m2)``."""
    lup, llo, lnn, lbu, lbl = namespace_of(lam).split_cols(lam, (m2, m2, m2, nu, nu))
    gu = ((lup - llo)[:, None, :] @ T)[:, 0] + lbu - lbl
    gs = -lup - llo - lnn
    return gu, gs


def dense_form(H, T, rho: float):
    """``Hd (n, nz, nz)`` and ``Gd (n, m, nz)`` of ``z = [u, sigma]`` (every row, absent ones included;
    n is T's leading dimension).

    Both are filled in place (no block temporaries): the dense form is the largest allocation of
    the paths that take it, and :func:`torch_rlmpc.validation.dense_qp_bytes` counts exactly these two."""
    n, m2, nu, xp = T.shape[0], T.shape[1], H.shape[-1], namespace_of(H)
    Hd = xp.zeros((H.shape[0], nu + m2, nu + m2), H)
    xp.fill_diagonal(Hd[:, nu:, nu:], rho)
    Hd[:, :nu, :nu] = H
    Gd = xp.zeros((n, 3 * m2 + 2 * nu, nu + m2), H)
    for block in range(3):                                   # up, lo, nn: -sigma
        xp.fill_diagonal(Gd[:, block * m2:(block + 1) * m2, nu:], -1.0)
    xp.fill_diagonal(Gd[:, 3 * m2:3 * m2 + nu, :nu], 1.0)    # bu:  u
    xp.fill_diagonal(Gd[:, 3 * m2 + nu:, :nu], -1.0)         # bl: -u
    Gd[:, :m2, :nu] = T                                      # up:  T u
    Gd[:, m2:2 * m2, :nu] = -T                               # lo: -T u
    return Hd, Gd


# ---- the data checks before a solve, written once for torch and numpy ----------------------------

def data_finite(qp, trajectory: bool = False):
    """``(n,)`` bool: the QP's data (H, q, T, hu, hl, const; with ``trajectory`` also c, Tfull) are finite."""
    xp = namespace_of(qp.H)

    def flat(a):
        return xp.all_last(xp.isfinite(a).reshape(a.shape[0], -1))
    # the per-sample arrays (n, .) side by side, one test; those of the parameters (n1 = 1 or n) each
    rows = [qp.q, qp.hu, qp.hl, qp.const[:, None]]
    if trajectory:
        rows.append(qp.c.reshape(qp.c.shape[0], -1))
    ok = flat(qp.H) & flat(qp.T) & xp.all_last(xp.isfinite(xp.cat(rows, -1)))
    return ok & flat(qp.Tfull) if trajectory else ok


def s_psd_matrix(S):
    """``2 S_sym + S_PSD_TOL max(2, |2 S_sym|_max) I`` for ``S (n, nx, nx)``: S counts as positive
    semidefinite where this has a Cholesky factor."""
    xp = namespace_of(S)
    S2 = S + S.swapaxes(-1, -2)                                      # 2 S_sym
    scale = xp.clamp_min(xp.amax(abs(S2).reshape(S2.shape[0], -1)), 2.0)
    return S2 + (S_PSD_TOL * scale)[:, None, None] * xp.eye(S.shape[-1], S)


# ---- the condensed QP's data from the trajectory maps, written once for torch and numpy ---------

def condensed_costs(Tfull, c, S, fx, fu, V0, action, Qc, Rc, Rk, disc, offset: int):
    """``H (n1, n_u, n_u)``, ``q (n, n_u)``, ``const (n,)`` of the discounted quadratic cost of
    ``x = c + Tfull u`` (``Tfull (n1, N+1, nx, n_u)``, ``c (n, N+1, nx)``; ``n1`` is 1 or n), with
    ``S (n1, nx, nx)``, ``fx (n1, nx)``, ``fu (n1, nu)``, ``V0 (n1,)``, ``action (n, nu)`` or None,
    ``Rk (1, n_u, n_u)`` the inputs' cost ``kron(diag(2 gamma^i), R)`` (None without free inputs),
    ``disc = gamma^i (N+1,)``; torch tensors (differentiable) or numpy arrays alike. Also returns
    the first N steps ``(Ts, cs)`` for :func:`state_rows` (the same slices: torch's autograd graph,
    and so its gradients to the last bit, are those of the original single-function build)."""
    n1, N, nx, n_u = Tfull.shape[0], c.shape[1] - 1, c.shape[-1], Tfull.shape[-1]
    S_sym = 0.5 * (S + S.swapaxes(-1, -2))
    # 1/2 x' W x per step: W_i = 2 gamma^i Q (i < N), W_N = 2 gamma^N S; the sums over steps are
    # single batched matrix products over the stacked (N nx) rows (einsum chose slow paths here)
    # (the per-step weights broadcast as (N, 1) columns: indexing, no reshape call)
    Ts, cs = Tfull[:, :N], c[:, :N]
    X = Ts.reshape(n1, N * nx, n_u)
    XT = X.swapaxes(-1, -2)
    wd = (2.0 * disc[:N])[:, None]                                   # (N, 1)
    QT = (Qc @ Ts) * wd[..., None]                                   # (n1, N, nx, n_u): W_i T_i
    Qcs = cs @ Qc                                                    # (n, N, nx) (Q symmetric)
    TN, cN = Tfull[:, N], c[:, N]
    TNT = TN.swapaxes(-1, -2)
    ST = S_sym @ TN                                                  # (n1, nx, n_u)
    Sc = (S_sym @ cN[..., None])[..., 0]                             # (n, nx)
    H = XT @ QT.reshape(n1, N * nx, n_u) + (2.0 * disc[N]) * TNT @ ST
    if Rk is not None:
        H = H + Rk
    H = 0.5 * (H + H.swapaxes(-1, -2))
    g = disc[:N, None] * fx[:, None, :]                              # (n1, N, nx)
    q = ((XT @ (wd * Qcs + g).reshape(-1, N * nx, 1))[..., 0]
         + (2.0 * disc[N]) * (TNT @ Sc[..., None])[..., 0]
         + (disc[offset:N, None] * fu[:, None, :]).reshape(fu.shape[0], n_u))
    const = (disc[:N] * (Qcs * cs).sum(-1)).sum(-1) + disc[N] * (Sc * cN).sum(-1) + (g * cs).sum((-1, -2)) + V0
    if action is not None:
        const = const + ((action @ Rc) * action).sum(-1) + (fu * action).sum(-1)
    return H, q, const, Ts, cs


def state_rows(Ts, cs, x_up, x_lo, bidx, finite=None):
    """The bounded state rows ``x_{i,k}, i < N`` from the first N steps of the trajectory maps
    (``Ts (n1, N, nx, n_u)``, ``cs (n, N, nx)``): ``T (n1, N nb, n_u)``, ``hu``, ``hl (n, N nb)`` from
    the offset bounds ``x_up``, ``x_lo (n1, nb)``; ``finite = (fin_u, fin_l)`` ``(nb,)`` bools when
    some bound is infinite (its rows' right-hand sides become 0 placeholders), else None."""
    N, xp = cs.shape[1], namespace_of(cs)
    nb, n_u = len(bidx), Ts.shape[-1]
    c_rows = cs[:, :, bidx].reshape(cs.shape[0], N * nb)
    T_rows = Ts[:, :, bidx].reshape(Ts.shape[0], N * nb, n_u)
    hu = xp.tile(x_up, (1, N)) - c_rows
    hl = c_rows - xp.tile(x_lo, (1, N))
    if finite is not None:
        hu = xp.where(xp.tile(finite[0], (N,)), hu, 0.0)
        hl = xp.where(xp.tile(finite[1], (N,)), hl, 0.0)
    return T_rows, hu, hl

@dataclass
class QPConstants:
    """The problem's fixed data of one QP kind (V or Q) that :func:`condensed_data` reads, as arrays
    of one namespace (tensors for :func:`build_qp`, numpy for :mod:`torch_rlmpc.qp.small_qp`)."""

    N: int
    nx: int
    nu: int
    steps: int              # free input steps (N - 1 for Q, N for V)
    n_u: int
    offset: int             # 1 for Q (u_0 imposed), 0 for V
    slices: dict            # theta's parts (:attr:`LinearMPCProblem.param_slices`)
    disc: object            # (N+1,) gamma^i
    Qc: object              # (nx, nx)
    Rc: object              # (nu, nu)
    Rk: object              # (n_u, n_u) kron(diag(2 gamma^i), R) of the free inputs (unread when steps == 0)
    bidx: object            # (nb,) the bounded state coordinates (an index of the namespace)
    xu_f: object            # (nb,) finite upper state bounds (0 where infinite)
    xl_f: object            # (nb,)
    finite: tuple           # (fin_u, fin_l) (nb,) bools: the state bounds that are finite
    all_finite: bool
    w: object               # (m2,) the slacks' weights gamma^i w_k
    ub: object              # (n_u,) the free inputs' bounds
    lb: object


def condensed_data(theta, state, action, k: QPConstants, maps):
    """The condensed QP's arrays, written once for torch and numpy (the namespace is the arrays').

    Args:
        theta: ``(n1, p)``, n1 1 (shared by the batch) or n.
        state: ``(n, nx)``; action: ``(n, nu)`` imposed first inputs, or None for V(s).
        k: the QP kind's constants in the same namespace.
        maps: ``maps(A (n1, nx, nx), B (n1, nx, nu), b (n1, nx), state, action, k)`` -> the trajectory maps
            ``c (n, N+1, nx)``, ``Tfull (n1, N+1, nx, n_u)`` of ``x = c + Tfull u``: :func:`recursion_maps`
            (differentiable, :func:`build_qp`) or :func:`torch_rlmpc.qp.small_qp.power_maps` (the host path).
    Returns:
        ``H (n1, n_u, n_u)``, ``q (n, n_u)``, ``const (n,)``, ``T (n1, m2, n_u)``, ``hu``, ``hl (n, m2)``,
        ``c``, ``Tfull``.
    """
    nx, nu, sl = k.nx, k.nu, k.slices
    n1 = theta.shape[0]
    A = theta[:, sl["A"]].reshape(n1, nx, nx)
    Bm = theta[:, sl["B"]].reshape(n1, nx, nu)
    bvec = theta[:, sl["b"]]
    S = theta[:, sl["S"]].reshape(n1, nx, nx)
    f = theta[:, sl["f"]]
    fx, fu = f[:, :nx], f[:, nx:]
    c, Tfull = maps(A, Bm, bvec, state, action, k)
    H, q, const, Ts, cs = condensed_costs(Tfull, c, S, fx, fu, theta[:, sl["V0"]][:, 0], action, k.Qc, k.Rc,
                                          k.Rk[None] if k.steps else None, k.disc, k.offset)
    x_up = k.xu_f + theta[:, sl["x_ub"]][:, k.bidx]                  # (n1, nb)
    x_lo = k.xl_f + theta[:, sl["x_lb"]][:, k.bidx]
    T, hu, hl = state_rows(Ts, cs, x_up, x_lo, k.bidx, None if k.all_finite else k.finite)
    return H, q, const, T, hu, hl, c, Tfull


def recursion_maps(A: Tensor, Bm: Tensor, bvec: Tensor, state: Tensor, action: Optional[Tensor], k: QPConstants):
    """The trajectory maps by the dynamics' recursion ``x_{i+1} = A x_i + B u_i + b``, step by step in
    torch (differentiable; theta per sample, n1 = n): ``c (n, N+1, nx)``, ``Tfull (n, N+1, nx, n_u)``."""
    n, nx, nu, n_u, offset = state.shape[0], k.nx, k.nu, k.n_u, k.offset
    fixed = action is not None
    c_list, T_list = [state], [state.new_zeros(n, nx, n_u)]
    c_i, T_i = state, T_list[0]
    for i in range(k.N):
        c_next = (A @ c_i[..., None])[..., 0] + bvec
        T_next = A @ T_i
        if fixed and i == 0:
            c_next = c_next + (Bm @ action[..., None])[..., 0]
        else:
            j = i - offset
            T_next = T_next + F.pad(Bm, (j * nu, n_u - (j + 1) * nu))
        c_list.append(c_next)
        T_list.append(T_next)
        c_i, T_i = c_next, T_next
    return torch.stack(c_list, dim=1), torch.stack(T_list, dim=1)


def qp_constants(pb: LinearMPCProblem, fixed: bool, like) -> QPConstants:
    """:class:`QPConstants` of V(s) (``fixed`` False) or Q(s, a), in the namespace, float dtype and device
    of the array ``like`` (torch: the problem's cached field tensors)."""
    xp = namespace_of(like)
    N, nx, nu = pb.horizon, pb.nx, pb.nu
    steps = N - 1 if fixed else N
    offset = 1 if fixed else 0
    disc = xp.powers(pb.gamma, N + 1, like)                         # (N+1,)
    Rc = xp.field(pb, "input_cost", like)
    bidx = xp.index(pb.bounded, like)
    xl, xu = xp.field(pb, "x_lower", like)[bidx], xp.field(pb, "x_upper", like)[bidx]
    fin_u, fin_l = xp.isfinite(xu), xp.isfinite(xl)
    nb = len(bidx)
    w = (disc[:N].reshape(N, 1) * xp.field(pb, "slack_weight", like)[bidx].reshape(1, nb)).reshape(N * nb)
    return QPConstants(N=N, nx=nx, nu=nu, steps=steps, n_u=steps * nu, offset=offset, slices=dict(pb.param_slices),
                       disc=disc, Qc=xp.field(pb, "state_cost", like), Rc=Rc,
                       Rk=xp.kron_diag(2.0 * disc[offset:N], Rc) if steps else xp.zeros((0, 0), like), bidx=bidx,
                       xu_f=xp.where(fin_u, xu, 0.0), xl_f=xp.where(fin_l, xl, 0.0), finite=(fin_u, fin_l),
                       all_finite=bool(fin_u.all()) and bool(fin_l.all()), w=w,
                       ub=xp.tile(xp.field(pb, "u_upper", like), (steps,)),
                       lb=xp.tile(xp.field(pb, "u_lower", like), (steps,)))


def cached_constants(pb: LinearMPCProblem, fixed: bool, dtype, device) -> QPConstants:
    """:func:`qp_constants` as torch tensors of ``dtype`` on ``device``, made once per problem, QP kind,
    dtype and device and kept in the problem's cache (the data depend on nothing else; ordinary tensors
    even when first asked for under ``torch.inference_mode()`` or inside a ``torch.func`` transform, as
    :meth:`~torch_rlmpc.problem.LinearMPCProblem.tensor`'s). Nothing writes into them."""
    key = ("qp_constants", bool(fixed), dtype, str(device))
    k = pb._cache.get(key)
    if k is None:
        with torch.inference_mode(False), outside_transforms():
            k = pb._cache[key] = qp_constants(pb, bool(fixed), torch.empty(0, dtype=dtype, device=device))
    return k


def build_qp(theta: Tensor, state: Tensor, action: Optional[Tensor], problem: LinearMPCProblem) -> MPCQP:
    """Build the condensed QP for a batch of (theta, state[, action]) triples.

    Differentiable in ``theta``, ``state`` and ``action`` through plain torch operations
    (:func:`condensed_data` with :func:`recursion_maps`).

    Args:
        theta: ``(n, p)`` one parameter set per problem (expand a shared one with ``theta.expand(n, -1)``).
        state: ``(n, nx)`` initial states s.
        action: ``(n, nu)`` imposed first inputs a for Q(s, a), or None for V(s).
        problem: the fixed data.
    Returns:
        The structured QP (see :class:`MPCQP`).
    """
    pb = problem
    if theta.shape[-1] != pb.num_params:
        raise ValueError(f"theta must have last dimension p={pb.num_params}, got shape {tuple(theta.shape)}")
    fixed = action is not None
    k = cached_constants(pb, fixed, theta.dtype, theta.device)
    H, q, const, T_rows, hu, hl, c, Tfull = condensed_data(theta, state, action, k, recursion_maps)
    return MPCQP(H=H, q=q, w=k.w.reshape(1, -1).expand(state.shape[0], -1), rho=float(pb.slack_ridge), const=const,
                 T=T_rows, hu=hu, hl=hl, ub=k.ub, lb=k.lb, layout=pb.rows(fixed), c=c, Tfull=Tfull,
                 bounded=pb.bounded, nu_step=pb.nu, fixed_action=action)


def predict(theta: Tensor, x: Tensor, u: Tensor, problem: LinearMPCProblem) -> Tensor:
    """The MPC's model ``f_theta(x, u) = A x + B u + b``.

    Args:
        theta: ``(n, p)`` or ``(p,)``.
        x: ``(n, nx)``; u: ``(n, nu)``.
    Returns:
        ``(n, nx)``.
    """
    P = problem.unflatten(theta)
    A, Bm, b = P["A"], P["B"], P["b"]
    if theta.dim() == 1:
        return x @ A.T + u @ Bm.T + b
    return (A @ x.unsqueeze(-1)).squeeze(-1) + (Bm @ u.unsqueeze(-1)).squeeze(-1) + b
