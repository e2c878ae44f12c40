"""The parametric MPC of the paper as a condensed, batched QP; no solver code here.

The MPC (DESIGN.md section 1), for one state ``s`` and one parameter set ``theta``::

    min_{x,u,sigma}  V0 + sum_{i<N} gamma^i (||x_i||^2 + 0.5 ||u_i||^2 + f^T [x_i; u_i] + w^T sigma_i)
                     + gamma^N x_N^T S x_N
    s.t.  x_0 = s,  x_{i+1} = A x_i + B u_i + b,
          x_low + x_lb - sigma_i <= x_i <= x_up + x_ub + sigma_i,  sigma_i >= 0,   -1 <= u_i <= 1   (i < N)

The states are eliminated (condensed form): ``x_i = c_i + T_i u`` with ``c_i`` and ``T_i`` computed
from (A, B, b, s), so the QP variables are ``z = [u_free, sigma]`` with ``sigma`` ordered
``sigma_{0,0}, sigma_{0,1}, sigma_{1,0}, ...``. For Q(s, a) the first input is fixed, ``u_0 = a``: it
is substituted into the data, so its (now redundant) bounds disappear, which avoids the division by
zero qpth hits when a bound row is pinned by an equality.

The condensed data are not affine in theta (powers of A appear), which is fine: gradients are taken
by autograd through this builder (per-sample parameter copies), not through a constant Jacobian.

The slack block has no quadratic cost in the paper; a ridge ``slack_ridge / 2 ||sigma||^2`` makes the
Hessian positive definite (qpth refuses a singular one). Its effect on values is of order the ridge.
All returned values include the ridge term, so values, duals and gradients are mutually consistent.

Parameter layout of the flat vector theta (p = 20), in this order:
``V0 (1), f (3), S (2,2) row-major (4), A (2,2) row-major (4), B (2,1) (2), b (2), x_lb (2), x_ub (2)``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional, Tuple

import torch
from torch import Tensor

# name -> shape, in the order of the flat parameter vector
PARAM_SHAPES: Dict[str, Tuple[int, ...]] = {
    "V0": (1,),
    "f": (3,),
    "S": (2, 2),
    "A": (2, 2),
    "B": (2, 1),
    "b": (2,),
    "x_lb": (2,),
    "x_ub": (2,),
}
NX, NU = 2, 1


def _sizes() -> Dict[str, Tuple[int, int]]:
    out, start = {}, 0
    for name, shape in PARAM_SHAPES.items():
        size = 1
        for d in shape:
            size *= d
        out[name] = (start, start + size)
        start += size
    return out


PARAM_SLICES: Dict[str, Tuple[int, int]] = _sizes()
NUM_PARAMS: int = max(stop for _, stop in PARAM_SLICES.values())
MODEL_PARAMS = ("A", "B", "b")


def param_index(name: str) -> slice:
    """Slice of the flat parameter vector that holds parameter ``name``."""
    start, stop = PARAM_SLICES[name]
    return slice(start, stop)


def flatten_params(params: Dict[str, Tensor]) -> Tensor:
    """Concatenate named parameters into theta.

    Args:
        params: name -> tensor of shape ``(*batch, *PARAM_SHAPES[name])``.
    Returns:
        theta of shape ``(*batch, p)``.
    """
    parts = []
    for name, shape in PARAM_SHAPES.items():
        t = params[name]
        batch = t.shape[: t.dim() - len(shape)]
        parts.append(t.reshape(*batch, -1))
    return torch.cat(parts, dim=-1)


def unflatten_params(theta: Tensor) -> Dict[str, Tensor]:
    """Split theta ``(*batch, p)`` into named views ``(*batch, *shape)``."""
    if theta.shape[-1] != NUM_PARAMS:
        raise ValueError(f"theta must have last dimension p={NUM_PARAMS}, got shape {tuple(theta.shape)}")
    batch = theta.shape[:-1]
    return {
        name: theta[..., PARAM_SLICES[name][0]: PARAM_SLICES[name][1]].reshape(*batch, *shape)
        for name, shape in PARAM_SHAPES.items()
    }


@dataclass
class MPCConfig:
    """Fixed (non-learned) settings of the MPC; defaults are the paper's."""

    horizon: int = 10
    """N, the prediction horizon."""
    gamma: float = 0.9
    """Discount factor of the MPC cost."""
    slack_weight: Tuple[float, float] = (100.0, 100.0)
    """w, the linear weight of the slacks (and of the violation term of the stage cost)."""
    x_lower: Tuple[float, float] = (0.0, -1.0)
    """Nominal lower state bound, before the learned offset x_lb."""
    x_upper: Tuple[float, float] = (1.0, 1.0)
    """Nominal upper state bound, before the learned offset x_ub."""
    u_bound: float = 1.0
    """Hard input bound: -u_bound <= u_i <= u_bound."""
    slack_ridge: float = 1e-6
    """Ridge on the slack block of the Hessian (needed for a positive definite QP)."""

    def __post_init__(self):
        if int(self.horizon) != self.horizon or self.horizon < 1:
            raise ValueError(f"horizon must be a positive integer, got {self.horizon!r}")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma must lie in (0, 1], got {self.gamma!r}")
        if len(self.slack_weight) != NX or min(self.slack_weight) < 0:
            raise ValueError(f"slack_weight must be {NX} non-negative numbers, got {self.slack_weight!r}")
        if not self.u_bound > 0:
            raise ValueError(f"u_bound must be > 0, got {self.u_bound!r}")
        if not self.slack_ridge > 0:
            raise ValueError(f"slack_ridge must be > 0 (the QP needs a positive definite Hessian), got {self.slack_ridge!r}")


@dataclass
class MPCQP:
    """The condensed QP of a batch of n problems, in structured form.

    Variables ``z = [u (n, nu), sigma (n, m2)]`` with ``m2 = 2 N``. Objective::

        1/2 u^T H u + q^T u + w^T sigma + rho/2 ||sigma||^2 + const

    Constraint groups (rows of the dense G, in this order; ``lam`` follows it):
    ``up: T u - sigma <= hu``, ``lo: -T u - sigma <= hl``, ``nn: -sigma <= 0``,
    ``bu: u <= ub``, ``bl: -u <= ub``.
    """

    H: Tensor          # (n, nu, nu)
    q: Tensor          # (n, nu)
    w: Tensor          # (n, m2)
    rho: float
    const: Tensor      # (n,)
    T: Tensor          # (n, m2, nu): state rows x_{i,k} for i < N as functions of u
    hu: Tensor         # (n, m2)
    hl: Tensor         # (n, m2)
    u_bound: float
    c: Tensor          # (n, N+1, 2): state offsets, x = c + Tfull u
    Tfull: Tensor      # (n, N+1, 2, nu)
    fixed_action: Optional[Tensor] = None  # (n, 1) when u_0 is imposed (Q), else None

    @property
    def n(self) -> int:
        return self.H.shape[0]

    @property
    def nu(self) -> int:
        return self.H.shape[-1]

    @property
    def m2(self) -> int:
        return self.w.shape[-1]

    @property
    def nz(self) -> int:
        return self.nu + self.m2

    @property
    def m(self) -> int:
        return 3 * self.m2 + 2 * self.nu

    def h(self) -> Tensor:
        """Right-hand side of all rows, ``(n, m)``."""
        n = self.n
        zeros = self.hu.new_zeros(n, self.m2)
        ones = self.hu.new_full((n, 2 * self.nu), self.u_bound)
        return torch.cat([self.hu, self.hl, zeros, ones], dim=-1)

    def G_times(self, u: Tensor, sigma: Tensor) -> Tensor:
        """``G z`` for ``z = [u, sigma]``: ``(n, m)``."""
        Tu = (self.T @ u.unsqueeze(-1)).squeeze(-1)
        return torch.cat([Tu - sigma, -Tu - sigma, -sigma, u, -u], dim=-1)

    def GT_times(self, lam: Tensor) -> Tuple[Tensor, Tensor]:
        """``G^T lam`` split into its u part ``(n, nu)`` and sigma part ``(n, m2)``."""
        m2, nu = self.m2, self.nu
        lup, llo, lnn = lam[:, :m2], lam[:, m2: 2 * m2], lam[:, 2 * m2: 3 * m2]
        lbu, lbl = lam[:, 3 * m2: 3 * m2 + nu], lam[:, 3 * m2 + nu:]
        gu = ((lup - llo).unsqueeze(-2) @ self.T).squeeze(-2) + lbu - lbl
        gs = -lup - llo - lnn
        return gu, gs

    def objective(self, u: Tensor, sigma: Tensor) -> Tensor:
        """The QP objective (ridge included) at ``(u, sigma)``: ``(n,)``."""
        quad = 0.5 * (u.unsqueeze(-2) @ self.H @ u.unsqueeze(-1)).view(-1)
        return (quad + (self.q * u).sum(-1) + (self.w * sigma).sum(-1)
                + 0.5 * self.rho * (sigma * sigma).sum(-1) + self.const)

    def lagrangian(self, u: Tensor, sigma: Tensor, lam: Tensor) -> Tensor:
        """``L = objective + lam^T (G z - h)``: ``(n,)``. Its theta-gradient at a KKT point is dV/dtheta."""
        return self.objective(u, sigma) + (lam * (self.G_times(u, sigma) - self.h())).sum(-1)

    def constant_rows(self) -> Tensor:
        """``(n, m2)`` bool: state rows that do not depend on the free inputs (x_0 = s, and x_1 for Q)."""
        return self.T.detach().abs().sum(-1) == 0

    def select(self, idx: Tensor) -> "MPCQP":
        """The sub-batch ``idx`` (an index or boolean tensor over the n problems) as a new MPCQP."""
        fa = None if self.fixed_action is None else self.fixed_action[idx]
        return MPCQP(H=self.H[idx], q=self.q[idx], w=self.w[idx], rho=self.rho, const=self.const[idx],
                     T=self.T[idx], hu=self.hu[idx], hl=self.hl[idx], u_bound=self.u_bound, c=self.c[idx],
                     Tfull=self.Tfull[idx], fixed_action=fa)

    def split(self, z: Tensor) -> Tuple[Tensor, Tensor]:
        """``z (n, nz)`` -> ``(u (n, nu), sigma (n, m2))``."""
        return z[:, : self.nu], z[:, self.nu:]

    def dense(self) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
        """The same QP as dense tensors for generic solvers: ``min 1/2 z^T Hd z + qd^T z s.t. Gd z <= hd``.

        Returns ``Hd (n, nz, nz)``, ``qd (n, nz)``, ``Gd (n, m, nz)``, ``hd (n, m)`` (the constant is
        left out; add ``const``).
        """
        n, nu, m2 = self.n, self.nu, self.m2
        dt, dev = self.H.dtype, self.H.device
        Hd = torch.zeros(n, nu + m2, nu + m2, dtype=dt, device=dev)
        Hd[:, :nu, :nu] = self.H
        Hd[:, nu:, nu:] = self.rho * torch.eye(m2, dtype=dt, device=dev)
        qd = torch.cat([self.q, self.w], dim=-1)
        I_s = torch.eye(m2, dtype=dt, device=dev).expand(n, m2, m2)
        I_u = torch.eye(nu, dtype=dt, device=dev).expand(n, nu, nu)
        Z_su = torch.zeros(n, m2, nu, dtype=dt, device=dev)
        Z_us = torch.zeros(n, nu, m2, dtype=dt, device=dev)
        Gd = torch.cat([
            torch.cat([self.T, -I_s], -1),
            torch.cat([-self.T, -I_s], -1),
            torch.cat([Z_su, -I_s], -1),
            torch.cat([I_u, Z_us], -1),
            torch.cat([-I_u, Z_us], -1),
        ], dim=1)
        return Hd, qd, Gd, self.h()

    def trajectory(self, u: Tensor) -> Tensor:
        """Predicted states ``x_0..x_N`` for free inputs ``u (n, nu)``: ``(n, N+1, 2)``."""
        return self.c + torch.einsum("nikj,nj->nik", self.Tfull, u)

    def inputs(self, u: Tensor) -> Tensor:
        """All inputs ``u_0..u_{N-1}`` (the imposed u_0 included): ``(n, N, 1)``."""
        if self.fixed_action is not None:
            u = torch.cat([self.fixed_action, u], dim=-1)
        return u.unsqueeze(-1)


def build_qp(theta: Tensor, state: Tensor, action: Optional[Tensor], cfg: MPCConfig) -> MPCQP:
    """Build the condensed QP for a batch of (theta, state[, action]) triples.

    Differentiable in ``theta``, ``state`` and ``action`` through plain torch operations.

    Args:
        theta: ``(n, p)`` one parameter set per problem (expand a shared one with ``theta.expand(n, -1)``).
        state: ``(n, 2)`` initial states s.
        action: ``(n, 1)`` imposed first inputs a for Q(s, a), or None for V(s).
        cfg: the fixed settings.
    Returns:
        The structured QP (see :class:`MPCQP`).
    """
    n = state.shape[0]
    N, gamma = int(cfg.horizon), float(cfg.gamma)
    dt, dev = theta.dtype, theta.device
    P = unflatten_params(theta)
    A, Bm, bvec, S = P["A"], P["B"], P["b"], P["S"]
    f = P["f"]
    fx, fu = f[:, :NX], f[:, NX:]
    fixed = action is not None
    nu = N - 1 if fixed else N
    offset = 1 if fixed else 0

    eye_nu = torch.eye(nu, dtype=dt, device=dev)
    c_list = [state]
    T_list = [state.new_zeros(n, NX, nu)]
    c_i, T_i = state, T_list[0]
    for i in range(N):
        c_next = torch.einsum("nij,nj->ni", A, c_i) + bvec
        T_next = torch.einsum("nij,njk->nik", A, T_i)
        if fixed and i == 0:
            c_next = c_next + Bm[:, :, 0] * action
        else:
            T_next = T_next + Bm * eye_nu[i - offset].view(1, 1, nu)
        c_list.append(c_next)
        T_list.append(T_next)
        c_i, T_i = c_next, T_next
    c = torch.stack(c_list, dim=1)          # (n, N+1, 2)
    Tfull = torch.stack(T_list, dim=1)       # (n, N+1, 2, nu)

    disc = gamma ** torch.arange(N + 1, dtype=dt, device=dev)       # (N+1,)
    S_sym = 0.5 * (S + S.transpose(-1, -2))
    eye_x = torch.eye(NX, dtype=dt, device=dev)
    W = torch.cat([
        (2.0 * disc[:N]).view(1, N, 1, 1) * eye_x.expand(n, N, NX, NX),
        (2.0 * disc[N]) * S_sym.unsqueeze(1),
    ], dim=1)                                                        # (n, N+1, 2, 2): 1/2 x^T W x
    g = torch.cat([disc[:N].view(1, N, 1) * fx.unsqueeze(1), fx.new_zeros(n, 1, NX)], dim=1)  # (n, N+1, 2)

    WT = torch.einsum("nikl,nilj->nikj", W, Tfull)
    Wc = torch.einsum("nikl,nil->nik", W, c)
    u_disc = disc[offset:N]                                          # (nu,)
    H = torch.einsum("nika,nikb->nab", Tfull, WT) + torch.diag(u_disc).unsqueeze(0)
    H = 0.5 * (H + H.transpose(-1, -2))
    q = torch.einsum("nika,nik->na", Tfull, Wc + g) + u_disc.unsqueeze(0) * fu
    const = (0.5 * (c * Wc).sum((-1, -2)) + (g * c).sum((-1, -2)) + P["V0"][:, 0])
    if fixed:
        a = action[:, 0]
        const = const + 0.5 * a * a + fu[:, 0] * a

    wvec = torch.tensor(cfg.slack_weight, dtype=dt, device=dev)
    w = (disc[:N].view(N, 1) * wvec.view(1, NX)).reshape(1, 2 * N).expand(n, 2 * N)
    x_up = torch.tensor(cfg.x_upper, dtype=dt, device=dev) + P["x_ub"]   # (n, 2)
    x_lo = torch.tensor(cfg.x_lower, dtype=dt, device=dev) + P["x_lb"]
    c_rows = c[:, :N].reshape(n, 2 * N)
    T_rows = Tfull[:, :N].reshape(n, 2 * N, nu)
    hu = x_up.repeat(1, N) - c_rows
    hl = c_rows - x_lo.repeat(1, N)
    return MPCQP(H=H, q=q, w=w, rho=float(cfg.slack_ridge), const=const, T=T_rows, hu=hu, hl=hl,
                 u_bound=float(cfg.u_bound), c=c, Tfull=Tfull, fixed_action=action if fixed else None)


def predict(theta: Tensor, x: Tensor, u: Tensor) -> Tensor:
    """The MPC's model ``f_theta(x, u) = A x + B u + b``.

    Args:
        theta: ``(n, p)`` or ``(p,)``.
        x: ``(n, 2)``; u: ``(n, 1)``.
    Returns:
        ``(n, 2)``.
    """
    P = unflatten_params(theta)
    A, Bm, b = P["A"], P["B"], P["b"]
    if theta.dim() == 1:
        return x @ A.T + u @ Bm.T + b
    return torch.einsum("nij,nj->ni", A, x) + torch.einsum("nij,nj->ni", Bm, u) + b
