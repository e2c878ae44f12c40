"""The peer implementation timed on this machine: the paper's Q-learning with mpcrl (CasADi + fatrop).

The benchmark's "x faster than the peer" is a ratio taken in one run when this peer is installed
(``pip install -e ".[peer]"``: mpcrl, csnlp, casadi); without it the benchmark falls back to the
peer's figure measured once (:data:`experiments.benchmark.PEER_MS`) and says so.

What is timed: one learning step of one run, as a user of mpcrl would write the paper's pure-RL
part: the paper's plant (:class:`torch_rlmpc.cases.paper.PaperPlant`, started at its default x0),
its MPC written from the problem's numbers (:data:`torch_rlmpc.cases.paper.PROBLEM`: N = 10,
gamma = 0.9, Q = I, R = 0.5, soft state bounds with slack weight 100, hard input bounds) with every
parameter of theta learnable (V0, f, S, A, B, b, x_lb, x_ub), an NLP per solve by fatrop, and mpcrl's
second-order LSTD Q-learning (``LstdQLearningAgent``, the approximate Hessian, Newton's method with
step size :data:`STEP_SIZE`, one update per step, no exploration), from the nominal initial model. A step is a
solve of V(s') and Q(s, a), their sensitivities and the update. Milliseconds per step are the time
of a long episode minus a short one over their difference in steps (the set-up and the solvers'
first calls cancel). The solves mpcrl reports failed are counted: a failed solve takes fatrop's
iteration limit, so a timing with failures is not the peer's healthy step.
"""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

from torch_rlmpc.cases import paper
from torch_rlmpc.terminal import dare_terminal_cost

STEP_SIZE = 1e-2
"""Newton's step size: at 5e-2 (with S learnable) fatrop fails on Q from about step 10 on this plant
and a step takes 30-45 ms; at 1e-2 no solve fails in the first 120 steps (4 of 440 do by step 220,
and a step then averages 11 ms)."""


@dataclass(frozen=True)
class PeerTiming:
    """One measurement: milliseconds per learning step, and the solves mpcrl reported failed in it."""

    ms_per_step: float
    failed: int
    steps: int


def available() -> bool:
    """Whether the peer's packages (mpcrl, csnlp, casadi with fatrop) are installed."""
    try:
        import casadi
        import csnlp  # noqa: F401
        import mpcrl  # noqa: F401
    except ImportError:
        return False
    return bool(casadi.has_nlpsol("fatrop"))


def _env(steps: int):
    """The paper's plant for mpcrl: an action of mpcrl's (a CasADi matrix) as an array, the state
    as mpcrl's column ``(2, 1)``, the reward as the stage cost Lbar (mpcrl minimises), ``steps`` long."""
    import gymnasium as gym

    class PeerPlant(gym.Wrapper):
        def reset(self, **kw):
            x, info = self.env.reset(**kw)
            return x.reshape(-1, 1), info

        def step(self, action):
            a = action.full() if hasattr(action, "full") else action        # (a CasADi DM: its numpy array)
            x, _, term, trunc, info = self.env.step(np.asarray(a, dtype=np.float64).reshape(-1))
            return x.reshape(-1, 1), info["stage_cost"], term, trunc, info

    return gym.wrappers.TimeLimit(PeerPlant(paper.PaperPlant(paper.DEFAULT_X0)), max_episode_steps=steps)


def _mpc():
    """The paper's MPC in csnlp, from :data:`~torch_rlmpc.cases.paper.PROBLEM`; returns ``(mpc, initial theta)``."""
    import casadi as cs
    from csnlp import Nlp
    from csnlp.wrappers import Mpc

    pb = paper.PROBLEM
    nx, nu, N, gamma = pb.nx, pb.nu, pb.horizon, pb.gamma
    Qc, Rc = np.asarray(pb.state_cost), np.asarray(pb.input_cost)
    mpc = Mpc(Nlp[cs.SX](), N)
    V0 = mpc.parameter("V0")
    f = mpc.parameter("f", (nx + nu, 1))
    S = mpc.parameter("S", (nx, nx))
    A = mpc.parameter("A", (nx, nx))
    B = mpc.parameter("B", (nx, nu))
    b = mpc.parameter("b", (nx, 1))
    x_lb = mpc.parameter("x_lb", (nx, 1))
    x_ub = mpc.parameter("x_ub", (nx, 1))
    x, _ = mpc.state("x", nx, bound_initial=False)
    u, _ = mpc.action("u", nu, lb=np.asarray(pb.u_lower).reshape(-1, 1), ub=np.asarray(pb.u_upper).reshape(-1, 1))
    sigma, _, _ = mpc.variable("sigma", (nx, N), lb=0)
    mpc.set_affine_dynamics(A, B, c=b)
    lo, hi = np.asarray(pb.x_lower).reshape(-1, 1), np.asarray(pb.x_upper).reshape(-1, 1)
    mpc.constraint("x_lb", lo + x_lb - sigma, "<=", x[:, :-1])
    mpc.constraint("x_ub", x[:, :-1], "<=", hi + x_ub + sigma)
    w = np.asarray(pb.slack_weight).reshape(-1, 1)
    stage = 0
    for i in range(N):
        xi, ui = x[:, i], u[:, i]
        stage += gamma ** i * (cs.bilin(Qc, xi) + cs.bilin(Rc, ui) + f.T @ cs.vertcat(xi, ui) + w.T @ sigma[:, i])
    mpc.minimize(V0 + stage + gamma ** N * cs.bilin(0.5 * (S + S.T), x[:, N]))
    mpc.init_solver({"expand": True, "print_time": False, "bound_consistency": True, "calc_lam_x": True,
                     "calc_lam_p": False, "fatrop": {"max_iter": 500, "print_level": 0}}, solver="fatrop", type="nlp")
    init = {**{"V0": np.zeros(1), "f": np.zeros(nx + nu), "b": np.zeros(nx), "x_lb": np.zeros(nx),
               "x_ub": np.zeros(nx)}, **paper.initial_model("nominal")}
    init["S"] = dare_terminal_cost(init["A"], init["B"], Qc, Rc)
    return mpc, init


def _episode_seconds(steps: int, seed: int) -> Tuple[float, int]:
    """Seconds of one learning episode of ``steps`` steps (the agent built afresh, not timed) and the
    number of mpcrl's failure warnings in it."""
    from mpcrl import LearnableParameter, LearnableParametersDict, LstdQLearningAgent
    from mpcrl.optim import NewtonMethod

    mpc, init = _mpc()
    shapes = {name: mpc.parameters[name].shape for name in init}
    pars = LearnableParametersDict(LearnableParameter(name, shapes[name], np.reshape(v, shapes[name]))
                                   for name, v in init.items())
    agent = LstdQLearningAgent(mpc=mpc, learnable_parameters=pars, discount_factor=paper.PROBLEM.gamma,
                               update_strategy=1, optimizer=NewtonMethod(learning_rate=STEP_SIZE),
                               hessian_type="approx", remove_bounds_on_initial_action=True)
    env = _env(steps)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        t0 = time.perf_counter()
        agent.train(env=env, episodes=1, seed=seed, raises=False)
        seconds = time.perf_counter() - t0
    return seconds, sum("failure" in str(w.message).lower() for w in caught)


def peer_timing(short: int = 20, long: int = 120, seed: int = 0) -> Optional[PeerTiming]:
    """The peer's milliseconds per learning step (the module docstring), or None when it is not
    installed: ``(t(long) - t(short)) / (long - short)`` of two episodes of ``short`` and ``long`` steps."""
    if not available():
        return None
    t_short, _ = _episode_seconds(short, seed)
    t_long, failed = _episode_seconds(long, seed)
    return PeerTiming((t_long - t_short) / (long - short) * 1e3, failed, long)
