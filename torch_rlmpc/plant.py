"""The real process of the paper's study and its baseline stage cost, for a batch of independent plants.

    x+ = [[0.9, 0.35], [0, 1.1]] x + [0.0813; 0.2] u + [e; 0],   e ~ U[-0.1, 0]  (one draw per step)
    Lbar(x, u) = ||x||^2 + 0.5 ||u||^2 + w^T max(0, h(x)),   h(x) <= 0  <=>  [0; -1] <= x <= [1; 1]

Gymnasium-style ``reset(seed=...)`` / ``step(u)``, vectorised over R plants (one per learning run),
each with its own ``numpy.random.Generator``, so plant ``r`` of a batch produces exactly the same
trajectory as a single plant seeded with the same seed. ``step`` returns a *cost* (to minimise),
not a reward.
"""
from __future__ import annotations

import math

from typing import Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import Tensor

TRUE_A = ((0.9, 0.35), (0.0, 1.1))
TRUE_B = ((0.0813,), (0.2,))
DISTURBANCE_LOW, DISTURBANCE_HIGH = -0.1, 0.0
TRUE_b = (0.5 * (DISTURBANCE_LOW + DISTURBANCE_HIGH), 0.0)  # the disturbance's mean: the best affine model term
X_LOWER, X_UPPER = (0.0, -1.0), (1.0, 1.0)
DEFAULT_X0 = (0.0, 0.15)


def stage_cost(x: Tensor, u: Tensor, slack_weight: Sequence[float] = (100.0, 100.0),
               x_lower: Sequence[float] = X_LOWER, x_upper: Sequence[float] = X_UPPER) -> Tensor:
    """Baseline stage cost Lbar, ``(R,)``, for x ``(R, 2)`` and u ``(R, 1)``."""
    w = x.new_tensor(slack_weight)
    lo, hi = x.new_tensor(x_lower), x.new_tensor(x_upper)
    viol = torch.clamp(lo - x, min=0.0) + torch.clamp(x - hi, min=0.0)
    return (x * x).sum(-1) + 0.5 * (u * u).sum(-1) + (viol * w).sum(-1)


def true_model_params(dtype=torch.float64) -> Tuple[Tensor, Tensor, Tensor]:
    """The true (A, B, b) the MPC's model should identify: ``(2, 2), (2, 1), (2,)``; b is E[disturbance]."""
    return (torch.tensor(TRUE_A, dtype=dtype), torch.tensor(TRUE_B, dtype=dtype), torch.tensor(TRUE_b, dtype=dtype))


class LinearPlant:
    """R independent copies of the paper's real process.

    Args:
        num_plants: R.
        x0: start state ``(2,)`` (the paper gives none; [0, 0.15] as in a peer implementation).
        u_bound: the hard input bound; ``step`` rejects inputs outside [-u_bound, u_bound].
        dtype: dtype of returned tensors.
    """

    def __init__(self, num_plants: int = 1, x0: Sequence[float] = DEFAULT_X0, u_bound: float = 1.0,
                 slack_weight: Sequence[float] = (100.0, 100.0), dtype=torch.float64):
        if int(num_plants) != num_plants or num_plants < 1:
            raise ValueError(f"num_plants must be a positive integer, got {num_plants!r}")
        x0 = np.asarray(x0, dtype=np.float64)
        if x0.shape != (2,) or not np.all(np.isfinite(x0)):
            raise ValueError(f"x0 must be 2 finite numbers, got {x0!r}")
        self.num_plants = int(num_plants)
        self.x0 = x0
        self.u_bound = float(u_bound)
        self.slack_weight = tuple(slack_weight)
        self.dtype = dtype
        self.A = torch.tensor(TRUE_A, dtype=dtype)
        self.B = torch.tensor(TRUE_B, dtype=dtype)
        self.rngs = None
        self.state: Optional[Tensor] = None
        # x_2 evolves on its own (A[1, 0] = 0, no disturbance): x_2+ = a22 x_2 + b2 u with a22 > 1,
        # so once |x_2| > u_bound |b2| / (a22 - 1) every admissible input makes |x_2| grow
        a22, a21, b2 = float(TRUE_A[1][1]), float(TRUE_A[1][0]), float(TRUE_B[1][0])
        self.escape_limit = (self.u_bound * abs(b2) / (a22 - 1.0)) if (a21 == 0.0 and a22 > 1.0) else math.inf
        """|x_2| beyond which the state is lost for good (2.0 for the paper's plant); ``step`` reports it
        as ``terminated``."""

    def reset(self, seed: Union[int, Sequence[int], None] = None, options=None) -> Tuple[Tensor, dict]:
        """Reset every plant to x0 and (re)seed its disturbance generator.

        Args:
            seed: one int per plant (a sequence of length R), or one int for all (plant r then gets
                ``seed + r``), or None (fresh entropy).
        Returns:
            ``(state (R, 2), info)``.
        """
        R = self.num_plants
        if seed is None:
            seeds = [None] * R
        elif np.ndim(seed) == 0:
            seeds = [int(seed) + r for r in range(R)]
        else:
            seeds = [int(s) for s in seed]
            if len(seeds) != R:
                raise ValueError(f"seed must give one seed per plant ({R}), got {len(seeds)}")
        self.rngs = [np.random.default_rng(s) for s in seeds]
        self.state = torch.as_tensor(np.tile(self.x0, (R, 1)), dtype=self.dtype)
        return self.state.clone(), {}

    def get_rng_state(self):
        """The disturbance generators' states (for checkpoints)."""
        return [g.bit_generator.state for g in self.rngs]

    def set_rng_state(self, states) -> None:
        for g, s in zip(self.rngs, states):
            g.bit_generator.state = s

    def step(self, u: Tensor) -> Tuple[Tensor, Tensor, Tensor, Tensor, dict]:
        """Apply inputs and advance every plant one step.

        Args:
            u: ``(R, 1)`` inputs in [-u_bound, u_bound].
        Returns:
            ``(next_state (R, 2), cost (R,), terminated (R,), truncated (R,), info)`` where cost is
            Lbar(x, u) of the state the input was applied in, ``terminated`` marks next states that
            cannot be brought back (``|x_2| > escape_limit``, or not finite) and ``info["disturbance"]``
            is ``(R,)``.
        """
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        R = self.num_plants
        if not isinstance(u, Tensor):
            u = torch.as_tensor(np.asarray(u, dtype=np.float64))
        u = u.to(self.dtype)
        if u.shape != (R, 1):
            raise ValueError(f"u must have shape ({R}, 1), got {tuple(u.shape)}")
        if not bool(torch.isfinite(u).all()):
            raise ValueError("u contains NaN or inf")
        if float(u.abs().max()) > self.u_bound + 1e-12:
            raise ValueError(f"u must lie in [-{self.u_bound:g}, {self.u_bound:g}], got |u| = {float(u.abs().max()):g}")
        x = self.state
        cost = stage_cost(x, u, self.slack_weight)
        e = torch.tensor([g.uniform(DISTURBANCE_LOW, DISTURBANCE_HIGH) for g in self.rngs], dtype=self.dtype)
        x_next = x @ self.A.T + u @ self.B.T
        x_next = x_next + torch.stack([e, torch.zeros_like(e)], dim=-1)
        self.state = x_next
        terminated = (x_next[:, 1].abs() > self.escape_limit) | ~torch.isfinite(x_next).all(-1)
        return x_next.clone(), cost, terminated, torch.zeros(R, dtype=torch.bool), {"disturbance": e}
