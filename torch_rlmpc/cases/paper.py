"""The paper's case study as one preset: its MPC problem, real plant, initial models and safety box.

Martinsen, Lekkas and Gros, *Combining system identification with reinforcement learning-based MPC*
(IFAC 2020), section 4. Nothing else in the library knows these numbers.

Real process and baseline stage cost::

    x+ = [[0.9, 0.35], [0, 1.1]] x + [0.0813; 0.2] u + [e; 0],   e ~ U[-0.1, 0]  (one draw per step)
    Lbar(x, u) = ||x||^2 + 0.5 ||u||^2 + w' max(0, h(x)),   h(x) <= 0  <=>  [0; -1] <= x <= [1; 1],  w = [100, 100]

MPC: N = 10, gamma = 0.9, the same stage cost (Q = I, R = 0.5), soft state bounds [0, -1] <= x <= [1, 1]
with slack weight 100, hard input bounds |u| <= 1. Initial models: ``nominal`` ``A = [[1, 0.25], [0, 1]],
B = [0.0312; 0.25]`` and ``poor`` (a double integrator) ``A = [[1, 1], [0, 1]], B = [0; 1]``; b = 0, S
from the DARE, the other parameters 0. The best affine model is the true (A, B) with ``b = [E e, 0] =
[-0.05, 0]``. The paper gives no start state; ``x0 = [0, 0.15]`` as in a peer implementation.

:data:`PARAM_BOUNDS` is the sign of the input gain that this plant makes obvious (pushing harder moves
both states up): the study's default ``--bounds``, and for ``learn`` ``TrainerConfig(bounds=PARAM_BOUNDS)``.
"""
from __future__ import annotations

import math
from typing import Dict, List, Tuple

import numpy as np

from torch_rlmpc import presets
from torch_rlmpc.cases.start import FixedStartPlant
from torch_rlmpc.problem import LinearMPCProblem

TRUE_A = np.array([[0.9, 0.35], [0.0, 1.1]])
TRUE_B = np.array([[0.0813], [0.2]])
DISTURBANCE_LOW, DISTURBANCE_HIGH = -0.1, 0.0
TRUE_b = np.array([0.5 * (DISTURBANCE_LOW + DISTURBANCE_HIGH), 0.0])
DEFAULT_X0 = (0.0, 0.15)
PARAM_BOUNDS = {"B": (0.0, None)}
"""Parameter bounds a user of this plant knows: the input gain B is non-negative (the true B is
[0.0813; 0.2]; both initial models satisfy it, the poor one at its bound)."""
SAFETY_BOX = ((-math.inf, -1.1), (1.7, 1.1))
"""States beyond which a learning run is rolled back (the measured edge of healthy runs: x_2 is the
open-loop unstable mode, eigenvalue 1.1, and lost runs drift to x_1 ~ 2 first; x_1 below its bound
comes from the disturbance and recovers by itself, so it is not guarded)."""
ESCAPE_LIMIT = 2.0
"""|x_2| beyond which no admissible input brings the plant back (x_2+ = 1.1 x_2 + 0.2 u, |u| <= 1)."""

PROBLEM = LinearMPCProblem(nx=2, nu=1, horizon=10, gamma=0.9, state_cost=np.eye(2), input_cost=[[0.5]],
                           x_lower=(0.0, -1.0), x_upper=(1.0, 1.0), slack_weight=(100.0, 100.0),
                           u_lower=(-1.0,), u_upper=(1.0,))
# the stage cost's constants (2,), made once; _ALL(mask, axis): every entry True along axis, one call
_X_LOWER, _X_UPPER, _SLACK_WEIGHT = (np.array(v) for v in (PROBLEM.x_lower, PROBLEM.x_upper, PROBLEM.slack_weight))
_ALL = np.logical_and.reduce

SCENARIOS: Dict[str, Dict[str, np.ndarray]] = {
    "nominal": {"A": np.array([[1.0, 0.25], [0.0, 1.0]]), "B": np.array([[0.0312], [0.25]])},
    "poor": {"A": np.array([[1.0, 1.0], [0.0, 1.0]]), "B": np.array([[0.0], [1.0]])},
}

presets.register("paper", PROBLEM, SCENARIOS)


def true_model() -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The (A (2, 2), B (2, 1), b (2,)) the MPC's model should identify (b is E[disturbance])."""
    return TRUE_A.copy(), TRUE_B.copy(), TRUE_b.copy()


def initial_model(scenario: str = "nominal") -> Dict[str, np.ndarray]:
    """The initial (A, B) of a scenario (copies); raises ValueError listing the valid names."""
    try:
        return {k: v.copy() for k, v in SCENARIOS[scenario].items()}
    except (KeyError, TypeError):
        raise ValueError(f"unknown scenario {scenario!r}; valid scenarios: {sorted(SCENARIOS)}") from None


def _actions_ok(U: np.ndarray) -> np.ndarray:
    """``(R,)`` bool: each action of ``U (R, 1)`` is finite and in [-1, 1] (to rounding)."""
    return np.isfinite(U).all(-1) & (np.abs(U[:, 0]) <= 1.0 + 1e-12)


class PaperPlant(FixedStartPlant):
    """The paper's real process as a gymnasium environment.

    Observation: the state ``(2,)`` float64; action: ``(1,)`` in [-1, 1]; reward: ``-Lbar(x, u)`` of
    the state the action was applied in (``info["stage_cost"]`` holds Lbar). ``terminated`` once
    ``|x_2| > 2`` (the plant is then lost for good) or the state is not finite.

    Args:
        x0: start state ``(2,)``.
    """

    problem = PROBLEM
    safety_box = SAFETY_BOX

    DEFAULT_X0 = DEFAULT_X0

    def _check_action(self, action) -> np.ndarray:
        try:
            u = np.asarray(action, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise ValueError(f"action must be 1 number in [-1, 1], got {action!r}") from None
        if u.shape != (1,) or not _actions_ok(u[None])[0]:
            raise ValueError(f"action must be 1 finite number in [-1, 1], got {action!r}")
        return u

    def step(self, action):
        if self._np_random is None:
            raise RuntimeError("call reset() before step()")
        u = self._check_action(action)
        e = np.array([self.np_random.uniform(DISTURBANCE_LOW, DISTURBANCE_HIGH)])
        X2, cost = _dynamics(self.state[None], u[None], e)
        self.state = X2[0]
        return self.state.copy(), -float(cost[0]), bool(_lost(X2)[0]), False, {"stage_cost": float(cost[0])}

    @staticmethod
    def step_batch(envs: List["PaperPlant"], actions: np.ndarray):
        """Advance many plants at once (the trainer's fast path): the same numbers as stepping each.

        Args:
            actions: ``(R, 1)``. Returns ``(next (R, 2), cost (R,), terminated (R,))``.
        """
        X = np.array([env.state for env in envs])
        U = np.asarray(actions, dtype=np.float64).reshape(len(envs), 1)
        # every action finite and in [-1, 1]: one vectorised check; else the plant-by-plant checks, in
        # their order, raise the first error
        if not (all(env._np_random is not None for env in envs) and _ALL(_actions_ok(U), None)):
            for env, u in zip(envs, U):
                if env._np_random is None:
                    raise RuntimeError("call reset() before step()")
                env._check_action(u)
        e = np.array([env.np_random.uniform(DISTURBANCE_LOW, DISTURBANCE_HIGH) for env in envs])
        X2, cost = _dynamics(X, U, e)
        for env, x in zip(envs, X2):
            env.state = x.copy()
        return X2, cost, _lost(X2)

    def get_state(self) -> Dict[str, object]:
        """Plain data for a checkpoint: the state and the disturbance generator's state."""
        return {"state": [float(v) for v in self.state], "rng": self.np_random.bit_generator.state}

    def set_state(self, d: Dict[str, object]) -> None:
        self.state = np.asarray(d["state"], dtype=np.float64)
        self.np_random.bit_generator.state = d["rng"]


def _dynamics(X: np.ndarray, U: np.ndarray, e: np.ndarray):
    """Next states ``(k, 2)`` and stage costs ``(k,)`` of k plants, elementwise so that one plant and a
    batch round the same way."""
    (a11, a12), (a21, a22) = TRUE_A
    b1, b2 = TRUE_B[:, 0]
    x1, x2, u = X[:, 0], X[:, 1], U[:, 0]
    X2 = np.empty((x1.shape[0], 2))
    X2[:, 0] = a11 * x1 + a12 * x2 + b1 * u + e
    X2[:, 1] = a21 * x1 + a22 * x2 + b2 * u
    return X2, _stage_cost(X, U)


def _stage_cost(X: np.ndarray, U: np.ndarray) -> np.ndarray:
    viol = (np.maximum(_X_LOWER - X, 0.0) + np.maximum(X - _X_UPPER, 0.0)) * _SLACK_WEIGHT
    x1, x2 = X[:, 0], X[:, 1]
    return x1 * x1 + x2 * x2 + 0.5 * U[:, 0] * U[:, 0] + viol[:, 0] + viol[:, 1]


def _lost(X: np.ndarray) -> np.ndarray:
    return (np.abs(X[:, 1]) > ESCAPE_LIMIT) | ~_ALL(np.isfinite(X), -1)
