"""An independent oracle for the nonlinear MPC: the program written from the maths in CasADi, solved by IPOPT.

This module does not import torch_rlmpc (nor torch). For one state ``s`` (sums over ``i < N``)::

    min  V0 + sum_i gamma^i (x_i' Q x_i + u_i' R u_i + f' [x_i; u_i] + w_b' sigma_i)
            + gamma^N x_N' S_sym x_N + (slack_ridge / 2) sum_i ||sigma_i||^2
    s.t. x_0 = s,  x_{i+1} = model(x_i, u_i),
         x_lower + x_lb - sigma_i <= x_i <= x_upper + x_ub + sigma_i,  sigma_i >= 0   (finite rows only)
         u_lower <= u_i <= u_upper,  u_0 = a (for Q(s, a), in place of u_0's bounds)

with one slack per stage and bounded coordinate. ``model(x, u)`` is a Python function of CasADi
column vectors (the same maths as the torch module under test, written again). IPOPT at tol 1e-12.
"""
from __future__ import annotations

import math
from typing import Callable, Dict, Optional

import casadi as ca
import numpy as np

IPOPT_OPTS = {"ipopt.tol": 1e-13, "ipopt.acceptable_tol": 1e-13, "ipopt.print_level": 0, "print_time": False,
              "ipopt.sb": "yes", "ipopt.max_iter": 500, "ipopt.mu_strategy": "adaptive",
              "ipopt.bound_relax_factor": 0.0}
"""IPOPT at tight tolerances; bound_relax_factor 0: its default 1e-8 relaxes every bound (sigma >= 0
included), which moves a value by about 1e-8 times the slack weights."""


def solve_ipopt(spec: Dict, theta: Dict, model: Callable, s: np.ndarray, a: Optional[np.ndarray] = None):
    """The optimal value and inputs ``(value, U (N, nu), X (N+1, nx))`` of one nonlinear MPC.

    Args:
        spec: the fixed data: ``nx, nu, horizon, gamma, state_cost, input_cost, x_lower, x_upper,
            slack_weight, u_lower, u_upper, slack_ridge`` (a LinearMPCProblem's ``to_dict()``).
        theta: ``V0 (1,)``, ``f (nx+nu,)``, ``S (nx, nx)``, ``x_lb``, ``x_ub (nx,)`` numpy arrays.
        model: ``model(x, u) -> x_next`` on CasADi vectors.
    """
    nx, nu, N, gamma = spec["nx"], spec["nu"], spec["horizon"], spec["gamma"]
    Q, R = np.array(spec["state_cost"]), np.array(spec["input_cost"])
    xl, xu, w = np.array(spec["x_lower"]), np.array(spec["x_upper"]), np.array(spec["slack_weight"])
    bounded = [k for k in range(nx) if math.isfinite(xl[k]) or math.isfinite(xu[k])]
    f = np.asarray(theta["f"]).reshape(-1)
    S = np.asarray(theta["S"]).reshape(nx, nx)
    S = 0.5 * (S + S.T)
    x_lb, x_ub = np.asarray(theta["x_lb"]).reshape(-1), np.asarray(theta["x_ub"]).reshape(-1)
    opti = ca.Opti()
    X, U = opti.variable(nx, N + 1), opti.variable(nu, N)
    Sg = opti.variable(max(len(bounded), 1), N)
    J = float(np.asarray(theta["V0"]).reshape(-1)[0])
    opti.subject_to(X[:, 0] == s)
    for i in range(N):
        x, u = X[:, i], U[:, i]
        J += gamma ** i * (ca.mtimes([x.T, Q, x]) + ca.mtimes([u.T, R, u]) + ca.dot(f[:nx], x) + ca.dot(f[nx:], u))
        opti.subject_to(X[:, i + 1] == model(x, u))
        if a is None or i > 0:              # an imposed u_0 = a has no bound rows (as in the MPC's Q)
            opti.subject_to(opti.bounded(np.array(spec["u_lower"]), u, np.array(spec["u_upper"])))
        for j, k in enumerate(bounded):
            sg = Sg[j, i]
            J += gamma ** i * w[k] * sg + 0.5 * spec["slack_ridge"] * sg ** 2
            opti.subject_to(sg >= 0)
            if math.isfinite(xu[k]):
                opti.subject_to(x[k] - sg <= xu[k] + x_ub[k])
            if math.isfinite(xl[k]):
                opti.subject_to(x[k] + sg >= xl[k] + x_lb[k])
    J += gamma ** N * ca.mtimes([X[:, N].T, S, X[:, N]])
    if a is not None:
        opti.subject_to(U[:, 0] == a)
    opti.minimize(J)
    opti.solver("ipopt", IPOPT_OPTS)
    sol = opti.solve()
    U_opt = np.array(sol.value(U)).reshape(nu, N).T
    X_opt = np.array(sol.value(X)).reshape(nx, N + 1).T
    return float(sol.value(J)), U_opt, X_opt
