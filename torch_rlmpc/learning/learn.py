"""``learn``: the paper's method on your own MPC and plant in one call."""
from __future__ import annotations

import copy
import dataclasses
import os
from dataclasses import dataclass
from typing import List, Optional, Sequence, Union

import torch

from torch_rlmpc.learning.combine import STRATEGIES
from torch_rlmpc.learning.config import MAX_SEED
from torch_rlmpc.learning.envs import _as_env_list, check_action_spaces
from torch_rlmpc.learning.history import History
from torch_rlmpc.learning.hook import hook_for
from torch_rlmpc.mpc import ParametricMPC
from torch_rlmpc.nonlinear import NonlinearMPC
from torch_rlmpc.learning.trainer import Trainer, TrainerConfig
from torch_rlmpc.validation import MAX_STEPS, check_device, describe, integer


@dataclass
class LearnResult:
    """What :func:`learn` returns.

    Attributes:
        mpcs: the trained MPCs (:class:`~torch_rlmpc.mpc.ParametricMPC` or
            :class:`~torch_rlmpc.nonlinear.NonlinearMPC`), one per run (copies of the given one, with their
            models).
        history: the per-step records, arrays ``(R, T)`` (``stage_cost``, ``td_abs``, ``param_error``,
            ...; see :class:`~torch_rlmpc.learning.history.History`).
    """

    mpcs: List[Union[ParametricMPC, NonlinearMPC]]
    history: History


def learn(mpc: Union[ParametricMPC, NonlinearMPC], envs, *, strategy: Union[str, Sequence[str]], steps: int, seed: int = 0,
          config: Optional[TrainerConfig] = None, logdir: Optional[str] = None, true_model=None) -> LearnResult:
    """Learn ``mpc`` online on ``envs``: Q-learning (Gauss-Newton) combined with system identification.

    Args:
        mpc: the initial MPC (not modified); every run starts from a copy of its parameters. A
            :class:`~torch_rlmpc.nonlinear.NonlinearMPC` (``ParametricMPC(problem, model=module)``)
            learns its cost and its model's parameters the same way: SQP solves, J_Q by the
            Lagrangian, PEM as Gauss-Newton on the model's Jacobian (:mod:`torch_rlmpc.learning.pem_model`).
        envs: one ``gymnasium.Env`` (one run), a list or other iterable of them (one run each, distinct
            objects) or a ``SyncVectorEnv``, with Box spaces of the problem's sizes (the action space
            containing the problem's input bounds, ValueError otherwise); the stage cost is
            ``info["stage_cost"]`` if the env gives it, else ``-reward``. Their output is checked on
            every reset and step (:mod:`torch_rlmpc.learning.envs`): a NaN or infinite observation or cost
            (except on the step that terminates the env) raises ValueError naming the env, the step
            and the value.
        strategy: how RL and SYSID steps combine: a key of :data:`torch_rlmpc.STRATEGIES` (``"rl"``,
            ``"sum"``, ``"hierarchical"``, ``"parallel"``, ``"orthogonal"``, ``"nullspace"``, ``"svd"``, or
            one added by :func:`torch_rlmpc.register_strategy`), or one per run.
        steps: closed-loop steps of every run, an integer in ``[1, 2**31 - 1]``; refused when the
            records of ``steps x runs`` would not fit in half the machine's memory.
        seed: a non-negative integer; run r resets its env with ``seed + r`` (and draws its
            exploration noise from it).
        config: the other hyperparameters (:class:`~torch_rlmpc.learning.trainer.TrainerConfig`); its
            ``steps`` and ``seed`` are replaced by the arguments.
        logdir: TensorBoard folder (``<logdir>/run<r>`` per run), or None.
        true_model: ``(A, B, b)`` of the plant (a linear MPC) or a dict of the model's true parameter
            values by name (a NonlinearMPC: every name of ``model.named_parameters()``), to record the
            parameter error; or None (``history.param_error`` is NaN).
    Returns:
        :class:`LearnResult`.

    Every argument is checked before any env is reset: a bad one raises TypeError / ValueError
    naming it and what it must be.
    """
    if not isinstance(mpc, (ParametricMPC, NonlinearMPC)):
        raise TypeError(f"mpc must be a ParametricMPC (or a NonlinearMPC: ParametricMPC(problem, model=...)), "
                        f"got {type(mpc).__name__}")
    if envs is None:
        raise TypeError("envs must be a gymnasium.Env or a list of them (one per run), got None")
    env_list = _as_env_list(envs)
    R = len(env_list)
    if isinstance(strategy, str):
        strategies = [strategy] * R
    elif isinstance(strategy, (list, tuple)):
        strategies = list(strategy)
        if len(strategies) != R:
            raise ValueError(f"strategy must be one strategy name, or a list of one per run ({R} envs), got a list of "
                             f"{len(strategies)}")
    else:
        raise TypeError(f"strategy must be a strategy name (valid strategies: {sorted(STRATEGIES)}) or a list of one "
                        f"per run, got {describe(strategy)}")
    for s in strategies:
        if not isinstance(s, str) or s not in STRATEGIES:
            raise ValueError(f"strategy must name a strategy (valid strategies: {sorted(STRATEGIES)}), got {describe(s)}")
    steps = integer("steps", steps, 1, MAX_STEPS)
    seed = integer("seed", seed, 0, MAX_SEED - R)
    if config is not None and not isinstance(config, TrainerConfig):
        raise TypeError(f"config must be a TrainerConfig or None, got {type(config).__name__}")
    if logdir is not None and not isinstance(logdir, (str, os.PathLike)):
        raise TypeError(f"logdir must be a folder (str or path) or None, got {describe(logdir)}")
    hook = hook_for(mpc if isinstance(mpc, NonlinearMPC) else mpc.problem)
    hook.true_params(true_model)
    check_action_spaces(env_list, mpc.problem.u_lower, mpc.problem.u_upper)
    if isinstance(mpc, NonlinearMPC):
        check_device("mpc's parameter S", mpc.S)
    else:
        check_device("mpc's parameter A", mpc.A)
    cfg = dataclasses.replace(config or TrainerConfig(steps=steps), steps=steps, seed=seed)
    theta = mpc.theta().detach().to(torch.float64).cpu().unsqueeze(0).expand(R, -1).clone()
    logdirs = None if logdir is None else [os.path.join(logdir, f"run{r}") for r in range(R)]
    trainer = Trainer(hook, theta, env_list, strategies, [seed + r for r in range(R)], cfg, logdirs=logdirs,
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
