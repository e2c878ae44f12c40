r"""A damped pendulum kept above an angle bound: the nonlinear case study.

State ``x = (phi, w)`` (rad, rad/s), input ``u`` (a normalised torque in [-1, 1]), ``dt = 0.1`` s.
The model the MPC carries is the Euler step of ``phi'' = -a sin(phi) - c phi' + k u + d``::

    phi+ = phi + dt w,    w+ = w + dt (-a sin(phi) - c w + k u + d)

with four learnable coefficients ``p = (a, c, k, d)`` (gravity over length, damping, input gain,
a constant torque): :class:`PendulumModel`, an ``nn.Module`` whose parameters are the model part of
theta. The real plant (:class:`PendulumEnv`) is the same step with the true coefficients
:data:`TRUE_PARAMS` and an i.i.d. torque noise ``U[NOISE_LOW, NOISE_HIGH]`` (zero mean) held over
each step, so the best model in the class is exactly :func:`true_model`.

Why these numbers (as in the paper's plant: the target lies on the boundary of the safe set and a
disturbance pushes out of it):

- stage cost ``phi^2 + 0.1 w^2 + 0.1 u^2 + 100 (violation of phi >= 0, |w| <= 4)``: the target
  ``phi = 0`` is the edge of the safe set ``phi >= 0``;
- the true constant torque ``d = -2`` pushes the pendulum below it (holding ``phi = 0`` takes
  ``u = 0.4``); the noise (``+-0.5``, about 0.05 rad/s per step) makes the bound violated often even
  with a perfect model, so a good controller backs off from it;
- the nominal model knows the physics roughly (10 % off in ``a`` and ``k``) but not the torque
  (``d = 0``): it settles below the bound and pays the slack penalty every step;
- the poor model misjudges the safety constraint outright: half the gravity, twice the gain and
  the torque with the wrong sign (``d = +1``: it expects to be pushed away from the bound).

A run is lost (``terminated``) once ``|phi| > pi`` (the pendulum went over the top) or the state is
not finite; the safety guard rolls a run back outside :data:`SAFETY_BOX`.
"""
from __future__ import annotations

import math
from typing import Dict, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from torch_rlmpc.cases.start import FixedStartPlant
from torch_rlmpc.problem import LinearMPCProblem

DT = 0.1
PARAM_NAMES = ("a", "c", "k", "d")
TRUE_PARAMS = (10.0, 0.3, 5.0, -2.0)
"""The plant's ``(a, c, k, d)``."""
NOISE_LOW, NOISE_HIGH = -0.5, 0.5
DEFAULT_X0 = (0.5, 0.0)
PARAM_BOUNDS = {"x_lb[0]": (0.0, None)}
"""The learned offset of the angle bound may tighten it, never loosen it (``phi >= 0`` is the plant's
own bound): the study's default ``--bounds``, and for ``learn`` ``TrainerConfig(bounds=PARAM_BOUNDS)``.
Without it the parallel strategy's SYSID part, which lies along dQ, moved the offset to -0.21 and the
closed loop sat below the plant's bound (docs/nonlinear.md)."""
SAFETY_BOX = ((-0.6, -6.0), (1.6, 6.0))
"""States beyond which a learning run is rolled back."""
LOST_ANGLE = math.pi

PROBLEM = LinearMPCProblem(nx=2, nu=1, horizon=10, gamma=0.9, state_cost=np.diag([1.0, 0.1]), input_cost=[[0.1]],
                           x_lower=(0.0, -4.0), x_upper=(1.5, 4.0), slack_weight=(100.0, 100.0),
                           u_lower=(-1.0,), u_upper=(1.0,))
"""The fixed data (costs, soft state bounds, input bounds); the model is :class:`PendulumModel`'s."""

SCENARIOS: Dict[str, Sequence[float]] = {
    "nominal": (9.0, 0.3, 4.5, 0.0),
    "poor": (5.0, 0.0, 10.0, 1.0),
}
"""The initial models' ``(a, c, k, d)``."""


class PendulumModel(nn.Module):
    """The pendulum's Euler step with learnable ``p = (a, c, k, d)`` (float64 parameter ``p (4,)``).

    ``forward(x (B, 2), u (B, 1)) -> (B, 2)``.
    """

    affine_in_parameters = True
    """The step is affine in ``(a, c, k, d)``: PEM keeps exact statistics."""

    def __init__(self, params: Sequence[float] = TRUE_PARAMS):
        super().__init__()
        p = torch.as_tensor(params, dtype=torch.float64).reshape(-1)
        if p.shape != (4,) or not bool(torch.isfinite(p).all()):
            raise ValueError(f"params must be 4 finite numbers (a, c, k, d), got {params!r}")
        self.p = nn.Parameter(p.clone())

    def forward(self, x: Tensor, u: Tensor) -> Tensor:
        # one parameter lookup (the SQP calls this per iteration), from _parameters: the same tensor as
        # self.p (also under torch.func.functional_call, which swaps it there) without nn.Module.__getattr__
        a, c, k, d = self._parameters["p"].unbind()
        phi, w = x[:, 0], x[:, 1]
        return torch.stack([phi + DT * w, w + DT * (-a * torch.sin(phi) - c * w + k * u[:, 0] + d)], -1)


def true_model() -> Dict[str, np.ndarray]:
    """The model's true parameter values by name (``learn(..., true_model=true_model())``)."""
    return {"p": np.array(TRUE_PARAMS, dtype=np.float64)}


def initial_model(scenario: str = "nominal") -> PendulumModel:
    """A fresh :class:`PendulumModel` of a scenario; raises ValueError listing the valid names."""
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; valid scenarios: {sorted(SCENARIOS)}")
    return PendulumModel(SCENARIOS[scenario])


def step_true(X: np.ndarray, U: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """The plant's next states ``(k, 2)`` from ``X (k, 2)``, ``U (k, 1)`` and torque noise ``(k,)``."""
    a, c, k, d = TRUE_PARAMS
    phi, w = X[:, 0], X[:, 1]
    return np.stack([phi + DT * w, w + DT * (-a * np.sin(phi) - c * w + k * U[:, 0] + d + noise)], axis=-1)


def stage_cost(X: np.ndarray, U: np.ndarray) -> np.ndarray:
    """``(k,)`` the stage cost of the problem (the MPC's, with the slack weights on the violations)."""
    lo, hi = np.array(PROBLEM.x_lower), np.array(PROBLEM.x_upper)
    viol = (np.maximum(lo - X, 0.0) + np.maximum(X - hi, 0.0)) * np.array(PROBLEM.slack_weight)
    return X[:, 0] ** 2 + 0.1 * X[:, 1] ** 2 + 0.1 * U[:, 0] ** 2 + viol.sum(-1)


class PendulumEnv(FixedStartPlant):
    """The real pendulum as a gymnasium environment.

    Observation: ``(2,)`` float64; action: ``(1,)`` in [-1, 1]; reward ``-stage_cost`` of the state the
    action was applied in (``info["stage_cost"]``). ``terminated`` once ``|phi| > pi`` or not finite.

    Args:
        x0: start state ``(2,)``.
    """

    safety_box = SAFETY_BOX

    DEFAULT_X0 = DEFAULT_X0

    def step(self, action):
        if self._np_random is None:
            raise RuntimeError("call reset() before step()")
        u = np.asarray(action, dtype=np.float64).reshape(-1)
        if u.shape != (1,) or not np.isfinite(u).all() or abs(u[0]) > 1.0 + 1e-12:
            raise ValueError(f"action must be 1 finite number in [-1, 1], got {action!r}")
        noise = np.array([self.np_random.uniform(NOISE_LOW, NOISE_HIGH)])
        X, U = self.state[None], u[None]
        cost = float(stage_cost(X, U)[0])
        self.state = step_true(X, U, noise)[0]
        lost = bool(abs(self.state[0]) > LOST_ANGLE or not np.isfinite(self.state).all())
        return self.state.copy(), -cost, lost, False, {"stage_cost": cost}

    def get_state(self) -> Dict[str, object]:
        """Plain data for a checkpoint: the state and the noise generator's state."""
        return {"state": [float(v) for v in self.state], "rng": self.np_random.bit_generator.state}

    def set_state(self, d: Dict[str, object]) -> None:
        self.state = np.asarray(d["state"], dtype=np.float64)
        self.np_random.bit_generator.state = d["rng"]
