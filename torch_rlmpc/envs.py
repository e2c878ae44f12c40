"""Plants as gymnasium environments, stepped together: one environment per learning run.

:class:`PlantBatch` is what the trainer talks to. It wraps a list of ``gymnasium.Env`` (or a
``gymnasium.vector.SyncVectorEnv``'s environments): ``reset`` seeds each, ``step`` applies one
action per run and returns the next states, the stage costs (``info["stage_cost"]`` when the env
gives it, else ``-reward``) and ``terminated``. A run whose env has terminated is not stepped
again: its state stays where it ended and its cost is NaN. ``truncated`` is ignored (an online
learning run has no episodes). Environments of one type that provide a static
``step_batch(envs, actions)`` (the paper's plant does) are stepped in one vectorised call, with the
same numbers as stepping them one by one.
"""
from __future__ import annotations

from typing import List, Optional, Sequence, Tuple

import gymnasium
import numpy as np
import torch
from torch import Tensor


def _as_env_list(envs) -> List[gymnasium.Env]:
    if isinstance(envs, gymnasium.vector.SyncVectorEnv):
        return list(envs.envs)
    if isinstance(envs, gymnasium.vector.VectorEnv):
        raise TypeError("a gymnasium VectorEnv other than SyncVectorEnv has no access to its environments; "
                        "pass a list of environments (one per run) instead")
    if isinstance(envs, gymnasium.Env):
        return [envs]
    try:
        out = list(envs)
    except TypeError:
        raise TypeError(f"envs must be a gymnasium.Env, a list of them or a SyncVectorEnv, got {type(envs).__name__}") from None
    if not out or not all(isinstance(e, gymnasium.Env) for e in out):
        raise TypeError("envs must be a non-empty list of gymnasium.Env (one per learning run)")
    return out


class PlantBatch:
    """R environments advanced together (one per learning run).

    Args:
        envs: a ``gymnasium.Env``, a list of them, or a ``SyncVectorEnv``.
        nx, nu: the MPC's state and input sizes; each env's Box spaces must match them.
    """

    def __init__(self, envs, nx: int, nu: int):
        self.envs = _as_env_list(envs)
        for k, env in enumerate(self.envs):
            obs, act = env.observation_space, env.action_space
            if not (isinstance(obs, gymnasium.spaces.Box) and obs.shape == (nx,)):
                raise ValueError(f"env {k}: observation_space must be a Box of shape ({nx},) (the problem's nx), got {obs}")
            if not (isinstance(act, gymnasium.spaces.Box) and act.shape == (nu,)):
                raise ValueError(f"env {k}: action_space must be a Box of shape ({nu},) (the problem's nu), got {act}")
        self.nx, self.nu = nx, nu
        kind = type(self.envs[0])
        self._batch_step = getattr(kind, "step_batch", None) if all(type(e) is kind for e in self.envs) else None
        self.state: Optional[np.ndarray] = None

    @property
    def num_plants(self) -> int:
        return len(self.envs)

    @property
    def safety_box(self) -> Optional[Tuple[Tuple[float, ...], Tuple[float, ...]]]:
        """The envs' common ``safety_box`` attribute (``(low (nx,), high (nx,))``), or None."""
        boxes = [getattr(e.unwrapped, "safety_box", None) for e in self.envs]
        return boxes[0] if boxes[0] is not None and all(b == boxes[0] for b in boxes) else None

    def reset(self, seeds: Sequence[int]) -> Tensor:
        """Reset env r with ``seeds[r]``; returns the states ``(R, nx)`` float64."""
        if len(seeds) != self.num_plants:
            raise ValueError(f"seeds must give one seed per env ({self.num_plants}), got {len(seeds)}")
        obs = [np.asarray(env.reset(seed=int(s))[0], dtype=np.float64).reshape(self.nx)
               for env, s in zip(self.envs, seeds)]
        self.state = np.stack(obs)
        return torch.from_numpy(self.state.copy())

    def step(self, u: Tensor, alive: np.ndarray) -> Tuple[Tensor, Tensor, np.ndarray]:
        """Apply ``u (R, nu)`` to the envs that are ``alive (R,)``.

        Returns ``(next states (R, nx), costs (R,) (NaN where not alive), terminated (R,) bool)``.
        """
        U = u.detach().cpu().numpy().astype(np.float64)
        X2 = self.state.copy()
        cost = np.full(self.num_plants, np.nan)
        term = np.zeros(self.num_plants, dtype=bool)
        idx = np.flatnonzero(alive)
        if self._batch_step is not None and idx.size:
            x2, c, t = self._batch_step([self.envs[i] for i in idx], U[idx])
            X2[idx], cost[idx], term[idx] = x2, c, t
        else:
            for i in idx:
                obs, reward, terminated, _, info = self.envs[i].step(U[i])
                X2[i] = np.asarray(obs, dtype=np.float64).reshape(self.nx)
                cost[i] = float(info["stage_cost"]) if "stage_cost" in info else -float(reward)
                term[i] = bool(terminated)
        self.state = X2
        return torch.from_numpy(X2.copy()), torch.from_numpy(cost), term

    def get_state(self) -> List[dict]:
        """Each env's ``get_state()`` (plain data), for checkpoints; raises TypeError if an env has none."""
        for env in self.envs:
            if not hasattr(env.unwrapped, "get_state"):
                raise TypeError(f"{type(env.unwrapped).__name__} has no get_state()/set_state(), so a run on it "
                                f"cannot be checkpointed")
        return [env.unwrapped.get_state() for env in self.envs]

    def set_state(self, states: Sequence[dict], observed: np.ndarray) -> None:
        """Give env r its ``get_state()`` entry ``states[r]`` back; ``observed (R, nx)`` are the states
        the trainer last saw (each env's own state format is its business)."""
        if len(states) != self.num_plants:
            raise ValueError(f"checkpoint holds {len(states)} env states, this trainer has {self.num_plants} envs")
        for env, st in zip(self.envs, states):
            env.unwrapped.set_state(st)
        self.state = np.array(observed, dtype=np.float64).reshape(self.num_plants, self.nx)
