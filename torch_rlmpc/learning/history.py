"""What the online loop records for every run and step, and the moving average used to read it."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional

import numpy as np
import torch
from torch import Tensor

from torch_rlmpc.validation import check_entry_tensor, entry_error

STEP_RECORDS = ("stage_cost", "td_abs", "param_error", "model_residual", "dq_norm", "df_norm", "step_norm",
                "model_fraction")


@dataclass
class History:
    """Per-step records of R runs over T steps (numpy).

    ``stage_cost (R, T)``, ``td_abs (R, T)`` (|delta| of the newest transition, NaN without an update),
    ``param_error (R, T)`` (norm of [A, B, b] minus the true model; NaN when none was given),
    ``model_residual (R, T)`` (RMS of the model's prediction errors over the batch), ``dq_norm``,
    ``df_norm``, ``step_norm (R, T)``, ``states (R, T+1, nx)``, ``actions (R, T, nu)``,
    ``solver_failures (R,)``, ``rejected_steps (R,)``, ``rollbacks (R,)`` (safety rollbacks),
    ``terminated_at (R,)`` (the step at which the run's env terminated, -1 if never; later costs are
    NaN and the state stays put), ``theta (R, p)`` (final), ``model_fraction (R, T)`` (the fraction of
    its model part an applied step kept under the data-consistency safeguard; NaN without one).
    """

    stage_cost: np.ndarray
    td_abs: np.ndarray
    param_error: np.ndarray
    model_residual: np.ndarray
    dq_norm: np.ndarray
    df_norm: np.ndarray
    step_norm: np.ndarray
    states: np.ndarray
    actions: np.ndarray
    solver_failures: np.ndarray
    rejected_steps: np.ndarray
    theta: np.ndarray
    rollbacks: np.ndarray
    terminated_at: np.ndarray
    model_fraction: Optional[np.ndarray] = None


class Recorder:
    """Owns the per-step records of a run batch (appended each step) and their checkpoint form.

    Args:
        x0: ``(R, nx)`` the initial states; nu: the input size (checks a checkpoint's actions; None:
            taken from the checkpoint).
    """

    def __init__(self, x0: np.ndarray, nu: Optional[int] = None):
        self.nu = nu
        # one dict of the step's records per step (each ``(R,)``, actions ``(R, nu)``), read as
        # float64 when stacked: an append is one list append, not one per record
        self.rows: List[Dict[str, np.ndarray]] = []
        self.states: List[np.ndarray] = [np.array(x0, dtype=np.float64)]

    def append(self, values: Dict[str, np.ndarray], state: np.ndarray) -> None:
        """Take one step's records ``values`` (every key of :data:`STEP_RECORDS` and ``actions``; kept
        as given, so not to be changed afterwards) and the state ``(R, nx)`` it led to."""
        self.rows.append(values)
        self.states.append(np.array(state, dtype=np.float64))

    @staticmethod
    def _stacked(key: str, rows, axis: int) -> np.ndarray:
        """The records ``key`` of ``rows`` stacked along ``axis``, as float64."""
        return np.stack([r[key] for r in rows], axis=axis, dtype=np.float64)

    def last(self, key: str, n: int = 1) -> np.ndarray:
        """The last ``n`` records of ``key`` stacked along axis 1: ``(R, n)`` (or ``(R, n, nu)``)."""
        return self._stacked(key, self.rows[-n:], 1)

    def stack(self, key: str, R: int) -> np.ndarray:
        return self._stacked(key, self.rows, 1) if self.rows else np.zeros((R, 0))

    def state_dict(self) -> Dict[str, object]:
        out = {k: torch.from_numpy(self._stacked(k, self.rows, 0)) if self.rows else None
               for k in STEP_RECORDS + ("actions",)}
        out["states"] = torch.from_numpy(np.stack(self.states))
        return out

    @staticmethod
    def check_state(sd, runs: int, nx: int, nu: int, t: Optional[int] = None) -> None:
        """Validate a :meth:`state_dict` of R runs over ``t`` steps (None: as many as its states say):
        each record ``(t, R)`` float64 (None when t is 0), ``actions (t, R, nu)``, ``states (t+1, R, nx)``.
        Raises ValueError naming the entry (``records``, ``records.stage_cost``, ...)."""
        R, f64 = runs, torch.float64
        if not isinstance(sd, dict) or set(sd) != set(STEP_RECORDS) | {"actions", "states"}:
            raise entry_error("records", f"must hold the records {list(STEP_RECORDS) + ['actions', 'states']}")
        if t is None:
            states = sd["states"]
            t = states.shape[0] - 1 if isinstance(states, Tensor) and states.dim() > 0 else 0
        for k in STEP_RECORDS + ("actions",):
            if sd[k] is None and t == 0:
                continue
            check_entry_tensor(f"records.{k}", sd[k], (t, R, nu) if k == "actions" else (t, R), f64)
        check_entry_tensor("records.states", sd["states"], (t + 1, R, nx), f64)

    def load_state_dict(self, sd: Dict[str, object]) -> None:
        """Restore a :meth:`state_dict` of the same runs (checked first: :meth:`check_state`)."""
        R, nx = self.states[0].shape
        nu = self.nu
        if nu is None:
            actions = sd.get("actions") if isinstance(sd, dict) else None
            nu = actions.shape[-1] if isinstance(actions, Tensor) and actions.dim() == 3 else 0
        self.check_state(sd, R, nx, nu)
        keys = STEP_RECORDS + ("actions",)
        t = sd["states"].shape[0] - 1
        columns = {k: sd[k].numpy() for k in keys if sd.get(k) is not None}
        self.rows = [{k: columns[k][i].copy() for k in keys} for i in range(t)]
        self.states = [row.numpy().copy() for row in sd["states"]]


def moving_average(x: np.ndarray, window: int = 100) -> np.ndarray:
    """Trailing mean over the last ``window`` finite entries along the last axis (NaNs ignored)."""
    x = np.asarray(x, dtype=np.float64)
    finite = np.isfinite(x)
    v = np.where(finite, x, 0.0)
    cs = np.cumsum(v, axis=-1)
    cn = np.cumsum(finite, axis=-1)
    cs_lag = np.concatenate([np.zeros_like(cs[..., :window]), cs[..., :-window]], axis=-1)[..., : x.shape[-1]]
    cn_lag = np.concatenate([np.zeros_like(cn[..., :window]), cn[..., :-window]], axis=-1)[..., : x.shape[-1]]
    cnt = cn - cn_lag
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(cnt > 0, (cs - cs_lag) / np.maximum(cnt, 1), np.nan)


def divergence(stage_cost: np.ndarray, cost_limit: float = np.inf, ratio: float = 2.0, window: int = 100):
    """Which runs ended badly: ``(diverged (R,), above_start (R,))`` from ``stage_cost (R, T)``.

    With ``first`` and ``last`` the mean stage cost of a run's first and last ``window`` steps, a
    run has *diverged* when ``last >= cost_limit`` or ``last > ratio * first``, and ended *above its
    start* when ``last > first``. A run whose last window holds no finite cost (it was lost) is
    neither: lost runs are counted on their own.
    """
    ma = moving_average(stage_cost, window)
    T = ma.shape[-1]
    if T == 0:
        none = np.zeros(ma.shape[:-1], dtype=bool)
        return none, none.copy()
    first, last = ma[..., min(window, T) - 1], ma[..., -1]
    with np.errstate(invalid="ignore"):
        return (last >= cost_limit) | (last > ratio * first), last > first
