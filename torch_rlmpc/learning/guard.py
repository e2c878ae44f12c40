"""The safety rollback of the online loop: certified parameters, and a way back to them.

Every ``window`` steps, a run whose state stayed inside the safety box for the whole window (and
that was not cooling down) certifies the theta it had at the window's start; the certified theta
of the cheapest window (lowest mean stage cost) is kept. When the state leaves the box, or the last
100 steps' mean cost exceeds ``cost_factor`` times that best window's, the run's theta goes back to
the kept one, its step lengths are multiplied by ``shrink`` and it does not learn for half a window.

With ``measure_target`` (the trainer's ``safeguard="consistent"``), that half window is also the
rollback target's own evaluation: its theta is frozen then, so the mean cost over it is the cost of
the target itself, and it replaces the best window's cost as the reference of the cost trigger. A
window's cost otherwise comes from the thetas learned during it (and the first window's from the
start's transient), so a target certified by a lucky window could trigger rollback after rollback,
halving the step each time, until the run stopped learning at a theta that was never cheap.
"""
from __future__ import annotations

import contextlib
import math
from typing import Dict, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import Tensor

from torch_rlmpc.validation import check_entry_dict, check_entry_tensor, entry_error


_MAX = np.finfo(np.float64).max
_NULL = contextlib.nullcontext()
_any = np.logical_or.reduce
"""``_any(mask (R,))``: whether any entry is True (one call)."""


def _nan_to_num(c: np.ndarray, nan: float) -> np.ndarray:
    """``np.nan_to_num(c, nan=nan)`` of a float64 array ``(R,)`` (a new array): NaN to ``nan``, +-inf to
    the largest finite float of its sign, in three ufuncs."""
    return np.where(np.isnan(c), nan, np.minimum(np.maximum(c, -_MAX), _MAX))


class SafetyGuard:
    """Rollback state of R runs.

    Args:
        theta: ``(R, p)`` the initial parameters (the first certified candidates).
        box: ``(low (nx,), high (nx,))`` of the safe states, or None for no box.
        window: certification window in steps; cost_factor: the cost trigger (inf disables it);
        shrink: factor on the step lengths at each rollback.
        measure_target: after a rollback, the cost trigger's reference becomes the rolled-back theta's
            own mean cost over its frozen half window (see the module doc).
    """

    def __init__(self, theta: Tensor, box: Optional[Tuple[Sequence[float], Sequence[float]]], window: int,
                 cost_factor: float, shrink: float, cost_window: int = 100, measure_target: bool = False):
        R = theta.shape[0]
        self.low = None if box is None else np.array(box[0], dtype=np.float64)
        self.high = None if box is None else np.array(box[1], dtype=np.float64)
        if box is not None and not _any(np.isfinite(np.concatenate([self.low, self.high]))):
            self.low = self.high = None
        self.window, self.cost_factor, self.shrink = int(window), float(cost_factor), float(shrink)
        self.enabled = self.low is not None or math.isfinite(self.cost_factor)
        self._quiet_limit = 0.0 < self.cost_factor < math.inf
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
        self.measure_target = bool(measure_target)
        self.target_cost = np.zeros(R)           # the frozen target's cost summed over its cooldown
        self.target_count = np.zeros(R, dtype=np.int64)

    @property
    def frozen(self) -> np.ndarray:
        """``(R,)`` bool: runs that do not learn now (cooling down after a rollback)."""
        return self.cooldown > 0

    def observe(self, t: int, x: Tensor, cost: Tensor, alive: np.ndarray, theta: Tensor) -> Tensor:
        """Take step ``t``'s states ``x (R, nx)`` and costs ``(R,)``; returns theta ``(R, p)``, rolled
        back where a trigger fired."""
        if not self.enabled:
            return theta
        xn = x.numpy()                                  # (CPU states: numpy's comparisons, the same bools)
        if self.low is not None:
            over = _any((xn < self.low) | (xn > self.high) | ~np.isfinite(xn), -1)
        else:
            over = ~np.logical_and.reduce(np.isfinite(xn), -1)
        self.window_ok &= ~over
        c = cost.numpy()
        c_inf = _nan_to_num(c, np.inf)               # a lost cost counts as infinite
        if self.measure_target:
            cooling = self.cooldown > 0
            self.target_cost += np.where(cooling, c_inf, 0.0)
            self.target_count += cooling
            ends = cooling & (self.cooldown == 1)            # the target's evaluation is complete
            if _any(ends):
                with np.errstate(invalid="ignore"):
                    self.best_cost = np.where(ends, self.target_cost / np.maximum(self.target_count, 1), self.best_cost)
                self.target_cost[ends], self.target_count[ends] = 0.0, 0
        n = self.cost_ring.shape[1]
        self.cost_ring[:, t % n] = _nan_to_num(c, 0.0)
        self.cost_count += 1
        full = self.cost_count >= n
        # (inf * 0 is possible only for a cost factor of 0 or inf: only then the errstate's context)
        with _NULL if self._quiet_limit else np.errstate(invalid="ignore"):
            limit = self.cost_factor * self.best_cost
        costly = full & (np.add.reduce(self.cost_ring, 1) / n > limit)
        self.window_cost += c_inf
        self.cooldown = np.maximum(self.cooldown - 1, 0)
        trig = (over | costly) & (self.cooldown == 0) & alive
        if _any(trig):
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

    _ARRAYS = ("best_cost", "window_cost", "window_ok", "cost_ring", "cost_count", "cooldown", "rollbacks",
               "target_cost", "target_count")

    def state_dict(self) -> Dict[str, object]:
        sd = {k: torch.from_numpy(getattr(self, k).copy()) for k in self._ARRAYS}
        sd.update(theta_candidate=self.theta_candidate.clone(), theta_best=self.theta_best.clone(),
                  step_scale=self.step_scale.clone())
        return sd

    @staticmethod
    def check_state(sd, runs: int, num_params: int, window: Optional[int] = None) -> None:
        """Validate a :meth:`state_dict` of R runs with p parameters (``window``: the cost ring's
        length, None: any). Raises ValueError naming the entry (``guard.best_cost``, ...)."""
        R, p, f64 = runs, num_params, torch.float64
        g = check_entry_dict("guard", sd)
        for k, dt in (("best_cost", f64), ("window_cost", f64), ("window_ok", torch.bool), ("cost_count", torch.int64),
                      ("cooldown", torch.int64), ("rollbacks", torch.int64), ("target_cost", f64),
                      ("target_count", torch.int64)):
            check_entry_tensor(f"guard.{k}", g.get(k), (R,), dt)
        ring = g.get("cost_ring")
        if (not isinstance(ring, Tensor) or ring.dim() != 2 or ring.shape[0] != R or ring.dtype != f64
                or (window is not None and ring.shape[1] != window)):
            raise entry_error("guard.cost_ring", f"must be a float64 tensor of shape ({R}, "
                                                 f"{'window' if window is None else window})")
        for k in ("cost_count", "cooldown", "rollbacks", "target_count"):
            if bool((g[k] < 0).any()):
                raise entry_error(f"guard.{k}", "holds negative values")
        check_entry_tensor("guard.theta_candidate", g.get("theta_candidate"), (R, p), f64, finite=True)
        check_entry_tensor("guard.theta_best", g.get("theta_best"), (R, p), f64, finite=True)
        check_entry_tensor("guard.step_scale", g.get("step_scale"), (R,), f64, finite=True)
        if bool(((g["step_scale"] <= 0) | (g["step_scale"] > 1)).any()):
            raise entry_error("guard.step_scale", "must lie in (0, 1]")

    def load_state_dict(self, sd: Dict[str, object]) -> None:
        """Restore a :meth:`state_dict` of a guard of the same sizes (checked first: :meth:`check_state`)."""
        self.check_state(sd, *self.theta_best.shape, window=self.cost_ring.shape[1])
        for k in self._ARRAYS:
            setattr(self, k, sd[k].numpy().copy())
        for k in ("theta_candidate", "theta_best", "step_scale"):
            setattr(self, k, sd[k].clone())
