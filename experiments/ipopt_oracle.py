"""An independent oracle for the nonlinear MPC: the program written from the maths in CasADi, solved by IPOPT.

This module does not import torch_rlmpc (nor torch). For one state ``s`` (sums over ``i < N``)::

    min  V0 + sum_i gamma^i (x_i' Q x_i + u_i' R u_i + f' [x_i; u_i] + w_b' sigma_i)
            + gamma^N x_N' S_sym x_N + (slack_ridge / 2) sum_i ||sigma_i||^2
    s.t. x_0 = s,  x_{i+1} = model(x_i, u_i),
         x_lower + x_lb - sigma_i <= x_i <= x_upper + x_ub + sigma_i,  sigma_i >= 0   (finite rows only)
         u_lower <= u_i <= u_upper,  u_0 = a (for Q(s, a), in place of u_0's bounds)

with one slack per stage and bounded coordinate. ``model(x, u)`` is a Python function of CasADi
column vectors (the same maths as the torch module under test, written again).

:class:`IpoptMPC` builds the program once (CasADi SX, ``nlpsol``) with the state ``s`` (and the
action ``a``) as parameters, so one object solves many states (``experiments/sqp_speed.py`` times
it); :func:`solve_ipopt` is one solve at tight tolerances (the oracle of ``tests/test_sqp.py``).
The input bounds and ``sigma >= 0`` are IPOPT's variable bounds, the rest constraints.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Dict, Optional

import casadi as ca
import numpy as np

IPOPT_OPTS = {"ipopt.tol": 1e-13, "ipopt.acceptable_tol": 1e-13, "ipopt.print_level": 0, "print_time": False,
              "ipopt.sb": "yes", "ipopt.max_iter": 500, "ipopt.mu_strategy": "adaptive",
              "ipopt.bound_relax_factor": 0.0}
"""IPOPT at tight tolerances; bound_relax_factor 0: its default 1e-8 relaxes every bound (sigma >= 0
included), which moves a value by about 1e-8 times the slack weights."""


@dataclass
class IpoptSolution:
    """One IPOPT solve: ``value``, ``U (N, nu)``, ``X (N+1, nx)``, ``sigma (nb, N)`` (the slacks of the
    bounded coordinates), ``w`` (the whole primal vector, for a warm start), IPOPT's ``iterations``,
    ``success`` and ``status`` (its return status)."""

    value: float
    U: np.ndarray
    X: np.ndarray
    sigma: np.ndarray
    w: np.ndarray
    iterations: int
    success: bool
    status: str


class IpoptMPC:
    """The nonlinear MPC of one ``spec``, ``theta`` and ``model`` as an IPOPT solver built once.

    Args:
        spec: the fixed data: ``nx, nu, horizon, gamma, state_cost, input_cost, x_lower, x_upper,
            slack_weight, u_lower, u_upper, slack_ridge`` (a LinearMPCProblem's ``to_dict()``).
        theta: ``V0 (1,)``, ``f (nx+nu,)``, ``S (nx, nx)``, ``x_lb``, ``x_ub (nx,)`` numpy arrays.
        model: ``model(x, u) -> x_next`` on CasADi vectors.
        action: build Q(s, a) (``u_0 = a``, a parameter) instead of V(s).
        opts: the options of ``nlpsol`` (default :data:`IPOPT_OPTS`).
    """

    def __init__(self, spec: Dict, theta: Dict, model: Callable, *, action: bool = False,
                 opts: Optional[Dict] = None):
        nx, nu, N, gamma = spec["nx"], spec["nu"], spec["horizon"], spec["gamma"]
        self.nx, self.nu, self.N, self.action = nx, nu, N, action
        Q, R = np.array(spec["state_cost"]), np.array(spec["input_cost"])
        xl, xu, w = np.array(spec["x_lower"]), np.array(spec["x_upper"]), np.array(spec["slack_weight"])
        bounded = [k for k in range(nx) if math.isfinite(xl[k]) or math.isfinite(xu[k])]
        self.nb = nb = max(len(bounded), 1)
        f = np.asarray(theta["f"]).reshape(-1)
        S = np.asarray(theta["S"]).reshape(nx, nx)
        S = 0.5 * (S + S.T)
        x_lb, x_ub = np.asarray(theta["x_lb"]).reshape(-1), np.asarray(theta["x_ub"]).reshape(-1)
        X, U, Sg = ca.SX.sym("X", nx, N + 1), ca.SX.sym("U", nu, N), ca.SX.sym("sigma", nb, N)
        s, a = ca.SX.sym("s", nx), ca.SX.sym("a", nu)
        J = float(np.asarray(theta["V0"]).reshape(-1)[0])
        g, lbg, ubg = [X[:, 0] - s], [0.0] * nx, [0.0] * nx
        for i in range(N):
            x, u = X[:, i], U[:, i]
            J += gamma ** i * (ca.mtimes([x.T, Q, x]) + ca.mtimes([u.T, R, u]) + ca.dot(f[:nx], x) + ca.dot(f[nx:], u))
            g.append(X[:, i + 1] - model(x, u))
            lbg += [0.0] * nx
            ubg += [0.0] * nx
            for j, k in enumerate(bounded):
                sg = Sg[j, i]
                J += gamma ** i * w[k] * sg + 0.5 * spec["slack_ridge"] * sg ** 2
                if math.isfinite(xu[k]):
                    g.append(x[k] - sg)
                    lbg.append(-math.inf)
                    ubg.append(xu[k] + x_ub[k])
                if math.isfinite(xl[k]):
                    g.append(x[k] + sg)
                    lbg.append(xl[k] + x_lb[k])
                    ubg.append(math.inf)
        J += gamma ** N * ca.mtimes([X[:, N].T, S, X[:, N]])
        if action:                                  # an imposed u_0 = a has no bound rows (as in the MPC's Q)
            g.append(U[:, 0] - a)
            lbg += [0.0] * nu
            ubg += [0.0] * nu
        wv = ca.vertcat(ca.vec(X), ca.vec(U), ca.vec(Sg))
        self.n_w = wv.shape[0]
        lbx, ubx = np.full(self.n_w, -math.inf), np.full(self.n_w, math.inf)
        iu = nx * (N + 1)
        ulo, uhi = np.array(spec["u_lower"], dtype=float), np.array(spec["u_upper"], dtype=float)
        for i in range(1 if action else 0, N):
            lbx[iu + i * nu: iu + (i + 1) * nu] = ulo
            ubx[iu + i * nu: iu + (i + 1) * nu] = uhi
        lbx[iu + nu * N:] = 0.0                     # sigma >= 0
        if not bounded:
            ubx[iu + nu * N:] = 0.0
        self.lbx, self.ubx, self.lbg, self.ubg = lbx, ubx, np.array(lbg), np.array(ubg)
        p = ca.vertcat(s, a) if action else s
        self.solver = ca.nlpsol("ipopt_mpc", "ipopt", {"x": wv, "p": p, "f": J, "g": ca.vertcat(*g)},
                                IPOPT_OPTS if opts is None else opts)

    def solve(self, s: np.ndarray, a: Optional[np.ndarray] = None, init: Optional[np.ndarray] = None) -> IpoptSolution:
        """Solve at state ``s (nx,)`` (and action ``a (nu,)`` for Q), from the primal guess ``init``
        (``(n_w,)``, e.g. :meth:`shifted` of the previous solution; default IPOPT's zeros)."""
        if (a is None) == self.action:
            raise ValueError("give a (nu,) exactly when the solver was built with action=True")
        p = np.asarray(s, dtype=float).reshape(-1)
        if self.action:
            p = np.concatenate([p, np.asarray(a, dtype=float).reshape(-1)])
        out = self.solver(x0=np.zeros(self.n_w) if init is None else init, p=p, lbx=self.lbx, ubx=self.ubx,
                          lbg=self.lbg, ubg=self.ubg)
        st = self.solver.stats()
        wv = np.array(out["x"]).reshape(-1)
        nx, nu, N = self.nx, self.nu, self.N
        iu, isg = nx * (N + 1), nx * (N + 1) + nu * N
        return IpoptSolution(value=float(out["f"]), X=wv[:iu].reshape(N + 1, nx), U=wv[iu:isg].reshape(N, nu),
                             sigma=wv[isg:].reshape(N, self.nb).T, w=wv, iterations=int(st["iter_count"]),
                             success=bool(st["success"]), status=str(st["return_status"]))

    def shifted(self, sol: IpoptSolution) -> np.ndarray:
        """A primal guess for the next solve (the plant one step on): states, inputs and slacks of
        ``sol`` shifted by one step, the last repeated."""
        def shift(M):
            return np.concatenate([M[1:], M[-1:]], axis=0)
        return np.concatenate([shift(sol.X).reshape(-1), shift(sol.U).reshape(-1), shift(sol.sigma.T).reshape(-1)])


def solve_ipopt(spec: Dict, theta: Dict, model: Callable, s: np.ndarray, a: Optional[np.ndarray] = None):
    """The optimal value and inputs ``(value, U (N, nu), X (N+1, nx))`` of one nonlinear MPC, at the
    tight :data:`IPOPT_OPTS` (RuntimeError if IPOPT does not succeed).

    Args: as :class:`IpoptMPC`; ``s (nx,)``, ``a (nu,)`` for Q(s, a) or None for V(s).
    """
    sol = IpoptMPC(spec, theta, model, action=a is not None).solve(s, a)
    if not sol.success:
        raise RuntimeError(f"IPOPT did not solve the oracle's program: {sol.status}")
    return sol.value, sol.U, sol.X
