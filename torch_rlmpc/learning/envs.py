"""Plants as gymnasium environments, stepped together: one environment per learning run.

:class:`PlantBatch` is what the trainer talks to. It wraps a list of ``gymnasium.Env`` (or a
``gymnasium.vector.SyncVectorEnv``'s environments): ``reset`` seeds each, ``step`` applies one
action per run and returns the next states, the stage costs (``info["stage_cost"]`` when the env
gives it, else ``-reward``) and ``terminated``. A run whose env has terminated is not stepped
again: its state stays where it ended and its cost is NaN. ``truncated`` is ignored (an online
learning run has no episodes). Environments of one type that provide a static
``step_batch(envs, actions)`` (the paper's plant does) are stepped in one vectorised call, with the
same numbers as stepping them one by one.

The boundary with the user's env is checked on every ``reset`` and ``step``, each error one line
naming the env (its index r in the list), the step (1 for the first ``step`` after ``reset``) and
the value:

- ``reset`` must return ``(obs, info)`` and ``step`` the 5-tuple ``(obs, reward, terminated,
  truncated, info)`` of the gymnasium API (an old-gym 4-tuple is refused, TypeError); ``info`` a dict;
- an observation must hold ``nx`` real numbers, shape ``(nx,)`` exactly (a list, an integer array or
  a float32 array is converted to float64; None, strings, complex and booleans are refused, TypeError;
  another shape, ValueError);
- the cost (``info["stage_cost"]`` or ``-reward``) must be one real number (TypeError otherwise);
- **non-finite values are errors** (ValueError naming env, step and value): a NaN or infinite
  observation from ``reset``, and a NaN or infinite observation or cost from a ``step`` that does
  not terminate the env. The run cannot go on meaningfully from such a state (the MPC cannot be
  solved at it, and a NaN cost poisons the TD errors and the guard's cost windows), and a quiet
  count would let a study's averages absorb it. On the step that *terminates* the env (e.g. a plant
  that ends once its state overflows) a non-finite observation or cost is accepted: the run ends
  there and is never solved at that state;
- ``terminated`` must be a bool (or a 0-d / one-element boolean or integer array);
- an env's ``action_space`` must contain the problem's input bounds (the MPC's actions lie anywhere
  in ``[u_lower, u_upper]``): a narrower space is refused when the runs are set up, before any
  reset (ValueError naming the env and both bounds; :func:`check_action_spaces`);
- every run needs its own env object (the same object twice would interleave two runs on one plant:
  ValueError naming the indices), and an env's ``safety_box`` attribute, where it has one, must be
  ``(low, high)`` of ``nx`` numbers each (``+-inf`` allowed, NaN not, ``low < high``).

The checks are vectorised (one ``np.isfinite`` over the stacked batch per step); an observation that
is already a float64 array of shape ``(nx,)`` takes no conversion at all.
"""
from __future__ import annotations

import math
from typing import List, Optional, Sequence, Tuple

import gymnasium
import numpy as np
import torch
from torch import Tensor

from torch_rlmpc.validation import check_box, describe, refuse_kind


def _as_env_list(envs) -> List[gymnasium.Env]:
    if isinstance(envs, gymnasium.vector.SyncVectorEnv):
        return list(envs.envs)
    if isinstance(envs, gymnasium.vector.VectorEnv):
        raise TypeError("a gymnasium VectorEnv other than SyncVectorEnv has no access to its environments; "
                        "pass a list of environments (one per run) instead")
    if isinstance(envs, gymnasium.Env):
        return [envs]
    if isinstance(envs, (str, bytes, dict)) or envs is None:
        raise TypeError(f"envs must be a gymnasium.Env, a list of them or a SyncVectorEnv, got {type(envs).__name__}")
    try:
        out = list(envs)
    except TypeError:
        raise TypeError(f"envs must be a gymnasium.Env, a list of them or a SyncVectorEnv, got {type(envs).__name__}") from None
    if not out:
        raise ValueError("envs is empty: give at least one gymnasium.Env (one per learning run)")
    bad = [k for k, e in enumerate(out) if not isinstance(e, gymnasium.Env)]
    if bad:
        raise TypeError(f"envs must be a non-empty list of gymnasium.Env (one per learning run); envs[{bad[0]}] is "
                        f"a {type(out[bad[0]]).__name__}")
    seen = {}
    for k, e in enumerate(out):
        j = seen.setdefault(id(e.unwrapped), k)
        if j != k:
            raise ValueError(f"envs {j} and {k} are the same environment object: each run needs its own env (two runs "
                             f"on one plant would interleave their steps); pass distinct objects, e.g. "
                             f"[make_env() for _ in range(R)]")
    return out


def _obs(k: int, where: str, obs, nx: int) -> np.ndarray:
    """Env k's observation (from ``where``) as float64 ``(nx,)``; TypeError / ValueError naming it."""
    if type(obs) is np.ndarray and obs.dtype == np.float64 and obs.shape == (nx,):
        return obs
    if obs is None or isinstance(obs, (str, bytes, dict)):
        raise TypeError(f"env {k}: the observation from {where} must be {nx} real numbers (shape ({nx},)), "
                        f"got {describe(obs)}")
    if isinstance(obs, torch.Tensor):
        obs = obs.detach().cpu().numpy()
    try:
        arr = np.asarray(obs)
    except (TypeError, ValueError):
        arr = np.asarray(None)
    if arr.dtype.kind in "cb":
        try:
            refuse_kind(f"env {k}: the observation from {where}", arr.dtype.kind, arr.dtype)
        except TypeError as exc:
            raise TypeError(f"{exc} ({describe(obs)})") from None
    if arr.dtype.kind not in "iuf":
        raise TypeError(f"env {k}: the observation from {where} must be {nx} real numbers (shape ({nx},)), "
                        f"got {describe(obs)}")
    if arr.shape != (nx,):
        raise ValueError(f"env {k}: the observation from {where} must have shape ({nx},) (the problem's nx), "
                         f"got shape {arr.shape}: {describe(obs)}")
    return arr.astype(np.float64)


def _cost(k: int, t: int, reward, info) -> float:
    """Env k's stage cost of step t: ``info["stage_cost"]`` or ``-reward``, one real number."""
    name, v = ("info['stage_cost']", info["stage_cost"]) if "stage_cost" in info else ("the reward", reward)
    if isinstance(v, (float, int)) and not isinstance(v, bool):
        return float(v) if name != "the reward" else -float(v)
    arr = None
    if not isinstance(v, (str, bytes, bool, np.bool_)) and v is not None:
        try:
            arr = np.asarray(v.detach().cpu() if isinstance(v, torch.Tensor) else v)
        except (TypeError, ValueError):
            arr = None
    if arr is None or arr.dtype.kind not in "iuf" or arr.size != 1:
        raise TypeError(f"env {k}, step {t}: {name} must be one real number, got {describe(v)}")
    c = float(arr.reshape(()))
    return c if name != "the reward" else -c


def _terminated(k: int, t: int, v) -> bool:
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    arr = np.asarray(v) if isinstance(v, (int, np.integer, np.ndarray)) else None
    if arr is None or arr.size != 1 or arr.dtype.kind not in "biu":
        raise TypeError(f"env {k}, step {t}: terminated must be a bool, got {describe(v)}")
    return bool(arr.reshape(()))


def _nonfinite_error(k: int, t: Optional[int], what: str, value) -> ValueError:
    where = "reset()" if t is None else f"step {t}"
    return ValueError(f"env {k}, {where}: {what} is not finite ({describe(value)}); a run cannot go on from a NaN or "
                      f"infinite state or cost (end the episode with terminated=True instead)")


def check_action_spaces(envs: Sequence[gymnasium.Env], u_lower: Sequence[float], u_upper: Sequence[float]) -> None:
    """ValueError naming the first env whose ``action_space`` (a Box) is narrower than the problem's
    input bounds ``[u_lower, u_upper]``: the MPC's actions lie anywhere in those bounds, so they could
    leave the space. A space as wide or wider is fine; the bounds are compared in the space's
    floating-point dtype (a float32 Box's 0.7 is the problem's 0.7)."""
    lo64, hi64 = np.asarray(u_lower, dtype=np.float64), np.asarray(u_upper, dtype=np.float64)
    for k, env in enumerate(envs):
        act = env.action_space
        if not isinstance(act, gymnasium.spaces.Box) or act.shape != lo64.shape:
            continue                        # the shape check names these
        dt = act.dtype if np.issubdtype(act.dtype, np.floating) else np.float64
        if (np.asarray(act.low, dt) > lo64.astype(dt)).any() or (np.asarray(act.high, dt) < hi64.astype(dt)).any():
            raise ValueError(f"env {k}: action_space bounds [{act.low.tolist()}, {act.high.tolist()}] are narrower than "
                             f"the problem's input bounds u_lower {lo64.tolist()}, u_upper {hi64.tolist()}: the MPC's "
                             f"actions could leave the space; give the env an action_space containing the input "
                             f"bounds (or narrow the problem's u_lower / u_upper)")


class PlantBatch:
    """R environments advanced together (one per learning run).

    Args:
        envs: a ``gymnasium.Env``, a list of them, or a ``SyncVectorEnv``.
        nx, nu: the MPC's state and input sizes; each env's Box spaces must match them.
        u_bounds: ``(u_lower, u_upper)``, the problem's input bounds: an env whose action space is
            narrower is refused (:func:`check_action_spaces`); None skips that check.
    """

    def __init__(self, envs, nx: int, nu: int, u_bounds: Optional[Tuple[Sequence[float], Sequence[float]]] = None):
        self.envs = _as_env_list(envs)
        for k, env in enumerate(self.envs):
            obs, act = env.observation_space, env.action_space
            if not (isinstance(obs, gymnasium.spaces.Box) and obs.shape == (nx,)):
                raise ValueError(f"env {k}: observation_space must be a Box of shape ({nx},) (the problem's nx), got {obs}")
            if not (isinstance(act, gymnasium.spaces.Box) and act.shape == (nu,)):
                raise ValueError(f"env {k}: action_space must be a Box of shape ({nu},) (the problem's nu), got {act}")
        if u_bounds is not None:
            check_action_spaces(self.envs, *u_bounds)
        self.nx, self.nu = nx, nu
        self._boxes = []
        for k, env in enumerate(self.envs):
            box = getattr(env.unwrapped, "safety_box", None)
            self._boxes.append(None if box is None else check_box(f"env {k}'s safety_box", box, nx))
        self.t = 0
        kind = type(self.envs[0])
        self._batch_step = getattr(kind, "step_batch", None) if all(type(e) is kind for e in self.envs) else None
        self.state: Optional[np.ndarray] = None
        self._all = np.arange(len(self.envs))        # the indices of every env

    @property
    def num_plants(self) -> int:
        return len(self.envs)

    @property
    def safety_box(self) -> Optional[Tuple[Tuple[float, ...], Tuple[float, ...]]]:
        """The envs' common ``safety_box`` attribute (``(low (nx,), high (nx,))``), or None."""
        boxes = self._boxes
        return boxes[0] if boxes[0] is not None and all(b == boxes[0] for b in boxes) else None

    def reset(self, seeds: Sequence[int]) -> Tensor:
        """Reset env r with ``seeds[r]``; returns the states ``(R, nx)`` float64."""
        if len(seeds) != self.num_plants:
            raise ValueError(f"seeds must give one seed per env ({self.num_plants}), got {len(seeds)}")
        obs = []
        for k, (env, s) in enumerate(zip(self.envs, seeds)):
            out = env.reset(seed=int(s))
            if not (isinstance(out, tuple) and len(out) == 2):
                raise TypeError(f"env {k}: reset() must return (obs, info) (the gymnasium API), got "
                                f"{describe(out) if not isinstance(out, tuple) else f'a {len(out)}-tuple'}")
            obs.append(_obs(k, "reset()", out[0], self.nx))
        self.state = np.stack(obs)
        bad = ~np.isfinite(self.state).all(1)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise _nonfinite_error(k, None, "the observation", self.state[k])
        self.t = 0
        return torch.from_numpy(self.state.copy())

    def step(self, u: Tensor, alive: np.ndarray) -> Tuple[Tensor, Tensor, np.ndarray]:
        """Apply ``u (R, nu)`` to the envs that are ``alive (R,)``.

        Returns ``(next states (R, nx), costs (R,) (NaN where not alive), terminated (R,) bool)``.
        Raises TypeError / ValueError naming the env, the step and the value for output that breaks
        the rules of the module docstring.
        """
        U = u.detach().cpu().numpy().astype(np.float64)
        R = len(self.envs)
        every = bool(np.logical_and.reduce(alive, None))       # all runs alive (the usual case)
        idx = self._all if every else alive.nonzero()[0]
        t = self.t + 1
        if self._batch_step is not None and idx.size:
            x2, c, tm = self._batch_step(self.envs if every else [self.envs[i] for i in idx], U if every else U[idx])
            n = idx.size
            x2, c, tm = np.asarray(x2), np.asarray(c), np.asarray(tm)
            if x2.shape != (n, self.nx) or c.shape != (n,) or tm.shape != (n,) or x2.dtype.kind not in "iuf" \
                    or c.dtype.kind not in "iuf" or tm.dtype.kind not in "biu":
                raise ValueError(f"envs' step_batch, step {t}: must return real states ({n}, {self.nx}), real costs "
                                 f"({n},) and terminated ({n},), got {x2.dtype} {x2.shape}, {c.dtype} {c.shape}, "
                                 f"{tm.dtype} {tm.shape}")
            if every:          # the new arrays themselves, as float64 and bool copies
                X2, cost, term = x2.astype(np.float64), c.astype(np.float64), tm.astype(bool)
            else:
                X2, cost, term = self.state.copy(), np.full(R, np.nan), np.zeros(R, dtype=bool)
                X2[idx], cost[idx], term[idx] = x2, c, tm
        else:
            X2, cost, term = self.state.copy(), np.full(R, np.nan), np.zeros(R, dtype=bool)
            for i in idx:
                out = self.envs[i].step(U[i])
                if not (isinstance(out, tuple) and len(out) == 5):
                    got = f"a {len(out)}-tuple" if isinstance(out, tuple) else describe(out)
                    raise TypeError(f"env {i}, step {t}: step() must return the 5-tuple (obs, reward, terminated, "
                                    f"truncated, info) of gymnasium's API, got {got}"
                                    + (" (the old gym API: wrap the env in gymnasium's "
                                       "EnvCompatibility or update it to gymnasium)" if isinstance(out, tuple)
                                       and len(out) == 4 else ""))
                obs, reward, terminated, _, info = out
                if not isinstance(info, dict):
                    raise TypeError(f"env {i}, step {t}: info (the 5th value of step()) must be a dict, got "
                                    f"{describe(info)}")
                X2[i] = _obs(i, f"step {t}", obs, self.nx)
                cost[i] = _cost(i, t, reward, info)
                term[i] = _terminated(i, t, terminated)
        # one vectorised check: a non-finite state or cost is an error unless that step ended the run
        # (the sum of the live runs' values is finite when they all are: the detailed check runs only
        # when it is not)
        total = np.add.reduce
        if idx.size and not math.isfinite(total(X2, None) + total(cost) if idx.size == R
                                          else total(X2[idx], None) + total(cost[idx])):
            bad = ~(np.isfinite(X2[idx]).all(1) & np.isfinite(cost[idx])) & ~term[idx]
            if bad.any():
                k = int(idx[np.flatnonzero(bad)[0]])
                if not np.isfinite(X2[k]).all():
                    raise _nonfinite_error(k, t, "the observation", X2[k])
                raise _nonfinite_error(k, t, "the stage cost (info['stage_cost'], else -reward)", cost[k])
        self.t = t
        self.state = X2
        return torch.from_numpy(X2.copy()), torch.from_numpy(cost), term

    def get_state(self) -> List[dict]:
        """Each env's ``get_state()`` (plain data), for checkpoints; raises TypeError if an env has none."""
        for env in self.envs:
            if not hasattr(env.unwrapped, "get_state"):
                raise TypeError(f"{type(env.unwrapped).__name__} has no get_state()/set_state(), so a run on it "
                                f"cannot be checkpointed")
        return [env.unwrapped.get_state() for env in self.envs]

    def set_state(self, states: Sequence[dict], observed: np.ndarray, t: Optional[int] = None) -> None:
        """Give env r its ``get_state()`` entry ``states[r]`` back; ``observed (R, nx)`` are the states
        the trainer last saw (each env's own state format is its business); ``t``: the steps done (for
        the step numbers of error messages)."""
        if len(states) != self.num_plants:
            raise ValueError(f"checkpoint holds {len(states)} env states, this trainer has {self.num_plants} envs")
        for env, st in zip(self.envs, states):
            env.unwrapped.set_state(st)
        self.state = np.array(observed, dtype=np.float64).reshape(self.num_plants, self.nx)
        if t is not None:
            self.t = int(t)
