"""ParametricMPC: the paper's parametric MPC as an nn.Module giving V(s), Q(s, a), pi(s) and f_theta.

A thin module over the pure functions of :mod:`torch_rlmpc.qp` (the QP) and
:mod:`torch_rlmpc.solvers` (the backends): it holds the named parameters, validates inputs, and
returns a :class:`MPCResult`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Dict, Optional

import numpy as np
import scipy.linalg
import torch
from torch import Tensor, nn

from .qp import (MPCConfig, MPCQP, NUM_PARAMS, PARAM_SHAPES, build_qp, flatten_params,
                 predict as _predict, unflatten_params)
from .solvers import QPSolution, SolverSettings, SolveStatus, get_backend, solve

# Initial model guesses of the paper's two scenarios (DESIGN.md section 1).
SCENARIOS: Dict[str, Dict[str, np.ndarray]] = {
    "nominal": {"A": np.array([[1.0, 0.25], [0.0, 1.0]]), "B": np.array([[0.0312], [0.25]])},
    "poor": {"A": np.array([[1.0, 1.0], [0.0, 1.0]]), "B": np.array([[0.0], [1.0]])},
}


def get_scenario(name: str) -> Dict[str, np.ndarray]:
    """Initial (A, B) of scenario ``name``; raises ValueError listing the valid names."""
    try:
        return SCENARIOS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown scenario {name!r}; valid scenarios: {sorted(SCENARIOS)}") from None


def dare_terminal_cost(A: np.ndarray, B: np.ndarray, q_weight: float = 1.0, r_weight: float = 0.5) -> np.ndarray:
    """S = the solution of the discrete-time algebraic Riccati equation for (A, B), Q = q I, R = r I.

    Args:
        A: ``(2, 2)``; B: ``(2, 1)``.
    Returns:
        ``(2, 2)`` symmetric positive semi-definite S.
    """
    S = scipy.linalg.solve_discrete_are(A, B, q_weight * np.eye(A.shape[0]), r_weight * np.eye(B.shape[1]))
    return 0.5 * (S + S.T)


def initial_params(scenario: str = "nominal", dtype: torch.dtype = torch.float64) -> Dict[str, Tensor]:
    """The paper's initial guess for a scenario: its (A, B), b = 0, S = DARE(A, B, I, 0.5), rest 0.

    Returns:
        name -> tensor of shape ``PARAM_SHAPES[name]``.
    """
    sc = get_scenario(scenario)
    A, B = sc["A"], sc["B"]
    out = {name: torch.zeros(shape, dtype=dtype) for name, shape in PARAM_SHAPES.items()}
    out["A"] = torch.tensor(A, dtype=dtype)  # a copy: never share memory with SCENARIOS
    out["B"] = torch.tensor(B, dtype=dtype)
    out["S"] = torch.tensor(dare_terminal_cost(A, B), dtype=dtype)
    return out


def project_psd(S: Tensor, min_eig: float = 0.0) -> Tensor:
    """Nearest symmetric matrix with eigenvalues >= ``min_eig`` (Frobenius norm): ``(..., 2, 2)``.

    Symmetrises, then clips the eigenvalues of the symmetric part.
    """
    sym = 0.5 * (S + S.transpose(-1, -2))
    evals, evecs = torch.linalg.eigh(sym)
    evals = evals.clamp(min=min_eig)
    return (evecs * evals.unsqueeze(-2)) @ evecs.transpose(-1, -2)


@dataclass
class MPCResult:
    """What one batched MPC solve returns.

    Attributes:
        value: ``(B,)`` V(s), or Q(s, a) when an action was imposed.
        action: ``(B, 1)`` the first input u_0 (pi(s) for V; the imposed a for Q).
        states: ``(B, N+1, 2)`` predicted states x_0..x_N.
        inputs: ``(B, N, 1)`` predicted inputs u_0..u_{N-1}.
        slacks: ``(B, N, 2)`` slacks sigma_0..sigma_{N-1}.
        status: ``(B,)`` int64 per-sample :class:`SolveStatus` (0 = OK).
        residual: ``(B,)`` relative KKT residual of each sample.
        qp: the QP that was solved (structured form).
        solution: the backend's raw solution (primal, duals).
    """

    value: Tensor
    action: Tensor
    states: Tensor
    inputs: Tensor
    slacks: Tensor
    status: Tensor
    residual: Tensor
    qp: MPCQP = field(repr=False)
    solution: QPSolution = field(repr=False)

    @property
    def ok(self) -> Tensor:
        """``(B,)`` bool, True where the solve is accurate."""
        return self.status == int(SolveStatus.OK)

    @property
    def active(self) -> Tensor:
        """``(B, m)`` bool, the active set of the solution (rows whose dual exceeds their slack), in the
        row order of :class:`torch_rlmpc.qp.MPCQP`: a warm start for the next solve with backend ``"active"``."""
        from .active_set import active_mask
        sol = self.solution
        with torch.no_grad():
            return active_mask(self.qp, sol.u.detach(), sol.sigma.detach(), sol.lam.detach())


def _check_tensor(name: str, x, width: int, dtype: torch.dtype, device) -> Tensor:
    if not isinstance(x, Tensor):
        try:
            x = torch.as_tensor(np.asarray(x, dtype=np.float64))
        except (TypeError, ValueError):
            raise TypeError(f"{name} must be a tensor of shape (B, {width}), got {type(x).__name__}") from None
    if not (x.is_floating_point()):
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")
    if x.dim() != 2 or x.shape[1] != width or x.shape[0] < 1:
        raise ValueError(f"{name} must have shape (B, {width}) with B >= 1, got {tuple(x.shape)}")
    if not bool(torch.isfinite(x.detach()).all()):
        raise ValueError(f"{name} contains NaN or inf; every entry must be finite")
    return x.to(dtype=dtype, device=device)


def validate_inputs(state, action, u_bound: float, dtype: torch.dtype, device):
    """Check and convert ``state (B, 2)`` and optional ``action (B, 1)``; raises ValueError/TypeError."""
    state = _check_tensor("state", state, 2, dtype, device)
    if action is not None:
        action = _check_tensor("action", action, 1, dtype, device)
        if action.shape[0] != state.shape[0]:
            raise ValueError(f"action has batch size {action.shape[0]} but state has {state.shape[0]}; they must match")
        worst = float(action.detach().abs().max())
        if worst > u_bound + 1e-12:
            raise ValueError(f"action must lie in [-{u_bound:g}, {u_bound:g}] (the hard input bounds), got |a| = {worst:g}")
    return state, action


def validate_theta(theta, batch: int, dtype: torch.dtype, device) -> Tensor:
    """Check a parameter override: ``(p,)``, ``(1, p)`` or ``(B, p)``; returns ``(B, p)``."""
    if not isinstance(theta, Tensor):
        raise TypeError(f"theta must be a tensor of shape (p,) or (B, p) with p={NUM_PARAMS}")
    if theta.dim() == 1:
        theta = theta.unsqueeze(0)
    if theta.dim() != 2 or theta.shape[1] != NUM_PARAMS or theta.shape[0] not in (1, batch):
        raise ValueError(f"theta must have shape ({NUM_PARAMS},), (1, {NUM_PARAMS}) or ({batch}, {NUM_PARAMS}), "
                         f"got {tuple(theta.shape)}")
    if not bool(torch.isfinite(theta).all()):
        raise ValueError("theta contains NaN or inf; every parameter must be finite")
    return theta.to(dtype=dtype, device=device).expand(batch, NUM_PARAMS)


class ParametricMPC(nn.Module):
    """The paper's parametric MPC as a differentiable function approximator.

    Parameters (``nn.Parameter``, float64 by default): ``V0 (1,)``, ``f (3,)``, ``S (2, 2)``,
    ``A (2, 2)``, ``B (2, 1)``, ``b (2,)``, ``x_lb (2,)``, ``x_ub (2,)``; flat order in :data:`PARAM_SHAPES`.

    Convexity: the QP uses the symmetric part of S; :meth:`project_` (called by the trainer after
    every update) projects S onto the symmetric positive semi-definite cone, and a solve with a
    non-PSD S reports FAILED where the Hessian is not positive definite.

    Args:
        scenario: initial guess, ``"nominal"`` (the default) or ``"poor"`` (double integrator).
        config: fixed MPC settings (horizon, gamma, slack weight, bounds, slack ridge).
        backend: QP backend name, a key of :data:`torch_rlmpc.BACKENDS` (``"active"``, the default: exact
            warm-startable active set; ``"ipm"``; ``"qpth"``; ``"daqp"``).
        solver_settings: tolerances and iteration limits.
        differentiate: ``"polish"`` (an active-set KKT solve in torch, any backend) or ``"native"``
            (qpth's own backward; needs backend ``"qpth"``), used when autograd needs the solution.
        dtype: float64 unless you know better (float32 is inaccurate for this QP).
    """

    def __init__(self, scenario: str = "nominal", config: Optional[MPCConfig] = None, backend: str = "active",
                 solver_settings: Optional[SolverSettings] = None, differentiate: str = "polish",
                 dtype: torch.dtype = torch.float64):
        super().__init__()
        get_backend(backend)
        if differentiate not in ("polish", "native"):
            raise ValueError(f"differentiate must be 'polish' or 'native', got {differentiate!r}")
        if differentiate == "native" and backend != "qpth":
            raise ValueError("differentiate='native' needs backend='qpth' (only qpth has its own backward)")
        if dtype not in (torch.float32, torch.float64):
            raise TypeError(f"dtype must be torch.float64 (or torch.float32), got {dtype}")
        self.config = config or MPCConfig()
        self.backend = backend
        self.solver_settings = solver_settings or SolverSettings()
        self.differentiate = differentiate
        for name, value in initial_params(scenario, dtype).items():
            self.register_parameter(name, nn.Parameter(value))

    @classmethod
    def from_scenario(cls, scenario: str, **kwargs) -> "ParametricMPC":
        """The MPC with the initial guess of ``scenario`` (``"nominal"`` or ``"poor"``)."""
        return cls(scenario=scenario, **kwargs)

    # ---- parameters -------------------------------------------------------------------------
    @property
    def dtype(self) -> torch.dtype:
        return self.A.dtype

    @property
    def device(self) -> torch.device:
        return self.A.device

    def theta(self) -> Tensor:
        """The flat parameter vector, ``(p,)``, differentiable in the named parameters."""
        return flatten_params({name: getattr(self, name) for name in PARAM_SHAPES})

    @torch.no_grad()
    def set_theta(self, theta: Tensor) -> None:
        """Overwrite the named parameters from a flat ``(p,)`` vector (S is projected to PSD)."""
        theta = validate_theta(theta, 1, self.dtype, self.device)[0]
        for name, value in unflatten_params(theta).items():
            getattr(self, name).copy_(value)
        self.project_()

    @torch.no_grad()
    def project_(self, min_eig: float = 0.0) -> None:
        """Project S in place onto the symmetric PSD matrices."""
        self.S.copy_(project_psd(self.S, min_eig))

    # ---- evaluation --------------------------------------------------------------------------
    def forward(self, state, action=None, *, theta: Optional[Tensor] = None,
                warm_start: Optional[Tensor] = None) -> MPCResult:
        """Solve the MPC for a batch of states.

        Args:
            state: ``(B, 2)`` states s.
            action: ``(B, 1)`` imposed first inputs a in [-1, 1] for Q(s, a); None for V(s).
            theta: optional parameter override, ``(p,)`` or ``(B, p)`` (one parameter set per sample,
                e.g. one per run); by default the module's own parameters.
            warm_start: optional ``(B, m)`` bool active sets, e.g. ``previous_result.active`` of
                nearby problems of the same kind; the ``"active"`` backend starts from them (a wrong
                guess costs time, never accuracy), the others ignore them.
        Returns:
            :class:`MPCResult`; ``value`` is V(s) or Q(s, a), ``action`` is pi(s) for V.
        """
        state, action = validate_inputs(state, action, self.config.u_bound, self.dtype, self.device)
        n = state.shape[0]
        if theta is None:
            th = self.theta().unsqueeze(0).expand(n, NUM_PARAMS)
        else:
            th = validate_theta(theta, n, self.dtype, self.device)
        return solve_mpc(th, state, action, self.config, self.backend, self.solver_settings, self.differentiate,
                         warm_start=warm_start)

    def value(self, state, *, theta=None) -> Tensor:
        """V(s): ``(B,)``."""
        return self(state, theta=theta).value

    def q_value(self, state, action, *, theta=None) -> Tensor:
        """Q(s, a): ``(B,)``."""
        return self(state, action, theta=theta).value

    def policy(self, state, *, theta=None) -> Tensor:
        """pi(s) = u_0*: ``(B, 1)``."""
        return self(state, theta=theta).action

    def predict(self, x, u, *, theta: Optional[Tensor] = None) -> Tensor:
        """The model's prediction ``f_theta(x, u) = A x + B u + b``: ``(B, 2)`` for x ``(B, 2)``, u ``(B, 1)``."""
        x, u = validate_inputs(x, u, math.inf, self.dtype, self.device)
        th = self.theta() if theta is None else validate_theta(theta, x.shape[0], self.dtype, self.device)
        return _predict(th, x, u)

    def jacobian(self, state, action=None, *, method: str = "lagrangian", theta: Optional[Tensor] = None):
        """Values and their Jacobian with respect to the flat parameters, per sample.

        Args:
            state: ``(B, 2)``; action: ``(B, 1)`` or None (then V(s)).
            method: ``"lagrangian"`` (dL/dtheta at the primal-dual solution, no backward through
                the solver) or ``"autograd"`` (per-sample parameter copies, one backward through
                the differentiable solution).
            theta: optional ``(p,)`` or ``(B, p)`` parameter override.
        Returns:
            ``(values (B,), J (B, p), result)``.
        """
        from .jacobians import value_jacobian
        state, action = validate_inputs(state, action, self.config.u_bound, self.dtype, self.device)
        n = state.shape[0]
        th = (self.theta().detach().unsqueeze(0).expand(n, NUM_PARAMS) if theta is None
              else validate_theta(theta, n, self.dtype, self.device))
        return value_jacobian(th, state, action, self.config, self.backend, self.solver_settings,
                              method=method, differentiate=self.differentiate)


def solve_mpc(theta: Tensor, state: Tensor, action: Optional[Tensor], config: MPCConfig, backend: str = "active",
              settings: Optional[SolverSettings] = None, differentiate: str = "polish",
              warm_start: Optional[Tensor] = None) -> MPCResult:
    """Pure function behind :class:`ParametricMPC`: solve a batch, no input validation.

    Args:
        theta: ``(n, p)`` one parameter set per problem.
        state: ``(n, 2)``; action: ``(n, 1)`` or None.
        warm_start: ``(n, m)`` bool active-set guess for backend ``"active"`` (ignored by the others).
    Returns:
        :class:`MPCResult`. Differentiable (through the solution) when autograd is enabled and any
        input requires grad.
    """
    needs_grad = torch.is_grad_enabled() and (theta.requires_grad or state.requires_grad
                                               or (action is not None and action.requires_grad))
    qp = build_qp(theta, state, action, config)
    sol = solve(qp, backend, settings, differentiable=needs_grad, native_grad=(differentiate == "native"),
                warm_start=warm_start)
    return mpc_result(qp, sol, config)


def mpc_result(qp: MPCQP, sol: QPSolution, config: MPCConfig) -> MPCResult:
    """Assemble an :class:`MPCResult` (value, first action, trajectories, status) from a QP and its solution."""
    value = qp.objective(sol.u, sol.sigma)
    inputs = qp.inputs(sol.u)
    N = config.horizon
    return MPCResult(value=value, action=inputs[:, 0, :], states=qp.trajectory(sol.u), inputs=inputs,
                     slacks=sol.sigma.reshape(-1, N, 2), status=sol.status, residual=sol.residual,
                     qp=qp, solution=sol)
