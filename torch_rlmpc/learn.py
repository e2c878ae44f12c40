"""``learn``: the paper's method on your own MPC and plant in one call."""
from __future__ import annotations

import copy
import dataclasses
import os
from dataclasses import dataclass
from typing import List, Optional, Sequence, Union

import torch

from .history import History
from .mpc import ParametricMPC
from .trainer import Trainer, TrainerConfig


@dataclass
class LearnResult:
    """What :func:`learn` returns.

    Attributes:
        mpcs: the trained :class:`~torch_rlmpc.mpc.ParametricMPC`, one per run (copies of the given one).
        history: the per-step records, arrays ``(R, T)`` (``stage_cost``, ``td_abs``, ``param_error``,
            ...; see :class:`~torch_rlmpc.history.History`).
    """

    mpcs: List[ParametricMPC]
    history: History


def learn(mpc: ParametricMPC, envs, *, strategy: Union[str, Sequence[str]], steps: int, seed: int = 0,
          config: Optional[TrainerConfig] = None, logdir: Optional[str] = None, true_model=None) -> LearnResult:
    """Learn ``mpc`` online on ``envs``: Q-learning (Gauss-Newton) combined with system identification.

    Args:
        mpc: the initial MPC (not modified); every run starts from a copy of its parameters.
        envs: one ``gymnasium.Env`` (one run) or a list of them (one run each), with Box spaces of the
            problem's sizes; the stage cost is ``info["stage_cost"]`` if the env gives it, else ``-reward``.
        strategy: how RL and SYSID steps combine: a key of :data:`torch_rlmpc.STRATEGIES` (``"rl"``,
            ``"sum"``, ``"hierarchical"``, ``"parallel"``, ``"orthogonal"``, ``"nullspace"``, ``"svd"``),
            or one per run.
        steps: closed-loop steps of every run.
        seed: run r resets its env with ``seed + r`` (and draws its exploration noise from it).
        config: the other hyperparameters (:class:`~torch_rlmpc.trainer.TrainerConfig`); its
            ``steps`` and ``seed`` are replaced by the arguments.
        logdir: TensorBoard folder (``<logdir>/run<r>`` per run), or None.
        true_model: ``(A, B, b)`` of the plant, to record the parameter error; or None.
    Returns:
        :class:`LearnResult`.
    """
    if not isinstance(mpc, ParametricMPC):
        raise TypeError(f"mpc must be a ParametricMPC, got {type(mpc).__name__}")
    env_list = [envs] if not isinstance(envs, (list, tuple)) else list(envs)
    R = len(env_list)
    strategies = [strategy] * R if isinstance(strategy, str) else list(strategy)
    cfg = dataclasses.replace(config or TrainerConfig(steps=steps), steps=steps, seed=seed)
    theta = mpc.theta().detach().to(torch.float64).cpu().unsqueeze(0).expand(R, -1).clone()
    logdirs = None if logdir is None else [os.path.join(logdir, f"run{r}") for r in range(R)]
    trainer = Trainer(mpc.problem, theta, env_list, strategies, [seed + r for r in range(R)], cfg, logdirs=logdirs,
                      true_model=true_model, backend=mpc.backend)
    try:
        history = trainer.run()
    finally:
        trainer.close()
    mpcs = []
    for r in range(R):
        m = copy.deepcopy(mpc)
        m.set_theta(torch.as_tensor(history.theta[r]))
        mpcs.append(m)
    return LearnResult(mpcs=mpcs, history=history)
