"""The nonlinear program on its uncondensed variables: cost, defects, costates and the Lagrangian.

For one state ``s`` (sums over ``i < N``; ``w_i = gamma^i w`` on the slacks)::

    min_{x,u,sigma}  V0 + sum_i gamma^i (x_i' Q x_i + u_i' R u_i + f' [x_i; u_i]) + gamma^N x_N' S x_N
                     + sum_i w_i' sigma_i + rho/2 ||sigma||^2
    s.t.  x_0 = s,  x_{i+1} = model(x_i, u_i),
          x_lower + x_lb - sigma_i <= x_i <= x_upper + x_ub + sigma_i,  sigma_i >= 0,  u_lower <= u_i <= u_upper

(with ``u_0 = a`` imposed for Q(s, a)): the linear MPC's problem with any model. Its Lagrangian::

    L = J + lam' g(x, sigma) + sum_i nu_{i+1}' (model(x_i, u_i) - x_{i+1}) + nu_0' (s - x_0)

with ``lam`` the QP's duals of the state rows ``g <= 0`` and ``nu`` the costates of the dynamics
(:func:`costates`: stationarity in ``x``). At a KKT point its gradient in ``(theta, s, a)`` with the
primal-dual point held fixed is ``dV/d(theta, s, a)`` (:func:`lagrangian`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional, Tuple

import torch
from torch import Tensor

from torch_rlmpc.problem import LinearMPCProblem
from torch_rlmpc.sqp.layout import ThetaLayout
from torch_rlmpc.qp.condensed import QPConstants, cached_constants
from torch_rlmpc.qp.residuals import kkt_residual
from torch_rlmpc.qp.xp import namespace_of
from torch_rlmpc.sqp.tvqp import offset_bounds


@dataclass
class Iterate:
    """A primal point of the nonlinear program.

    Attributes:
        X: ``(n, N+1, nx)`` states (``X[:, 0]`` is the state s).
        U: ``(n, N, nu)`` inputs (``U[:, 0]`` is the imposed action for Q(s, a)).
        sigma: ``(n, N nb)`` slacks, time-major (the QP's order).
    """

    X: Tensor
    U: Tensor
    sigma: Tensor

    def step(self, other: "Iterate", alpha: Tensor) -> "Iterate":
        """``self + alpha (other - self)`` per sample, ``alpha (n,)``."""
        a = alpha[:, None, None]
        return Iterate(X=self.X + a * (other.X - self.X), U=self.U + a * (other.U - self.U),
                       sigma=self.sigma + alpha[:, None] * (other.sigma - self.sigma))

    def where(self, keep: Tensor, other: "Iterate") -> "Iterate":
        """``self`` where ``keep (n,)``, else ``other``."""
        k3, k2, where = keep[:, None, None], keep[:, None], namespace_of(keep).where
        return Iterate(X=where(k3, self.X, other.X), U=where(k3, self.U, other.U),
                       sigma=where(k2, self.sigma, other.sigma))

    def take(self, idx: Tensor) -> "Iterate":
        """The samples ``idx (k,)`` (int64) of the batch."""
        return Iterate(X=self.X[idx], U=self.U[idx], sigma=self.sigma[idx])

    def put(self, idx: Tensor, part: "Iterate") -> "Iterate":
        """A copy with the samples ``idx (k,)`` replaced by ``part`` (a batch of k)."""
        copy = namespace_of(self.X).copy
        X, U, sigma = copy(self.X), copy(self.U), copy(self.sigma)
        X[idx], U[idx], sigma[idx] = part.X, part.U, part.sigma
        return Iterate(X=X, U=U, sigma=sigma)

    def map(self, f) -> "Iterate":
        """The iterate with ``f`` applied to each of its arrays (e.g. into another array namespace)."""
        return Iterate(X=f(self.X), U=f(self.U), sigma=f(self.sigma))

    def free_inputs(self, fixed: bool) -> Tensor:
        """The QP's free inputs ``(n, n_u)`` (without u_0 for Q(s, a))."""
        U = self.U[:, 1:] if fixed else self.U
        return U.reshape(U.shape[0], -1)


def bounded_states(problem: LinearMPCProblem, X: Tensor, k: Optional[QPConstants] = None) -> Tensor:
    """The bounded coordinates of ``x_0 .. x_{N-1}``, time-major: ``(n, N nb)`` (``k``: the problem's
    constants of V(s) in X's namespace, dtype and device; for tensors looked up if None)."""
    N = problem.horizon
    bidx = _v_constants(problem, k, X).bidx
    return X[:, :N][:, :, bidx].reshape(X.shape[0], -1)


def rows(problem: LinearMPCProblem, cost: Dict[str, Tensor], X: Tensor, sigma: Tensor,
         k: Optional[QPConstants] = None) -> Tuple[Tensor, Tensor]:
    """The state rows ``g <= 0``: ``up = x - sigma - x_up``, ``lo = x_lo - x - sigma``, each ``(n, N nb)``
    (0 on the rows of infinite bounds); tensors or numpy arrays alike (``k`` as :func:`bounded_states`')."""
    N, xp = problem.horizon, namespace_of(X)
    k = _v_constants(problem, k, X)
    x_up, x_lo, finite = offset_bounds(problem, cost["x_lb"], cost["x_ub"], k)
    xb = bounded_states(problem, X, k)
    up = xb - sigma - xp.tile(x_up, (1, N))
    lo = xp.tile(x_lo, (1, N)) - xb - sigma
    if finite is not None:
        up = xp.where(xp.tile(finite[0], (N,)), up, 0.0)
        lo = xp.where(xp.tile(finite[1], (N,)), lo, 0.0)
    return up, lo


def slack_floor(problem: LinearMPCProblem, cost: Dict[str, Tensor], X: Tensor,
                k: Optional[QPConstants] = None) -> Tensor:
    """The smallest feasible slacks of the states ``X``: ``max(0, x - x_up, x_lo - x)`` ``(n, N nb)``
    (``k`` as :func:`bounded_states`')."""
    xp = namespace_of(X)
    zero = xp.zeros((X.shape[0], problem.horizon * problem.nb), X)
    up, lo = rows(problem, cost, X, zero, k)
    return xp.clamp_min(xp.maximum(up, lo), 0.0)


def _v_constants(problem: LinearMPCProblem, k: Optional[QPConstants], like: Tensor) -> QPConstants:
    """``k``, or where None the problem's :func:`~torch_rlmpc.qp.condensed.cached_constants` of V(s) in
    ``like``'s dtype and device (the constants of the NLP's cost terms)."""
    return cached_constants(problem, False, like.dtype, like.device) if k is None else k


def cost(problem: LinearMPCProblem, cp: Dict[str, Tensor], it: Iterate, k: Optional[QPConstants] = None) -> Tensor:
    """The objective J at the iterate: ``(n,)`` (``cp``: :meth:`ThetaLayout.cost`; ``k``: the problem's
    :func:`~torch_rlmpc.qp.condensed.cached_constants` of V(s) in X's dtype and device, looked up if None)."""
    pb, X, U, sigma = problem, it.X, it.U, it.sigma
    N = pb.horizon
    k = _v_constants(pb, k, X)
    disc, w, Q, R = k.disc, k.w, k.Qc, k.Rc
    Xs = X[:, :N]
    stage = ((Xs @ Q) * Xs).sum(-1) + ((U @ R) * U).sum(-1) + (Xs * cp["fx"][:, None]).sum(-1) \
        + (U * cp["fu"][:, None]).sum(-1)
    xN = X[:, N]
    terminal = disc[N] * ((xN[:, None] @ cp["S_sym"])[:, 0] * xN).sum(-1)
    slack = (sigma * w).sum(-1) + 0.5 * pb.slack_ridge * (sigma * sigma).sum(-1)
    return cp["V0"] + (stage * disc[:N]).sum(-1) + terminal + slack


def state_gradient(problem: LinearMPCProblem, cp: Dict[str, Tensor], X: Tensor,
                   k: Optional[QPConstants] = None) -> Tensor:
    """``dJ/dX (n, N+1, nx)`` at the states ``X (n, N+1, nx)`` (J's state terms only; ``k`` as :func:`cost`'s)."""
    N = problem.horizon
    k = _v_constants(problem, k, X)
    disc, Q = k.disc, k.Qc
    gx = disc[:N, None] * (2.0 * X[:, :N] @ Q + cp["fx"][:, None])
    gN = 2.0 * disc[N] * (cp["S_sym"] @ X[:, N][..., None])[..., 0]
    return namespace_of(X).cat([gx, gN[:, None]], 1)


def cost_gradient(problem: LinearMPCProblem, cp: Dict[str, Tensor], it: Iterate,
                  k: Optional[QPConstants] = None) -> Tuple[Tensor, Tensor, Tensor]:
    """``dJ/dX (n, N+1, nx)``, ``dJ/dU (n, N, nu)``, ``dJ/dsigma (n, N nb)`` at the iterate
    (``k`` as :func:`cost`'s)."""
    pb, U = problem, it.U
    N = pb.horizon
    k = _v_constants(pb, k, U)
    gU = k.disc[:N, None] * (2.0 * U @ k.Rc + cp["fu"][:, None])
    return state_gradient(pb, cp, it.X, k), gU, k.w + pb.slack_ridge * it.sigma


def row_duals(problem: LinearMPCProblem, lam: Tensor) -> Tuple[Tensor, Tensor]:
    """The state rows' duals ``(lam_up, lam_lo)`` ``(n, N nb)`` from the QP's duals ``(n, m)``."""
    m2 = problem.rows(False).m2                        # (the row layout is cached: one lookup)
    return lam[:, :m2], lam[:, m2:2 * m2]


def costates(problem: LinearMPCProblem, A: Tensor, gX: Tensor, lam: Tensor, k: Optional[QPConstants] = None) -> Tensor:
    """The costates ``nu (n, N+1, nx)`` of the dynamics from stationarity in x:
    ``nu_N = dJ/dx_N``, ``nu_i = dJ/dx_i + dg/dx_i' lam + A_i' nu_{i+1}``.

    Args:
        A: ``(n, N, nx, nx)`` the model's ``df/dx`` along the trajectory; gX: ``(n, N+1, nx)`` ``dJ/dX``;
        lam: ``(n, m)`` the QP's duals; k: as :func:`cost`'s (in gX's dtype and device).
    """
    pb, xp = problem, namespace_of(gX)
    bidx = _v_constants(pb, k, gX).bidx
    n, N, nb = gX.shape[0], pb.horizon, len(bidx)
    g = xp.copy(gX)
    if nb:
        lu, ll = row_duals(pb, lam)
        g[:, :N, bidx] += (lu - ll).reshape(n, N, nb)
    gs, ATs = xp.unbind(g[..., None], 1), xp.unbind(A.swapaxes(-1, -2), 1)   # (n, nx, 1), (n, nx, nx) per step
    nus = list(gs)                                 # nus[N] = gs[N]; the rest overwritten below
    for i in range(N - 1, -1, -1):
        nus[i] = gs[i] + xp.bmm(ATs[i], nus[i + 1])
    return xp.stack(nus, 1)[..., 0]


def nlp_residual(qp, point: Iterate, lam, gaps, fixed: bool):
    """The nonlinear KKT residual ``(n,)``: the maximum of the QP's scaled KKT residual at the iterate
    with the QP's duals ``lam (n, m)`` (:func:`~torch_rlmpc.qp.residuals.kkt_residual`) and of the defects
    ``max |model(x_i, u_i) - x_{i+1}| / (1 + max |x|)`` (``gaps (n, N, nx)``: the defects' absolute values;
    ``fixed``: the QP imposes u_0, Q(s, a)). Tensors and an :class:`~torch_rlmpc.qp.condensed.MPCQP`, or
    numpy arrays and the small path's QP alike (:mod:`torch_rlmpc.qp.xp`)."""
    xp = namespace_of(lam)
    kkt = kkt_residual(qp, point.free_inputs(fixed), point.sigma, lam)
    n = gaps.shape[0]
    d = xp.amax(gaps.reshape(n, -1)) / (1.0 + xp.amax(abs(point.X).reshape(n, -1)))     # >= 0, or NaN
    return xp.maximum(kkt, xp.where(d == d, d, float("inf")))


def lagrangian(layout: ThetaLayout, theta: Tensor, state: Tensor, action: Optional[Tensor], it: Iterate,
               lam: Tensor, nu: Tensor) -> Tensor:
    """The Lagrangian ``(n,)`` at the (detached) primal-dual point ``(it, lam, nu)`` as a function of
    ``theta (n, p)``, ``state (n, nx)`` and ``action (n, nu)`` (or None): its gradient there is the
    envelope sensitivity ``dV/d(theta, s, a)`` (J_Q)."""
    pb, model = layout.problem, layout.model
    X, U, sigma = it.X.detach(), it.U.detach(), it.sigma.detach()
    lam, nu = lam.detach(), nu.detach()
    if action is not None:
        U = torch.cat([action.unsqueeze(1), U[:, 1:]], dim=1)
    cp = layout.cost(theta)
    point = Iterate(X=X, U=U, sigma=sigma)
    L = cost(pb, cp, point)
    if pb.nb:
        up, lo = rows(pb, cp, X, sigma)
        lu, ll = row_duals(pb, lam)
        L = L + (lu * up).sum(-1) + (ll * lo).sum(-1)
    f = model(layout.model_params(theta), X[:, :-1], U)
    L = L + (nu[:, 1:] * (f - X[:, 1:])).sum((-1, -2)) + (nu[:, 0] * (state - X[:, 0])).sum(-1)
    return L
