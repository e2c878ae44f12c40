"""A gymnasium plant with state ``(2,)``, input ``(1,)`` in [-1, 1], that starts every episode at a
fixed state: the shared part of the paper's plant and the pendulum (their ``step`` is their own)."""
from __future__ import annotations

from typing import Optional, Sequence

import gymnasium
import numpy as np


class FixedStartPlant(gymnasium.Env):
    """``__init__(x0)`` checks the start state ``(2,)`` (None: the class's ``DEFAULT_X0``); ``reset``
    returns to it.

    Subclasses set ``DEFAULT_X0`` (their default start) and write ``step``.
    """

    metadata = {"render_modes": []}
    DEFAULT_X0: Sequence[float] = (0.0, 0.0)

    def __init__(self, x0: Optional[Sequence[float]] = None):
        x0 = np.asarray(self.DEFAULT_X0 if x0 is None else x0, dtype=np.float64)
        if x0.shape != (2,) or not np.isfinite(x0).all():
            raise ValueError(f"x0 must be 2 finite numbers, got {x0!r}")
        self.x0 = x0
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float64)
        self.state = x0.copy()

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = self.x0.copy()
        return self.state.copy(), {}
