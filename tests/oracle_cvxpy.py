"""An independent oracle for the general linear MPC: the problem in its natural unconsensed form in cvxpy.

This module does not import torch_rlmpc (nor torch): it takes plain numpy inputs. The MPC, for one
state ``s`` (i < N sums, gamma^i discount)::

    min  V0 + sum_{i<N} gamma^i (x_i' Q x_i + u_i' R u_i + f' [x_i; u_i] + w_b' sigma_i)
            + gamma^N x_N' S_sym x_N + (slack_ridge / 2) sum_i ||sigma_i||^2
    s.t. x_0 = s,  x_{i+1} = A x_i + B u_i + b,
         x_lower + x_lb - sigma_i <= x_i <= x_upper + x_ub + sigma_i,  sigma_i >= 0   (i < N, finite rows only)
         u_lower <= u_i <= u_upper                                                     (i < N, finite rows only)
         u_0 = a  (for Q(s, a))

with ``S_sym = (S + S') / 2``. There is one slack per stage and per *bounded* state coordinate (a
coordinate with at least one finite bound; ``nb`` of them), shared by its lower and upper rows. The
variables are ``x (N+1, nx)``, ``u (N, nu)``, ``sigma (N, nb)``.

Solved by Clarabel at tight tolerances. By default the interior-point solution is then *polished*:
the active set is read off Clarabel's primal-dual point, the equality-constrained KKT system of the
unconsensed QP on that set is solved with numpy, and the polished point is kept only if it passes a
strict KKT check (primal feasibility, dual signs, stationarity) and its cost is no worse than
Clarabel's; otherwise Clarabel's point is returned. The polished values are exact to rounding
(~1e-13 relative), which makes central finite differences of the oracle's values usable.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Optional

import cvxpy as cp
import numpy as np

PARAM_ORDER = ("V0", "f", "S", "A", "B", "b", "x_lb", "x_ub")

CLARABEL_OPTS = dict(tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12, tol_ktratio=1e-10,
                     max_iter=400)


@dataclass
class MPCSpec:
    """The fixed (non-learned) numbers of a general MPC problem, as numpy arrays."""

    nx: int
    nu: int
    horizon: int
    gamma: float
    state_cost: np.ndarray      # Q (nx, nx), PSD
    input_cost: np.ndarray      # R (nu, nu), PD
    x_lower: np.ndarray         # (nx,), -inf allowed
    x_upper: np.ndarray         # (nx,), +inf allowed
    slack_weight: np.ndarray    # w (nx,)
    u_lower: np.ndarray         # (nu,), -inf allowed
    u_upper: np.ndarray         # (nu,), +inf allowed
    slack_ridge: float = 1e-6

    def __post_init__(self):
        f = lambda v, n: np.asarray(v, dtype=np.float64).reshape(n)  # noqa: E731
        self.state_cost = np.asarray(self.state_cost, dtype=np.float64).reshape(self.nx, self.nx)
        self.input_cost = np.asarray(self.input_cost, dtype=np.float64).reshape(self.nu, self.nu)
        self.x_lower, self.x_upper = f(self.x_lower, self.nx), f(self.x_upper, self.nx)
        self.slack_weight = f(self.slack_weight, self.nx)
        self.u_lower, self.u_upper = f(self.u_lower, self.nu), f(self.u_upper, self.nu)

    @property
    def bounded(self) -> np.ndarray:
        """(nx,) bool: coordinates with at least one finite state bound (they get a slack)."""
        return np.isfinite(self.x_lower) | np.isfinite(self.x_upper)

    def kwargs(self) -> Dict:
        """Keyword arguments of ``LinearMPCProblem`` (plain numpy arrays / floats)."""
        return dict(nx=self.nx, nu=self.nu, horizon=self.horizon, gamma=self.gamma,
                    state_cost=self.state_cost, input_cost=self.input_cost, x_lower=self.x_lower,
                    x_upper=self.x_upper, slack_weight=self.slack_weight, u_lower=self.u_lower,
                    u_upper=self.u_upper, slack_ridge=self.slack_ridge)

    def param_shapes(self) -> Dict[str, tuple]:
        nx, nu = self.nx, self.nu
        return {"V0": (1,), "f": (nx + nu,), "S": (nx, nx), "A": (nx, nx), "B": (nx, nu), "b": (nx,),
                "x_lb": (nx,), "x_ub": (nx,)}

    def flatten(self, params: Dict[str, np.ndarray]) -> np.ndarray:
        return np.concatenate([np.asarray(params[k], dtype=np.float64).reshape(-1) for k in PARAM_ORDER])

    def unflatten(self, theta: np.ndarray) -> Dict[str, np.ndarray]:
        out, start = {}, 0
        for k, shape in self.param_shapes().items():
            size = int(np.prod(shape))
            out[k] = np.array(theta[start: start + size], dtype=np.float64).reshape(shape)
            start += size
        assert start == theta.shape[-1], (start, theta.shape)
        return out


@dataclass
class OracleSolution:
    value: float
    u: np.ndarray          # (N, nu)
    x: np.ndarray          # (N+1, nx)
    sigma: np.ndarray      # (N, nx): zeros in the coordinates without a finite bound
    sigma_b: np.ndarray    # (N, nb): the slack variables themselves
    status: str            # cvxpy status of the Clarabel solve
    polished: bool         # True when the exact active-set polish was accepted
    clarabel_value: float = field(default=np.nan)
    active: Optional[np.ndarray] = None   # (m,) bool active inequality rows (when polished)


def mpc_cost(spec: MPCSpec, params: Dict[str, np.ndarray], x: np.ndarray, u: np.ndarray,
             sigma_b: np.ndarray) -> float:
    """The MPC objective at a point, written with plain loops (a check of the cvxpy/KKT forms)."""
    N, g = spec.horizon, spec.gamma
    Q, R = spec.state_cost, spec.input_cost
    f = np.asarray(params["f"], dtype=np.float64)
    S = np.asarray(params["S"], dtype=np.float64)
    S = 0.5 * (S + S.T)
    wb = spec.slack_weight[spec.bounded]
    total = float(np.asarray(params["V0"]).reshape(-1)[0])
    for i in range(N):
        xu = np.concatenate([x[i], u[i]])
        total += g ** i * (x[i] @ Q @ x[i] + u[i] @ R @ u[i] + f @ xu + wb @ sigma_b[i])
        total += 0.5 * spec.slack_ridge * sigma_b[i] @ sigma_b[i]
    total += g ** N * x[N] @ S @ x[N]
    return float(total)


class _Layout:
    """Index layout and dense matrices of the unconsensed QP ``1/2 z'Pz + q'z + c, Ez = e, Gz <= h``.

    ``z = [x_0..x_N, u_0..u_{N-1}, sigma_0..sigma_{N-1}]``; the inequality rows come in the same
    groups and order as the cvxpy constraints of :func:`solve_oracle` (upper, lower, sigma >= 0,
    u upper, u lower), each group stage-major.
    """

    def __init__(self, spec: MPCSpec, params, state, action):
        nx, nu, N, g = spec.nx, spec.nu, spec.horizon, spec.gamma
        bnd = np.flatnonzero(spec.bounded)
        nb = len(bnd)
        self.nx, self.nu, self.N, self.nb = nx, nu, N, nb
        self.ix = lambda i: slice(i * nx, (i + 1) * nx)
        ox = (N + 1) * nx
        ou = ox + N * nu
        self.iu = lambda i: slice(ox + i * nu, ox + (i + 1) * nu)
        self.isg = lambda i: slice(ou + i * nb, ou + (i + 1) * nb)
        nz = ou + N * nb
        self.nz = nz
        A, B, b = (np.asarray(params[k], dtype=np.float64) for k in ("A", "B", "b"))
        S = np.asarray(params["S"], dtype=np.float64)
        S = 0.5 * (S + S.T)
        f = np.asarray(params["f"], dtype=np.float64)
        fx, fu = f[:nx], f[nx:]
        wb = spec.slack_weight[bnd]
        P = np.zeros((nz, nz))
        q = np.zeros(nz)
        for i in range(N):
            P[self.ix(i), self.ix(i)] = 2 * g ** i * spec.state_cost
            P[self.iu(i), self.iu(i)] = 2 * g ** i * spec.input_cost
            P[self.isg(i), self.isg(i)] = spec.slack_ridge * np.eye(nb)
            q[self.ix(i)] = g ** i * fx
            q[self.iu(i)] = g ** i * fu
            q[self.isg(i)] = g ** i * wb
        P[self.ix(N), self.ix(N)] = 2 * g ** N * S
        self.P, self.q = 0.5 * (P + P.T), q
        self.c = float(np.asarray(params["V0"]).reshape(-1)[0])
        # equalities
        E, e = [], []
        row = np.zeros((nx, nz)); row[:, self.ix(0)] = np.eye(nx); E.append(row); e.append(np.asarray(state, float))
        for i in range(N):
            row = np.zeros((nx, nz))
            row[:, self.ix(i + 1)] = np.eye(nx)
            row[:, self.ix(i)] = -A
            row[:, self.iu(i)] = -B
            E.append(row); e.append(b)
        if action is not None:
            row = np.zeros((nu, nz)); row[:, self.iu(0)] = np.eye(nu); E.append(row)
            e.append(np.asarray(action, float).reshape(nu))
        self.E, self.e = np.vstack(E), np.concatenate(e)
        # inequalities
        xu = spec.x_upper + np.asarray(params["x_ub"], dtype=np.float64)
        xl = spec.x_lower + np.asarray(params["x_lb"], dtype=np.float64)
        up = [k for k, j in enumerate(bnd) if np.isfinite(spec.x_upper[j])]
        lo = [k for k, j in enumerate(bnd) if np.isfinite(spec.x_lower[j])]
        uu = np.flatnonzero(np.isfinite(spec.u_upper))
        ul = np.flatnonzero(np.isfinite(spec.u_lower))
        self.up, self.lo, self.uu, self.ul, self.bnd = up, lo, uu, ul, bnd
        self.u_stages = list(range(1 if action is not None else 0, N))
        G, h = [], []
        for i in range(N):
            for k in up:
                r = np.zeros(nz); r[self.ix(i).start + bnd[k]] = 1; r[self.isg(i).start + k] = -1
                G.append(r); h.append(xu[bnd[k]])
        for i in range(N):
            for k in lo:
                r = np.zeros(nz); r[self.ix(i).start + bnd[k]] = -1; r[self.isg(i).start + k] = -1
                G.append(r); h.append(-xl[bnd[k]])
        for i in range(N):
            for k in range(nb):
                r = np.zeros(nz); r[self.isg(i).start + k] = -1
                G.append(r); h.append(0.0)
        for i in self.u_stages:
            for j in uu:
                r = np.zeros(nz); r[self.iu(i).start + j] = 1
                G.append(r); h.append(spec.u_upper[j])
        for i in self.u_stages:
            for j in ul:
                r = np.zeros(nz); r[self.iu(i).start + j] = -1
                G.append(r); h.append(-spec.u_lower[j])
        self.G = np.array(G).reshape(-1, nz)
        self.h = np.array(h, dtype=np.float64)

    def pack(self, x, u, sigma_b):
        return np.concatenate([x.reshape(-1), u.reshape(-1), sigma_b.reshape(-1)])

    def unpack(self, z):
        N, nx, nu, nb = self.N, self.nx, self.nu, self.nb
        ox, ou = (N + 1) * nx, (N + 1) * nx + N * nu
        return z[:ox].reshape(N + 1, nx), z[ox:ou].reshape(N, nu), z[ou:].reshape(N, nb)

    def objective(self, z):
        return float(0.5 * z @ self.P @ z + self.q @ z + self.c)


def _scale(L: _Layout) -> float:
    m = L.G.shape[0]
    return 1.0 + np.abs(L.q).max() + (np.abs(L.h).max() if m else 0) + np.abs(L.e).max()


def _polish(L: _Layout, z0: np.ndarray, lam0: np.ndarray):
    """Exact KKT solve on the active set of (z0, lam0); returns (z, active) or None if the KKT check fails."""
    m = L.G.shape[0]
    slack0 = L.h - L.G @ z0 if m else np.zeros(0)
    if m:
        candidates = [lam0 > slack0, slack0 < 1e-9 * _scale(L)]
    else:
        candidates = [np.zeros(0, dtype=bool)]
    return _kkt_on_sets(L, candidates)


def _kkt_on_sets(L: _Layout, candidates):
    """The first candidate active set whose equality-constrained KKT solution passes the full KKT
    check (primal feasibility, dual signs, stationarity): (z, active), else None. A point passing
    the check is the optimum (the QP is convex)."""
    m = L.G.shape[0]
    scale = _scale(L)
    for act in candidates:
        GA = L.G[act]
        ne, na = L.E.shape[0], GA.shape[0]
        C = np.vstack([L.E, GA])
        K = np.block([[L.P, C.T], [C, np.zeros((ne + na, ne + na))]])
        rhs = np.concatenate([-L.q, L.e, L.h[act]])
        try:
            sol = np.linalg.solve(K, rhs)
        except np.linalg.LinAlgError:
            continue
        z = sol[: L.nz]
        mu, lamA = sol[L.nz: L.nz + ne], sol[L.nz + ne:]
        lam = np.zeros(m); lam[act] = lamA
        tol = 1e-10 * scale
        if m and (L.G @ z - L.h).max() > tol:
            continue
        if m and lam.min() < -1e-9 * scale:
            continue
        stat = L.P @ z + L.q + L.E.T @ mu + (L.G.T @ lam if m else 0)
        if np.abs(stat).max() > 1e-9 * scale or np.abs(L.E @ z - L.e).max() > tol:
            continue
        return z, act
    return None


def solve_oracle(spec: MPCSpec, params: Dict[str, np.ndarray], state, action=None, polish: bool = True,
                 clarabel_opts: Optional[Dict] = None, warm_active: Optional[np.ndarray] = None) -> OracleSolution:
    """Solve the MPC for one state (V(s)) or one state-action pair (Q(s, a)).

    Args:
        spec: the fixed numbers of the problem.
        params: V0 (1,), f (nx+nu,), S (nx,nx), A (nx,nx), B (nx,nu), b (nx,), x_lb (nx,), x_ub (nx,).
        state: (nx,); action: (nu,) or None.
        polish: refine Clarabel's point by an exact active-set KKT solve (kept only if it checks out).
        warm_active: optional (m,) bool active set to try first, without Clarabel: if the KKT solution
            on it passes the KKT check it is the exact optimum and is returned (status "kkt-warm");
            otherwise Clarabel solves as usual. Used for cheap, exact finite differences.
    Returns:
        :class:`OracleSolution`.
    """
    nx, nu, N, g = spec.nx, spec.nu, spec.horizon, spec.gamma
    p = {k: np.asarray(v, dtype=np.float64) for k, v in params.items()}
    if warm_active is not None:
        # a guessed active set (e.g. that of a nearby problem): accepted only if it passes the KKT check
        Lw = _Layout(spec, p, np.asarray(state, dtype=np.float64).reshape(nx), action)
        if Lw.G.shape[0] == warm_active.shape[0]:
            hit = _kkt_on_sets(Lw, [np.asarray(warm_active, dtype=bool)])
            if hit is not None:
                xv, uv, sv = Lw.unpack(hit[0])
                sigma = np.zeros((N, nx))
                sigma[:, spec.bounded] = sv
                return OracleSolution(value=mpc_cost(spec, p, xv, uv, sv), u=uv, x=xv, sigma=sigma, sigma_b=sv,
                                      status="kkt-warm", polished=True, active=hit[1])
    A, B, b, S, f = p["A"].reshape(nx, nx), p["B"].reshape(nx, nu), p["b"].reshape(nx), p["S"].reshape(nx, nx), p["f"].reshape(nx + nu)
    V0 = float(p["V0"].reshape(-1)[0])
    S_sym = 0.5 * (S + S.T)
    s = np.asarray(state, dtype=np.float64).reshape(nx)
    bnd = np.flatnonzero(spec.bounded)
    nb = len(bnd)
    x_up = spec.x_upper + p["x_ub"].reshape(nx)
    x_lo = spec.x_lower + p["x_lb"].reshape(nx)
    wb = spec.slack_weight[bnd]

    x = cp.Variable((N + 1, nx))
    u = cp.Variable((N, nu))
    sig = cp.Variable((N, nb)) if nb else None

    cons = [x[0] == s]
    for i in range(N):
        cons.append(x[i + 1] == A @ x[i] + B @ u[i] + b)
    L = _Layout(spec, p, s, action)
    groups = {}
    if nb:
        if L.up:
            up_k = np.array(L.up); up_j = bnd[up_k]
            groups["up"] = x[:N, up_j] - sig[:, up_k] <= np.tile(x_up[up_j], (N, 1))
        if L.lo:
            lo_k = np.array(L.lo); lo_j = bnd[lo_k]
            groups["lo"] = -x[:N, lo_j] - sig[:, lo_k] <= -np.tile(x_lo[lo_j], (N, 1))
        groups["nn"] = -sig <= 0
    us = np.array(L.u_stages, dtype=int)
    if len(us) and len(L.uu):
        groups["bu"] = u[us][:, L.uu] <= np.tile(spec.u_upper[L.uu], (len(us), 1))
    if len(us) and len(L.ul):
        groups["bl"] = -u[us][:, L.ul] <= -np.tile(spec.u_lower[L.ul], (len(us), 1))
    if action is not None:
        a = np.asarray(action, dtype=np.float64).reshape(nu)
        if np.any(a > spec.u_upper + 1e-12) or np.any(a < spec.u_lower - 1e-12):
            raise ValueError("action outside the input bounds")
        cons.append(u[0] == a)
    cons += list(groups.values())

    cost = V0
    for i in range(N):
        cost = cost + g ** i * (cp.quad_form(x[i], cp.psd_wrap(spec.state_cost))
                                + cp.quad_form(u[i], cp.psd_wrap(spec.input_cost))
                                + f[:nx] @ x[i] + f[nx:] @ u[i])
        if nb:
            cost = cost + g ** i * (wb @ sig[i]) + 0.5 * spec.slack_ridge * cp.sum_squares(sig[i])
    cost = cost + g ** N * cp.quad_form(x[N], cp.psd_wrap(S_sym))
    prob = cp.Problem(cp.Minimize(cost), cons)
    opts = dict(CLARABEL_OPTS)
    opts.update(clarabel_opts or {})
    prob.solve(solver=cp.CLARABEL, **opts)
    if prob.status not in ("optimal", "optimal_inaccurate"):
        raise RuntimeError(f"oracle: Clarabel status {prob.status}")
    xv, uv = np.asarray(x.value), np.asarray(u.value)
    sv = np.asarray(sig.value) if nb else np.zeros((N, 0))
    clar_val = float(prob.value)

    polished, active = False, None
    if polish:
        # duals of the inequality groups, in the layout's row order (group, then stage-major)
        lam_parts = []
        for name in ("up", "lo", "nn", "bu", "bl"):
            if name in groups:
                d = np.asarray(groups[name].dual_value, dtype=np.float64)
                lam_parts.append(d.reshape(-1))   # (N, k) row-major = stage-major
        lam0 = np.concatenate(lam_parts) if lam_parts else np.zeros(0)
        z0 = L.pack(xv, uv, sv)
        assert lam0.shape[0] == L.G.shape[0]
        hit = _polish(L, z0, lam0)
        if hit is not None and L.objective(hit[0]) <= clar_val + 1e-9 * (1 + abs(clar_val)):
            xv, uv, sv = L.unpack(hit[0])
            polished, active = True, hit[1]
    value = mpc_cost(spec, p, xv, uv, sv)
    sigma = np.zeros((N, nx))
    sigma[:, bnd] = sv
    return OracleSolution(value=value, u=uv, x=xv, sigma=sigma, sigma_b=sv, status=prob.status,
                          polished=polished, clarabel_value=clar_val, active=active)


def oracle_values(spec: MPCSpec, params, states, actions=None, polish: bool = True):
    """Batch helper: list of :class:`OracleSolution` for states (n, nx) and optional actions (n, nu)."""
    states = np.asarray(states, dtype=np.float64)
    out = []
    for k in range(states.shape[0]):
        a = None if actions is None else np.asarray(actions, dtype=np.float64)[k]
        out.append(solve_oracle(spec, params, states[k], a, polish=polish))
    return out


def unconstrained_lqr_value(spec: MPCSpec, params, state, action=None):
    """Closed-form value of the MPC with NO inequality constraints (dynamic programming).

    V_i(x) = x' P_i x + p_i' x + c_i, V_N = gamma^N x' S_sym x; stage i costs
    gamma^i (x'Qx + u'Ru + fx'x + fu'u). Returns (value, u (N, nu), x (N+1, nx)). The slack terms are
    absent (this is the oracle's problem with every bound infinite).
    """
    nx, nu, N, g = spec.nx, spec.nu, spec.horizon, spec.gamma
    A, B, b = (np.asarray(params[k], dtype=np.float64) for k in ("A", "B", "b"))
    S = np.asarray(params["S"], dtype=np.float64)
    f = np.asarray(params["f"], dtype=np.float64)
    fx, fu = f[:nx], f[nx:]
    Q, R = spec.state_cost, spec.input_cost
    P, pv, c = g ** N * 0.5 * (S + S.T), np.zeros(nx), 0.0
    gains = [None] * N
    for i in reversed(range(N)):
        # cost-to-go as a function of (x, u): g^i(x'Qx + u'Ru + fx'x + fu'u) + V_{i+1}(Ax + Bu + b)
        Hxx = g ** i * Q + A.T @ P @ A
        Huu = g ** i * R + B.T @ P @ B
        Hux = B.T @ P @ A
        hx = g ** i * fx + A.T @ (2 * P @ b + pv)
        hu = g ** i * fu + B.T @ (2 * P @ b + pv)
        h0 = b @ P @ b + pv @ b + c
        # u*(x) = -Huu^{-1} (Hux x + hu / 2)
        K = np.linalg.solve(Huu, Hux)
        k = np.linalg.solve(Huu, hu / 2)
        gains[i] = (K, k, Huu, Hux, hu)
        P = Hxx - Hux.T @ K
        P = 0.5 * (P + P.T)
        pv = hx - 2 * Hux.T @ k
        c = h0 - k @ Huu @ k
        # (check: min_u u'Huu u + 2 u'Hux x + hu'u = -(Hux x + hu/2)' Huu^-1 (Hux x + hu/2))
    x = np.zeros((N + 1, nx))
    u = np.zeros((N, nu))
    x[0] = np.asarray(state, dtype=np.float64)
    for i in range(N):
        K, k, *_ = gains[i]
        u[i] = -(K @ x[i] + k)
        if i == 0 and action is not None:
            u[i] = np.asarray(action, dtype=np.float64)
        x[i + 1] = A @ x[i] + B @ u[i] + b
    value = float(np.asarray(params["V0"]).reshape(-1)[0])
    for i in range(N):
        value += g ** i * (x[i] @ Q @ x[i] + u[i] @ R @ u[i] + fx @ x[i] + fu @ u[i])
    value += g ** N * x[N] @ (0.5 * (S + S.T)) @ x[N]
    if action is None:
        v_dp = float(x[0] @ (P) @ x[0] + pv @ x[0] + c + float(np.asarray(params["V0"]).reshape(-1)[0]))
        assert abs(v_dp - value) <= 1e-9 * (1 + abs(value)), (v_dp, value)
    return value, u, x
