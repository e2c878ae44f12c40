"""The safety rollback of the online loop: certified parameters, and a way back to them.

Every ``window`` steps, a run whose state stayed inside the safety box for the whole window (and
that was not cooling down) certifies the theta it had at the window's start; the certified theta
of the cheapest window (lowest mean stage cost) is kept. When the state leaves the box, or the last
100 steps' mean cost exceeds ``cost_factor`` times that best window's, the run's theta goes back to
the kept one, its step lengths are multiplied by ``shrink`` and it does not learn for half a window.
"""
from __future__ import annotations

import math
from typing import Dict, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import Tensor


class SafetyGuard:
    """Rollback state of R runs.

    Args:
        theta: ``(R, p)`` the initial parameters (the first certified candidates).
        box: ``(low (nx,), high (nx,))`` of the safe states, or None for no box.
        window: certification window in steps; cost_factor: the cost trigger (inf disables it);
        shrink: factor on the step lengths at each rollback.
    """

    def __init__(self, theta: Tensor, box: Optional[Tuple[Sequence[float], Sequence[float]]], window: int,
                 cost_factor: float, shrink: float, cost_window: int = 100):
        R = theta.shape[0]
        self.low = None if box is None else torch.tensor(box[0], dtype=torch.float64)
        self.high = None if box is None else torch.tensor(box[1], dtype=torch.float64)
        if box is not None and not bool(torch.isfinite(torch.cat([self.low, self.high])).any()):
            self.low = self.high = None
        self.window, self.cost_factor, self.shrink = int(window), float(cost_factor), float(shrink)
        self.enabled = self.low is not None or math.isfinite(self.cost_factor)
        self.theta_candidate = theta.clone()
        self.theta_best = theta.clone()
        self.best_cost = np.full(R, np.inf)
        self.window_cost = np.zeros(R)
        self.window_ok = np.ones(R, dtype=bool)
        self.cost_ring = np.zeros((R, cost_window))
        self.cost_count = np.zeros(R, dtype=np.int64)
        self.step_scale = torch.ones(R, dtype=torch.float64)
        self.cooldown = np.zeros(R, dtype=np.int64)
        self.rollbacks = np.zeros(R, dtype=np.int64)

    @property
    def frozen(self) -> np.ndarray:
        """``(R,)`` bool: runs that do not learn now (cooling down after a rollback)."""
        return self.cooldown > 0

    def observe(self, t: int, x: Tensor, cost: Tensor, alive: np.ndarray, theta: Tensor) -> Tensor:
        """Take step ``t``'s states ``x (R, nx)`` and costs ``(R,)``; returns theta ``(R, p)``, rolled
        back where a trigger fired."""
        if not self.enabled:
            return theta
        if self.low is not None:
            over = ((x < self.low) | (x > self.high)).any(-1).numpy() | ~torch.isfinite(x).all(-1).numpy()
        else:
            over = ~torch.isfinite(x).all(-1).numpy()
        self.window_ok &= ~over
        c = cost.numpy()
        self.cost_ring[:, t % self.cost_ring.shape[1]] = np.nan_to_num(c, nan=0.0)
        self.cost_count += 1
        full = self.cost_count >= self.cost_ring.shape[1]
        with np.errstate(invalid="ignore"):
            costly = full & (self.cost_ring.mean(1) > self.cost_factor * self.best_cost)
        self.window_cost += np.nan_to_num(c, nan=np.inf)
        self.cooldown = np.maximum(self.cooldown - 1, 0)
        trig = (over | costly) & (self.cooldown == 0) & alive
        if trig.any():
            idx = torch.from_numpy(np.flatnonzero(trig))
            safe = self.theta_best[idx]
            theta = theta.clone()
            theta[idx] = safe.to(theta.device)
            self.theta_candidate[idx] = safe
            self.step_scale[idx] *= self.shrink
            self.cooldown[trig] = self.window // 2
            self.rollbacks += trig.astype(np.int64)
            self.cost_count[trig] = 0
        if t % self.window == 0:
            clean = self.window_ok & (self.cooldown == 0)
            mean_cost = self.window_cost / self.window
            better = torch.from_numpy(clean & (mean_cost < self.best_cost))[:, None]
            self.theta_best = torch.where(better, self.theta_candidate, self.theta_best)
            self.best_cost = np.where(better[:, 0].numpy(), mean_cost, self.best_cost)
            self.window_cost[:] = 0.0
            self.theta_candidate = theta.cpu().clone()
            self.window_ok[:] = True
        return theta

    _ARRAYS = ("best_cost", "window_cost", "window_ok", "cost_ring", "cost_count", "cooldown", "rollbacks")

    def state_dict(self) -> Dict[str, object]:
        sd = {k: torch.from_numpy(getattr(self, k).copy()) for k in self._ARRAYS}
        sd.update(theta_candidate=self.theta_candidate.clone(), theta_best=self.theta_best.clone(),
                  step_scale=self.step_scale.clone())
        return sd

    def load_state_dict(self, sd: Dict[str, object]) -> None:
        for k in self._ARRAYS:
            v = sd[k]
            if not isinstance(v, Tensor) or tuple(v.shape) != getattr(self, k).shape:
                raise ValueError(f"checkpoint guard entry {k!r} does not fit this trainer")
            setattr(self, k, v.numpy().copy())
        for k in ("theta_candidate", "theta_best", "step_scale"):
            v = sd[k]
            if not isinstance(v, Tensor) or v.shape != getattr(self, k).shape:
                raise ValueError(f"checkpoint guard entry {k!r} does not fit this trainer")
            setattr(self, k, v.clone())
