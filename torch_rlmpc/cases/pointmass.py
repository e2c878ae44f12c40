r"""A point mass in a windy plane: a case study for learned linear MPC beyond the paper's plant.

State ``x = (p_x, p_y, v_x, v_y)`` (nx = 4, metres and m/s), input ``u = (F_x, F_y)`` (nu = 2,
newtons), sampling time ``dt = 0.1`` s, mass ``m = 1`` kg, linear drag ``c = 0.1`` N s/m per axis.

Nominal model (what the controller is told; leap-c's pointmass example)::

    A = [[I, dt I], [0, a I]],   B = [[0], [(1/c)(1 - a) I]],   a = exp(-c dt / m)

i.e. the exact zero-order-hold velocity update of ``m v' = u - c v`` with an Euler position update
(position row of B zero). leap-c writes the velocity gain as ``(m/c)(1 - a)``; the exact gain of
``m v' = u - c v`` is ``(1/c)(1 - a)``, and the two agree at m = 1, which is used here.

Real plant: the same mass and drag, pushed by an *unmodelled* wind force (continuous time)::

    p' = v
    m v' = u - c v + k J (p - p_c) + w + g_t,     J = [[0, -1], [1, 0]]

* a vortex ``k J (p - p_c)``: solid-body rotation about ``p_c`` (counter-clockwise for k > 0),
  linear in position, so the true discrete model stays affine-linear and "the" model error
  ``A_true - A`` is well defined. A rotational field is not conservative: it pumps energy into the
  mass, the open loop is unstable (continuous eigenvalues ``lambda`` with
  ``m lambda^2 + c lambda - i k = 0``: 0.451 +- 0.499i and -0.551 +- 0.499i per second, so the
  unstable mode doubles in about 1.5 s) and the controller has to work against it;
* a mean wind ``w`` (part of the affine term);
* gusts ``g_t ~ U[GUST_LOW, GUST_HIGH]`` per axis, drawn from ``self.np_random`` once per step and
  held over the step, not zero mean (their mean is part of the affine term).

The force ``u + w + g_t - k J p_c`` is constant over a step (zero-order hold), so the exact
discretisation (``scipy.linalg.expm`` of the augmented matrix ``[[Ac, Bc], [0, 0]] dt``) gives::

    x+ = A_true x + B_true (u + w - k J p_c + g_t)
       = A_true x + B_true u + b_true + B_true (g_t - E g),   b_true = B_true (w - k J p_c + E g)

with zero-mean, i.i.d. noise ``B_true (g_t - E g)``: the best affine-linear model is exactly
:func:`true_model`.

Numbers and why:

* soft position box ``[0, 1] x [0, 1]`` (velocities unbounded), target the origin: as in the
  paper's plant the unconstrained optimum (x = 0) lies on the boundary of the box and the wind
  pushes out of it. At the origin the total mean force is
  ``w - k J p_c + E g = (-0.3, -0.3)`` N, so a controller built on the nominal model settles about
  0.1 m outside the box (the saturated LQR of the nominal model: mean position about
  (-0.08, -0.12), outside the box in ~97% of the steps) and pays the slack penalty every step,
  while holding the origin needs only u = (0.3, 0.3) N;
* vortex ``k = 0.5`` N/m about the box centre ``p_c = (0.5, 0.5)``: at most 0.35 N inside the box,
  strong enough that the nominal A is clearly wrong (vortex contribution ``~ k dt |p - p_c|`` m/s
  per step) and the open loop unstable;
* mean wind ``w = (-0.5, 0)`` N and gusts ``U[-0.2, 0.1]`` N per axis (mean -0.05, std 0.087 N,
  about 0.0087 m/s per step in velocity, 0.0004 m in position): the nominal model's RMS one-step
  prediction error is 3-5 times the gusts' effect per coordinate under the nominal LQR with random
  excitation (in position partly its zero position row of B), yet the gusts make the boundary at
  the origin violated often even with a perfect model (the true model's LQR with the feedforward
  that holds the origin: outside the box in ~70% of the steps, at a mean stage cost of 0.73
  against 20 for the nominal LQR), so a good controller has to back off from it. The total wind
  force anywhere in the box is at most 0.95 N per axis, so the bounded force can hold any point
  of the box;
* forces ``|F_i| <= 1`` N: the symmetric, normalised action space gymnasium recommends; from
  ``DEFAULT_X0`` (at rest near the far corner (1, 1), where the wind, (-0.7, 0.2) N there, pushes
  the mass up across the top edge) the bound binds during the first second;
* ``STATE_COST = diag(1, 1, 0.1, 0.1)``, ``INPUT_COST = 0.1 I``, slack weight 100 per position
  (as the paper's 100 per state): one centimetre outside the box costs as much as sitting a metre
  away; horizon 20 (2 s, about the length of the transient from DEFAULT_X0 to the origin);
  discount 0.9 as in the paper (gamma^20 = 0.12: the far end of the plan still counts).

Termination. The mass is lost for good (no admissible input brings it back, whatever the gusts) once
the unstable modal coordinate ``eta = (v_x + i v_y) - lambda_s ((p_x - p_cx) + i (p_y - p_cy))``
(``lambda_s`` the stable root, ``lambda_u`` the unstable one) exceeds :data:`ESCAPE_LIMIT`: with
``z = (p - p_c)`` as a complex number the dynamics read ``m z'' + c z' - i k z = F`` with
``F = u + w + g`` complex, and ``eta' = lambda_u eta + F / m``; since
``|F| <= sqrt(2) u_max + max |w + g| = F_max = 2.14`` N, ``|eta|`` grows for ever once
``Re(lambda_u) |eta| > F_max / m``, i.e. ``|eta| > 4.75`` m/s (at rest: beyond 6.4 m from p_c).
A position limit alone (e.g. |p| > 10) would not be right: a mass far out that flies inward along
the stable mode comes back by itself, and one at rest 7 m out is already lost.
"""
from __future__ import annotations

import copy
import math
from typing import Any, Dict, Optional, Tuple

import gymnasium
import numpy as np
import scipy.linalg
from gymnasium import spaces

NX, NU = 4, 2
DT = 0.1
MASS = 1.0
DRAG = 0.1
VORTEX_STRENGTH = 0.5                       # k, N/m
VORTEX_CENTRE = (0.5, 0.5)                  # p_c, m
MEAN_WIND = (-0.5, 0.0)                     # w, N
GUST_LOW, GUST_HIGH = (-0.2, -0.2), (0.1, 0.1)   # g_t ~ U[GUST_LOW, GUST_HIGH], N, per axis

HORIZON = 20
GAMMA = 0.9
STATE_COST = np.diag([1.0, 1.0, 0.1, 0.1])
INPUT_COST = 0.1 * np.eye(NU)
X_LOWER = np.array([0.0, 0.0, -np.inf, -np.inf])
X_UPPER = np.array([1.0, 1.0, np.inf, np.inf])
SLACK_WEIGHT = np.array([100.0, 100.0, 100.0, 100.0])   # the velocity entries are unused (no bound)
U_LOWER = np.array([-1.0, -1.0])
U_UPPER = np.array([1.0, 1.0])
DEFAULT_X0 = (0.9, 0.9, 0.0, 0.0)

_J = np.array([[0.0, -1.0], [1.0, 0.0]])
_I2, _Z2 = np.eye(2), np.zeros((2, 2))


def _nominal_A(m: float = MASS, c: float = DRAG, dt: float = DT) -> np.ndarray:
    a = math.exp(-c * dt / m)
    return np.block([[_I2, dt * _I2], [_Z2, a * _I2]])


def _nominal_B(m: float = MASS, c: float = DRAG, dt: float = DT) -> np.ndarray:
    a = math.exp(-c * dt / m)
    return np.vstack([_Z2, (1.0 - a) / c * _I2])


def _double_integrator(m: float, dt: float = DT) -> Tuple[np.ndarray, np.ndarray]:
    """Frictionless double integrator of mass m, exact ZOH: ``A (4, 4), B (4, 2)``."""
    return (np.block([[_I2, dt * _I2], [_Z2, _I2]]), np.vstack([0.5 * dt * dt / m * _I2, dt / m * _I2]))


_POOR_A, _POOR_B = _double_integrator(2.0 * MASS)
SCENARIOS: Dict[str, Dict[str, np.ndarray]] = {
    # the drag model of leap-c's example: right mass and drag, no wind
    "nominal": {"A": _nominal_A(), "B": _nominal_B()},
    # no drag and twice the mass: B half the true one, A marginally stable instead of damped
    "poor": {"A": _POOR_A, "B": _POOR_B},
}


def continuous_model() -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The real plant in continuous time without gusts: ``x' = Ac x + Bc (u + f)``.

    Returns:
        ``Ac (4, 4)``, ``Bc (4, 2)`` and the constant wind force ``f = w - k J p_c`` ``(2,)``.
    """
    k, m, c = VORTEX_STRENGTH, MASS, DRAG
    Ac = np.block([[_Z2, _I2], [k / m * _J, -c / m * _I2]])
    Bc = np.vstack([_Z2, _I2 / m])
    f = np.asarray(MEAN_WIND) - k * _J @ np.asarray(VORTEX_CENTRE)
    return Ac, Bc, f


def discretise(Ac: np.ndarray, Bc: np.ndarray, dt: float = DT) -> Tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation: ``expm([[Ac, Bc], [0, 0]] dt) = [[A, B], [0, I]]``.

    Args:
        Ac: ``(nx, nx)``; Bc: ``(nx, nu)``.
    Returns:
        ``A (nx, nx)``, ``B (nx, nu)``.
    """
    nx, nu = Bc.shape
    M = np.zeros((nx + nu, nx + nu))
    M[:nx, :nx], M[:nx, nx:] = Ac, Bc
    E = scipy.linalg.expm(M * dt)
    return E[:nx, :nx].copy(), E[:nx, nx:].copy()


_AC, _BC, _WIND_FORCE = continuous_model()
_A_TRUE, _B_TRUE = discretise(_AC, _BC)
GUST_MEAN = 0.5 * (np.asarray(GUST_LOW) + np.asarray(GUST_HIGH))
_b_TRUE = _B_TRUE @ (_WIND_FORCE + GUST_MEAN)


def true_model() -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The exact affine model of the real plant, ``x+ = A x + B u + b + noise`` (noise zero mean).

    Returns:
        ``A_true (4, 4)``, ``B_true (4, 2)``, ``b_true (4,)`` (b includes the gusts' mean), copies.
    """
    return _A_TRUE.copy(), _B_TRUE.copy(), _b_TRUE.copy()


def _roots() -> Tuple[complex, complex]:
    """The continuous eigenvalues of ``m z'' + c z' - i k z = 0``: (unstable, stable)."""
    r = np.roots([MASS, DRAG, -1j * VORTEX_STRENGTH])
    r = sorted(r, key=lambda z: -z.real)
    return complex(r[0]), complex(r[1])


LAMBDA_UNSTABLE, LAMBDA_STABLE = _roots()
_F_MAX = (math.hypot(float(U_UPPER[0]), float(U_UPPER[1]))
          + max(math.hypot(MEAN_WIND[0] + gx, MEAN_WIND[1] + gy)
                for gx in (GUST_LOW[0], GUST_HIGH[0]) for gy in (GUST_LOW[1], GUST_HIGH[1])))
ESCAPE_LIMIT = _F_MAX / (MASS * LAMBDA_UNSTABLE.real)
"""|eta| (m/s) beyond which the mass is lost whatever the inputs and gusts (see the module docstring)."""


def unstable_mode(x: np.ndarray) -> complex:
    """The unstable modal coordinate ``eta`` (complex, m/s) of a state ``x (4,)``."""
    z = complex(x[0] - VORTEX_CENTRE[0], x[1] - VORTEX_CENTRE[1])
    return complex(x[2], x[3]) - LAMBDA_STABLE * z


def stage_cost(x: np.ndarray, u: np.ndarray) -> float:
    """``x'Qx + u'Ru + w' (max(0, x_lower - x) + max(0, x - x_upper))`` over the finite bounds.

    Args:
        x: ``(4,)``; u: ``(2,)``.
    """
    x = np.asarray(x, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    lo_f, hi_f = np.isfinite(X_LOWER), np.isfinite(X_UPPER)
    viol = (SLACK_WEIGHT[lo_f] * np.maximum(0.0, X_LOWER[lo_f] - x[lo_f])).sum() \
        + (SLACK_WEIGHT[hi_f] * np.maximum(0.0, x[hi_f] - X_UPPER[hi_f])).sum()
    return float(x @ STATE_COST @ x + u @ INPUT_COST @ u + viol)


def problem_kwargs() -> dict:
    """Keyword arguments of the case study's MPC problem (numpy arrays, float64 copies)."""
    return dict(nx=NX, nu=NU, horizon=HORIZON, gamma=GAMMA, state_cost=STATE_COST.copy(),
                input_cost=INPUT_COST.copy(), x_lower=X_LOWER.copy(), x_upper=X_UPPER.copy(),
                slack_weight=SLACK_WEIGHT.copy(), u_lower=U_LOWER.copy(), u_upper=U_UPPER.copy())


def _check_state_vector(x: Any, name: str) -> np.ndarray:
    try:
        arr = np.array(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {NX} finite numbers, got {x!r}") from None
    if arr.shape != (NX,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be {NX} finite numbers, got {x!r}")
    return arr


class PointMassEnv(gymnasium.Env):
    """The real point mass in the wind (see the module docstring), one plant.

    Args:
        x0: the state ``(4,)`` every ``reset`` starts from.

    Observations are the full state ``(4,)`` float64; actions the force ``(2,)`` float64 in
    ``[U_LOWER, U_UPPER]``; reward ``-stage_cost(x, u)`` of the state the force was applied in.
    """

    metadata = {"render_modes": []}

    def __init__(self, x0=DEFAULT_X0):
        super().__init__()
        self.x0 = _check_state_vector(x0, "x0")
        self.observation_space = spaces.Box(-np.inf, np.inf, (NX,), np.float64)
        self.action_space = spaces.Box(U_LOWER.copy(), U_UPPER.copy(), (NU,), np.float64)
        # a rollback box, not a proven recoverable set: 0.5 m beyond the soft box, |v| <= 1.5 m/s.
        # Working controllers stay well inside (the saturated nominal LQR from DEFAULT_X0: p in
        # [-0.15, 0.9], |v| <= 0.8), and |eta| <= 0.63 ESCAPE_LIMIT on all of it (|eta| is convex,
        # so its maximum is at a vertex), so a diverging run leaves it before it is provably lost;
        # the saturated LQR of the true model recovers from ~95% of uniformly drawn states in it
        self.safety_box = ((-0.5, -0.5, -1.5, -1.5), (1.5, 1.5, 1.5, 1.5))
        self._x: Optional[np.ndarray] = None

    def true_model(self) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """See :func:`true_model`: ``A (4, 4), B (4, 2), b (4,)``."""
        return true_model()

    def reset(self, seed: Optional[int] = None, options: Optional[dict] = None):
        """Back to x0; a seed reseeds ``self.np_random`` (the gusts). Returns ``(obs (4,), {})``."""
        super().reset(seed=seed)
        self._x = self.x0.copy()
        return self._x.copy(), {}

    def _check_action(self, action: Any) -> np.ndarray:
        msg = (f"action must be a finite float array of shape ({NU},) with each force in "
               f"[{U_LOWER[0]:g}, {U_UPPER[0]:g}] N")
        try:
            u = np.array(action, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"{msg}, got {action!r}") from None
        if u.shape != (NU,) or not np.all(np.isfinite(u)) \
                or np.any(u < U_LOWER - 1e-12) or np.any(u > U_UPPER + 1e-12):
            raise ValueError(f"{msg}, got {action!r}")
        return np.clip(u, U_LOWER, U_UPPER)

    def step(self, action):
        """Apply the force ``action (2,)`` for one step.

        Returns:
            ``(obs (4,), reward, terminated, truncated, {"stage_cost": c})``; ``terminated`` when the
            new state is not finite or lost for good (``|unstable_mode(x)| > ESCAPE_LIMIT``).
        """
        if self._x is None:
            raise RuntimeError("call reset() before step()")
        u = self._check_action(action)
        x = self._x
        cost = stage_cost(x, u)
        gust = self.np_random.uniform(GUST_LOW, GUST_HIGH)
        x_next = _A_TRUE @ x + _B_TRUE @ (u + _WIND_FORCE + gust)
        self._x = x_next
        terminated = bool(not np.all(np.isfinite(x_next)) or abs(unstable_mode(x_next)) > ESCAPE_LIMIT)
        return x_next.copy(), -cost, terminated, False, {"stage_cost": cost}

    def get_state(self) -> Dict[str, Any]:
        """Plain-type snapshot (state, start state, gust generator) for checkpoints."""
        return {"x": None if self._x is None else [float(v) for v in self._x],
                "x0": [float(v) for v in self.x0],
                "rng": copy.deepcopy(self.np_random.bit_generator.state)}

    def set_state(self, state: Dict[str, Any]) -> None:
        """Restore a :meth:`get_state` snapshot; the run then continues bit for bit."""
        missing = {"x", "x0", "rng"} - set(state)
        if missing:
            raise ValueError(f"state lacks {sorted(missing)}")
        rng_state = copy.deepcopy(state["rng"])
        name = rng_state.get("bit_generator") if isinstance(rng_state, dict) else None
        if name not in ("PCG64", "PCG64DXSM", "MT19937", "Philox", "SFC64"):
            raise ValueError(f"state['rng'] must be a numpy bit_generator.state dict, got {name!r}")
        bit_gen = getattr(np.random, name)()
        bit_gen.state = rng_state
        self.x0 = _check_state_vector(state["x0"], "state['x0']")
        self._x = None if state["x"] is None else np.array(state["x"], dtype=np.float64)
        self._np_random = np.random.Generator(bit_gen)
