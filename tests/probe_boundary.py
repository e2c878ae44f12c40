"""Hostile-input probe of the library's boundary with user code (not collected by pytest).

Run from the repository root: ``python tests/probe_boundary.py [-v]``. Each case feeds one bad (or
borderline valid) input to the public API (LinearMPCProblem, ParametricMPC, TrainerConfig, Trainer,
learn, the env boundary) and is classified:

- ``clear``: a one-line ValueError/TypeError (or a library exception) raised from torch_rlmpc/ whose
  message names the input (the case's regex);
- ``internal``: an exception raised inside numpy/torch/gymnasium/Python, a multi-line message, or
  one that does not name the input;
- ``silent``: a bad input accepted (no exception; a warning does not count);
- ``hang``: a case run in a subprocess (memory capped at 4 GiB) that did not end within its timeout;
- ``works`` / ``broken``: a valid borderline input (expected to work) that worked / raised.

Prints the counts, and with ``-v`` every case's class and message. Total runtime: about a minute
(the subprocess cases use fork and RLIMIT_AS: Linux). To probe another checkout, copy this file
into its tests/ folder and run it there (it imports the torch_rlmpc beside it).
"""
from __future__ import annotations

import multiprocessing as mp
import os
import re
import sys
import traceback
import warnings

import gymnasium
import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
torch.set_num_threads(1)

import torch_rlmpc  # noqa: E402
from torch_rlmpc import LinearMPCProblem, ParametricMPC, Trainer, TrainerConfig, learn  # noqa: E402

LIB = os.path.dirname(os.path.abspath(torch_rlmpc.__file__))
NAN, INF = float("nan"), float("inf")


def problem(**kw):
    base = dict(nx=2, nu=1, horizon=3, gamma=0.9, state_cost=np.eye(2), input_cost=[[0.1]], x_lower=[-1.0, -np.inf],
                x_upper=[1.0, np.inf], slack_weight=[10.0, 0.0], u_lower=[-1.0], u_upper=[1.0])
    base.update(kw)
    return LinearMPCProblem(**base)


PB = problem()


def mpc(**kw):
    return ParametricMPC(PB, A=[[1.0, 0.1], [0.0, 1.0]], B=[[0.0], [0.1]], **kw)


class Env(gymnasium.Env):
    """A 2-state plant whose reset/step outputs can be replaced by hostile ones."""

    observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (2,), np.float64)
    action_space = gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float64)

    def __init__(self, reset_obs=None, step_obs=None, reward=None, info=None, arity=5, at=1, reset_ret=None,
                 terminated=False, box=None):
        self.reset_obs, self.step_obs, self.reward, self.info = reset_obs, step_obs, reward, info
        self.arity, self.at, self.reset_ret, self.terminated = arity, at, reset_ret, terminated
        if box is not None:
            self.safety_box = box
        self.k = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.k = np.array([0.5, 0.0]), 0
        if self.reset_ret is not None:
            return self.reset_ret
        return (self.x.copy() if self.reset_obs is None else self.reset_obs), {}

    def step(self, u):
        self.k += 1
        x = self.x
        self.x = np.array([x[0] + 0.1 * x[1], x[1] + 0.1 * float(u[0])])
        bad = self.k >= self.at
        obs = self.step_obs if (bad and self.step_obs is not None) else self.x.copy()
        if isinstance(obs, str) and obs == "NONE":
            obs = None
        reward = self.reward if (bad and self.reward is not None) else -float(self.x @ self.x)
        if isinstance(reward, str) and reward == "NONE":
            reward = None
        info = self.info if (bad and self.info is not None) else {}
        if isinstance(info, str) and info == "NONE":
            info = None
        out = (obs, reward, self.terminated if bad else False, False, info)
        if self.arity == 4:
            return obs, reward, False, info
        if self.arity == 6:
            return out + (None,)
        if self.arity == 0:
            return None
        return out


def run_learn(envs=None, steps=3, **kw):
    envs = [Env()] if envs is None else envs
    return learn(kw.pop("mpc", None) or mpc(), envs, strategy=kw.pop("strategy", "rl"), steps=steps, **kw)


def S(n=1):
    return torch.tensor([[0.5, 0.0]] * n, dtype=torch.float64)


# (name, callable, regex the message must match (None: a valid input that must work), run in a subprocess)
CASES = []


def case(name, fn, expect, sub=False):
    CASES.append((name, fn, expect, sub))


# ---- envs: observations from reset ----------------------------------------------------------------
case("reset obs shape (3,)", lambda: run_learn([Env(reset_obs=np.zeros(3))]), r"env 0.*reset.*shape")
case("reset obs shape (1,)", lambda: run_learn([Env(reset_obs=np.zeros(1))]), r"env 0.*reset.*shape")
case("reset obs shape (2,1)", lambda: run_learn([Env(reset_obs=np.zeros((2, 1)))]), r"env 0.*reset.*shape")
case("reset obs None", lambda: run_learn([Env(), Env(reset_ret=(None, {}))]), r"env 1.*reset")
case("reset obs scalar", lambda: run_learn([Env(reset_obs=np.float64(1.0))]), r"env 0.*reset.*shape")
case("reset obs string", lambda: run_learn([Env(reset_obs="ab")]), r"env 0.*reset")
case("reset obs object array", lambda: run_learn([Env(reset_obs=np.array([{}, []], dtype=object))]), r"env 0.*reset")
case("reset obs complex", lambda: run_learn([Env(reset_obs=np.array([1 + 1j, 0]))]), r"env 0.*reset.*complex")
case("reset obs bool", lambda: run_learn([Env(reset_obs=np.array([True, False]))]), r"env 0.*reset.*bool")
case("reset obs NaN", lambda: run_learn([Env(), Env(reset_obs=np.array([NAN, 0.0]))]), r"env 1.*reset.*nan")
case("reset obs inf", lambda: run_learn([Env(reset_obs=np.array([INF, 0.0]))]), r"env 0.*reset.*inf")
case("reset returns obs only (old gym)", lambda: run_learn([Env(reset_ret=np.zeros(2))]), r"env 0.*reset.*\(obs, info\)")
case("reset returns 3-tuple", lambda: run_learn([Env(reset_ret=(np.zeros(2), {}, 1))]), r"env 0.*reset.*\(obs, info\)")
case("reset returns None", lambda: run_learn([Env(reset_ret="NONE")]), r"env 0.*reset")
case("reset obs list (valid)", lambda: run_learn([Env(reset_obs=[0.5, 0.0])]), None)
case("reset obs int array (valid)", lambda: run_learn([Env(reset_obs=np.array([1, 0]))]), None)
case("reset obs float32 (valid)", lambda: run_learn([Env(reset_obs=np.array([0.5, 0.0], np.float32))]), None)
case("reset obs torch tensor (valid)", lambda: run_learn([Env(reset_obs=torch.tensor([0.5, 0.0]))]), None)

# ---- envs: step ------------------------------------------------------------------------------
case("step obs shape (3,)", lambda: run_learn([Env(step_obs=np.zeros(3), at=2)]), r"env 0.*step 2.*shape")
case("step obs None", lambda: run_learn([Env(step_obs="NONE")]), r"env 0.*step 1")
case("step obs string", lambda: run_learn([Env(step_obs="xy")]), r"env 0.*step 1")
case("step obs NaN", lambda: run_learn([Env(), Env(step_obs=np.array([NAN, 0.0]), at=2)]), r"env 1.*step 2.*nan")
case("step obs -inf", lambda: run_learn([Env(step_obs=np.array([0.0, -INF]))]), r"env 0.*step 1.*inf")
case("step obs complex", lambda: run_learn([Env(step_obs=np.array([1j, 0]))]), r"env 0.*step 1.*complex")
case("step obs bool", lambda: run_learn([Env(step_obs=np.array([True, True]))]), r"env 0.*step 1.*bool")
case("step 4-tuple (old gym)", lambda: run_learn([Env(arity=4)]), r"env 0.*step.*5.*gymnasium")
case("step 6-tuple", lambda: run_learn([Env(arity=6)]), r"env 0.*step.*5")
case("step returns None", lambda: run_learn([Env(arity=0)]), r"env 0.*step")
case("step reward NaN", lambda: run_learn([Env(reward=NAN, at=2)]), r"env 0.*step 2.*cost.*nan")
case("step reward inf", lambda: run_learn([Env(reward=-INF)]), r"env 0.*step 1.*cost.*inf")
case("step reward None", lambda: run_learn([Env(reward="NONE")]), r"env 0.*step 1.*reward")
case("step reward string", lambda: run_learn([Env(reward="abc")]), r"env 0.*step 1.*reward")
case("step reward array (2,)", lambda: run_learn([Env(reward=np.zeros(2))]), r"env 0.*step 1.*reward")
case("step reward complex", lambda: run_learn([Env(reward=1j)]), r"env 0.*step 1.*reward")
case("info stage_cost NaN", lambda: run_learn([Env(info={"stage_cost": NAN})]), r"env 0.*step 1.*stage_cost.*nan")
case("info stage_cost string", lambda: run_learn([Env(info={"stage_cost": "x"})]), r"env 0.*step 1.*stage_cost")
case("info not a dict", lambda: run_learn([Env(info="NONE")]), r"env 0.*step 1.*info")
case("terminated an array", lambda: run_learn([Env(terminated=np.array([True, False]))]), r"env 0.*step 1.*terminated")
case("reward np.float32 (valid)", lambda: run_learn([Env(reward=np.float32(-1.0))]), None)
case("reward int (valid)", lambda: run_learn([Env(reward=-1)]), None)
case("reward 0-d array (valid)", lambda: run_learn([Env(reward=np.array(-1.0))]), None)
case("step obs int array (valid)", lambda: run_learn([Env(step_obs=np.array([0, 0]))]), None)

# ---- envs: the list ---------------------------------------------------------------------------
_e = Env()
case("same env twice", lambda: run_learn([_e, _e]), r"env.*0.*1.*(same|distinct)")
_f = Env()
case("same env at 0 and 2", lambda: run_learn([_f, Env(), _f]), r"env.*0.*2.*(same|distinct)")
case("envs empty list", lambda: run_learn([]), r"envs")
case("envs None", lambda: learn(mpc(), None, strategy="rl", steps=2), r"envs")
case("envs a string", lambda: run_learn("abc"), r"envs")
case("envs with an int", lambda: run_learn([Env(), 5]), r"envs")
case("envs a generator (valid)", lambda: run_learn((Env() for _ in range(2))), None)
case("envs SyncVectorEnv (valid)", lambda: run_learn(gymnasium.vector.SyncVectorEnv([Env, Env])), None)
case("envs a dict", lambda: run_learn({"a": Env()}), r"envs")


class BadSpaceEnv(Env):
    observation_space = gymnasium.spaces.Box(-1, 1, (3,))


case("observation_space shape 3", lambda: run_learn([BadSpaceEnv()]), r"env 0.*observation_space")


class DiscreteEnv(Env):
    action_space = gymnasium.spaces.Discrete(3)


case("action_space Discrete", lambda: run_learn([DiscreteEnv()]), r"env 0.*action_space")

# ---- envs: safety_box -------------------------------------------------------------------------
case("safety_box strings", lambda: run_learn([Env(box=("a", "b"))]), r"safety_box")
case("safety_box 3 entries", lambda: run_learn([Env(box=((0, 0, 0), (1, 1, 1)))]), r"safety_box.*2")
case("safety_box NaN", lambda: run_learn([Env(box=((NAN, 0), (1, 1)))]), r"safety_box.*(nan|NaN)")
case("safety_box low > high", lambda: run_learn([Env(box=((1, 1), (0, 0)))]), r"safety_box")
case("safety_box scalar", lambda: run_learn([Env(box=5)]), r"safety_box")
case("safety_box 3 corners", lambda: run_learn([Env(box=((0, 0), (1, 1), (2, 2)))]), r"safety_box")
case("safety_box complex", lambda: run_learn([Env(box=((1j, 0), (1, 1)))]), r"safety_box")
case("safety_box valid", lambda: run_learn([Env(box=((-1, -1), (1, 1)))]), None)
case("safety_box with inf (valid)", lambda: run_learn([Env(box=((-INF, -1), (INF, 1)))]), None)

# ---- learn's own arguments ----------------------------------------------------------------------
case("learn mpc None", lambda: learn(None, [Env()], strategy="rl", steps=2), r"mpc")
case("learn mpc a string", lambda: learn("nominal", [Env()], strategy="rl", steps=2), r"mpc")
case("learn strategy None", lambda: run_learn(strategy=None), r"strategy")
case("learn strategy unknown", lambda: run_learn(strategy="bogus"), r"strategy.*bogus|bogus")
case("learn strategy empty list", lambda: run_learn(strategy=[]), r"strategy")
case("learn strategy list too short", lambda: run_learn([Env(), Env()], strategy=["rl"]), r"strategy")
case("learn strategy list with int", lambda: run_learn(strategy=[5]), r"strategy")
case("learn strategy int", lambda: run_learn(strategy=5), r"strategy")
case("learn steps 0", lambda: run_learn(steps=0), r"steps")
case("learn steps -1", lambda: run_learn(steps=-1), r"steps")
case("learn steps 1.5", lambda: run_learn(steps=1.5), r"steps")
case("learn steps 'abc'", lambda: run_learn(steps="abc"), r"steps")
case("learn steps True", lambda: run_learn(steps=True), r"steps")
case("learn steps None", lambda: run_learn(steps=None), r"steps")
case("learn steps 2**40", lambda: run_learn(steps=2 ** 40), r"steps", sub=True)
case("learn steps 10**8 (records too big)", lambda: run_learn([Env() for _ in range(4)], steps=10 ** 8), r"steps",
     sub=True)
case("learn seed -1", lambda: run_learn(seed=-1), r"seed")
case("learn seed 'x'", lambda: run_learn(seed="x"), r"seed")
case("learn seed 1.5", lambda: run_learn(seed=1.5), r"seed")
case("learn seed None", lambda: run_learn(seed=None), r"seed")
case("learn config a string", lambda: run_learn(config="x"), r"config")
case("learn config a dict", lambda: run_learn(config={"alpha": 0.1}), r"config")
case("learn logdir an int", lambda: run_learn(logdir=5), r"logdir")
case("learn true_model an int", lambda: run_learn(true_model=5), r"true_model")
case("learn true_model 2-tuple", lambda: run_learn(true_model=(np.eye(2), np.zeros((2, 1)))), r"true_model")
case("learn true_model wrong shape", lambda: run_learn(true_model=(np.eye(3), np.zeros((2, 1)), np.zeros(2))),
     r"true_model")
case("learn true_model NaN", lambda: run_learn(true_model=(np.full((2, 2), NAN), np.zeros((2, 1)), np.zeros(2))),
     r"true_model")
case("learn true_model strings", lambda: run_learn(true_model=("a", "b", "c")), r"true_model")
case("learn guard box of 3 for nx=2",
     lambda: run_learn(config=TrainerConfig(guard_low=(0, 0, 0), guard_high=(1, 1, 1))), r"guard_low.*2")

# ---- TrainerConfig ----------------------------------------------------------------------------
for field, value in [("steps", "abc"), ("steps", None), ("steps", 1.5), ("steps", True), ("steps", 0),
                     ("alpha", "x"), ("alpha", None), ("alpha", NAN), ("alpha", -1.0),
                     ("beta", INF), ("lambda_q", 0.0), ("lambda_f", "x"), ("batch_size", 0), ("batch_size", 2.5),
                     ("batch_size", "10"), ("pem_data", "x"), ("pem_data", None), ("pem_memory", "x"),
                     ("pem_memory", NAN), ("update_every", -1), ("exploration", "x"), ("exploration", 3),
                     ("exploration_scale", -1.0), ("exploration_scale", "x"), ("max_step_norm", "x"),
                     ("max_step_norm", NAN), ("max_model_step_norm", -1.0), ("guard_low", ("a", "b")),
                     ("guard_low", 5), ("guard_window", 0), ("guard_cost_factor", "x"), ("guard_cost_factor", 0.5),
                     ("guard_shrink", 2.0), ("guard_shrink", "x"), ("null_rtol", "x"), ("hier_lambda", None),
                     ("svd_k", "x"), ("svd_k", 1.5), ("svd_k", -2), ("svd_rtol", NAN), ("seed", "x"),
                     ("backend", "x"), ("backend", 5), ("log_every", 0), ("fault_rate", 1.0), ("fault_rate", "x"),
                     ("device", "meta"), ("device", 5), ("device", "cuda:0" if not torch.cuda.is_available() else "tpu")]:
    if field == "guard_low":
        case(f"TrainerConfig {field}={value!r}",
             lambda f=field, v=value: TrainerConfig(guard_low=v, guard_high=(1.0, 1.0)), r"guard_low")
    else:
        case(f"TrainerConfig {field}={value!r}", lambda f=field, v=value: TrainerConfig(**{f: v}), re.escape(field))
case("TrainerConfig guard_low > guard_high", lambda: TrainerConfig(guard_low=(1, 1), guard_high=(0, 0)), r"guard_low")
case("TrainerConfig guard_low only", lambda: TrainerConfig(guard_low=(0, 0)), r"guard_low")
case("TrainerConfig steps np.int64 (valid)", lambda: TrainerConfig(steps=np.int64(5)), None)
case("TrainerConfig alpha int (valid)", lambda: TrainerConfig(alpha=1), None)


def mutated_config(**kw):
    cfg = TrainerConfig(steps=2)
    for k, v in kw.items():
        setattr(cfg, k, v)
    return Trainer(PB, mpc().theta().detach().unsqueeze(0), [Env()], ["rl"], [0], cfg)


case("Trainer config mutated to device cuda", lambda: mutated_config(device="cuda"), r"device")
case("Trainer config mutated to batch_size 0", lambda: mutated_config(batch_size=0), r"batch_size")
case("Trainer config steps=2**40", lambda: Trainer(PB, mpc().theta().detach().unsqueeze(0), [Env()], ["rl"], [0],
                                                   TrainerConfig(steps=2 ** 40)), r"steps", sub=True)
case("Trainer config seed=-1", lambda: Trainer(PB, mpc().theta().detach().unsqueeze(0), [Env()], ["rl"], [0],
                                                TrainerConfig(steps=2, seed=-1)), r"seed")
case("Trainer config a dict", lambda: Trainer(PB, mpc().theta().detach().unsqueeze(0), [Env()], ["rl"], [0],
                                               {"steps": 2}), r"config")
case("Trainer theta int tensor", lambda: Trainer(PB, torch.zeros(1, PB.num_params, dtype=torch.int64), [Env()], ["rl"],
                                                  [0], TrainerConfig(steps=2)), r"theta.*floating")
case("Trainer theta NaN", lambda: Trainer(PB, torch.full((1, PB.num_params), NAN), [Env()], ["rl"], [0],
                                           TrainerConfig(steps=2)), r"theta")
case("Trainer theta string", lambda: Trainer(PB, "x", [Env()], ["rl"], [0], TrainerConfig(steps=2)), r"theta")
case("Trainer problem a dict", lambda: Trainer({}, torch.zeros(1, 5), [Env()], ["rl"], [0]), r"problem")
case("Trainer seeds strings", lambda: Trainer(PB, mpc().theta().detach().unsqueeze(0), [Env()], ["rl"], ["a"],
                                               TrainerConfig(steps=2)), r"seeds")

# ---- LinearMPCProblem ---------------------------------------------------------------------------
case("problem nx=0", lambda: problem(nx=0), r"nx")
case("problem nx=2.0", lambda: problem(nx=2.0), r"nx")
case("problem nx='2'", lambda: problem(nx="2"), r"nx")
case("problem horizon 0", lambda: problem(horizon=0), r"horizon")
case("problem horizon 10**9", lambda: problem(horizon=10 ** 9), r"horizon")
case("problem horizon 10000 then one solve", lambda: ParametricMPC(problem(horizon=10000)).policy(S()), r"horizon",
     sub=True)
case("problem horizon 300, batch 20000 (memory)", lambda: ParametricMPC(problem(horizon=300)).policy(S(20000)),
     r"memory|GiB", sub=True)
case("problem gamma 'x'", lambda: problem(gamma="x"), r"gamma")
case("problem gamma NaN", lambda: problem(gamma=NAN), r"gamma")
case("problem gamma complex", lambda: problem(gamma=1j), r"gamma")
case("problem state_cost complex", lambda: problem(state_cost=np.eye(2) * (1 + 1j)), r"state_cost.*complex")
case("problem input_cost complex", lambda: problem(input_cost=[[0.1 + 0.5j]]), r"input_cost.*complex")
case("problem input_cost complex tensor", lambda: problem(input_cost=torch.tensor([[0.1 + 0j]])), r"input_cost.*complex")
case("problem state_cost bool", lambda: problem(state_cost=np.eye(2, dtype=bool)), r"state_cost.*bool")
case("problem state_cost int list (valid)", lambda: problem(state_cost=[[1, 0], [0, 1]]), None)
case("problem state_cost wrong shape", lambda: problem(state_cost=np.eye(3)), r"state_cost")
case("problem state_cost NaN", lambda: problem(state_cost=np.full((2, 2), NAN)), r"state_cost")
case("problem state_cost None", lambda: problem(state_cost=None), r"state_cost")
case("problem x_lower strings", lambda: problem(x_lower=["a", "b"]), r"x_lower")
case("problem u_lower inf", lambda: problem(u_lower=[-INF]), r"u_lower")
case("problem slack_weight negative", lambda: problem(slack_weight=[-1.0, 0.0]), r"slack_weight")
case("problem slack_ridge 'x'", lambda: problem(slack_ridge="x"), r"slack_ridge")
case("problem x_upper complex", lambda: problem(x_upper=[1j, INF]), r"x_upper.*complex")

# ---- ParametricMPC ------------------------------------------------------------------------------
case("mpc problem an int", lambda: ParametricMPC(5), r"problem")
case("mpc scenario unknown", lambda: ParametricMPC("awful"), r"scenario")
case("mpc backend unknown", lambda: ParametricMPC(PB, backend="x"), r"backend")
case("mpc dtype int64", lambda: ParametricMPC(PB, dtype=torch.int64), r"dtype")
case("mpc dtype complex", lambda: ParametricMPC(PB, dtype=torch.complex128), r"dtype")
case("mpc dtype a string", lambda: ParametricMPC(PB, dtype="float64"), r"dtype")
case("mpc on_failure unknown", lambda: ParametricMPC(PB, on_failure="x"), r"on_failure")
case("mpc A complex", lambda: ParametricMPC(PB, A=np.eye(2) * (1 + 1j)), r"A.*complex")
case("mpc A complex tensor", lambda: ParametricMPC(PB, A=torch.eye(2, dtype=torch.complex128)), r"A.*complex")
case("mpc A bool tensor", lambda: ParametricMPC(PB, A=torch.eye(2, dtype=torch.bool)), r"A.*bool")
case("mpc A bool array", lambda: ParametricMPC(PB, A=np.eye(2, dtype=bool)), r"A.*bool")
case("mpc A int list (valid)", lambda: ParametricMPC(PB, A=[[1, 1], [0, 1]], B=[[0], [1]]), None)
case("mpc A int tensor", lambda: ParametricMPC(PB, A=torch.eye(2, dtype=torch.int64)), r"A.*floating")
case("mpc A NaN", lambda: ParametricMPC(PB, A=np.full((2, 2), NAN)), r"A")
case("mpc A strings", lambda: ParametricMPC(PB, A=[["a", "b"], ["c", "d"]]), r"A")
case("mpc A wrong shape", lambda: ParametricMPC(PB, A=np.eye(3)), r"A")
case("mpc params on meta, solve", lambda: mpc().to("meta").policy(S()), r"meta.*cpu|cpu.*meta")
case("mpc state on meta", lambda: mpc().policy(S().to("meta")), r"state.*meta")
case("mpc theta on meta", lambda: mpc()(S(), theta=mpc().theta().detach().to("meta")), r"theta.*meta")
case("mpc state None", lambda: mpc().policy(None), r"state")
case("mpc state a string", lambda: mpc().policy("abc"), r"state")
case("mpc state shape (1,3)", lambda: mpc().policy(torch.zeros(1, 3)), r"state")
case("mpc state int tensor", lambda: mpc().policy(torch.zeros(1, 2, dtype=torch.int64)), r"state.*floating")
case("mpc state bool tensor", lambda: mpc().policy(torch.zeros(1, 2, dtype=torch.bool)), r"state.*bool")
case("mpc state complex tensor", lambda: mpc().policy(torch.zeros(1, 2, dtype=torch.complex128)), r"state.*complex")
case("mpc state complex list", lambda: mpc().policy([[1j, 0]]), r"state.*complex")
case("mpc state int list (valid)", lambda: mpc().policy([[0, 0]]), None)
case("mpc state NaN", lambda: mpc().policy(torch.tensor([[NAN, 0.0]])), r"state")
case("mpc state empty", lambda: mpc().policy(torch.zeros(0, 2)), r"state")
case("mpc action out of bounds", lambda: mpc().q_value(S(), torch.tensor([[2.0]])), r"action")
case("mpc action complex", lambda: mpc().q_value(S(), torch.tensor([[0.5j]])), r"action.*complex")
case("mpc action bool", lambda: mpc().q_value(S(), torch.tensor([[True]])), r"action.*bool")
case("mpc theta int tensor", lambda: mpc()(S(), theta=torch.zeros(PB.num_params, dtype=torch.int64)),
     r"theta.*floating")
case("mpc theta bool tensor", lambda: mpc()(S(), theta=torch.zeros(PB.num_params, dtype=torch.bool)), r"theta.*bool")
case("mpc theta complex tensor", lambda: mpc()(S(), theta=torch.zeros(PB.num_params, dtype=torch.complex128)),
     r"theta.*complex")
case("mpc theta a list", lambda: mpc()(S(), theta=[0.0] * PB.num_params), r"theta")
case("mpc theta wrong length", lambda: mpc()(S(), theta=torch.zeros(5)), r"theta")
case("mpc set_theta int tensor", lambda: mpc().set_theta(torch.zeros(PB.num_params, dtype=torch.int64)),
     r"theta.*floating")
case("mpc set_theta NaN", lambda: mpc().set_theta(torch.full((PB.num_params,), NAN)), r"theta")
case("mpc warm_start wrong shape", lambda: mpc()(S(), warm_start=torch.zeros(1, 3, dtype=torch.bool)), r"warm_start")
case("mpc warm_start float", lambda: mpc()(S(), warm_start=torch.zeros(1, PB.rows().m)), r"warm_start")
case("mpc predict x int tensor", lambda: mpc().predict(torch.zeros(1, 2, dtype=torch.int64), torch.zeros(1, 1)),
     r"x.*floating")
case("mpc jacobian method unknown", lambda: mpc().jacobian(S(), method="x"), r"method")


# ---- the runner --------------------------------------------------------------------------------
def classify(fn, expect):
    """(class, message) of one case, run in this process."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            fn()
        except BaseException as exc:  # noqa: BLE001 - the probe classifies every exception
            msg = f"{type(exc).__name__}: {exc}"
            if expect is None:
                return "broken", msg
            tb = traceback.extract_tb(exc.__traceback__)
            last = tb[-1].filename if tb else ""
            from_lib = os.path.abspath(last).startswith(LIB)
            library_type = isinstance(exc, (ValueError, TypeError)) or type(exc).__module__.startswith("torch_rlmpc")
            one_line = "\n" not in str(exc)
            named = re.search(expect, str(exc), flags=re.IGNORECASE | re.DOTALL) is not None
            if from_lib and library_type and one_line and named:
                return "clear", msg
            return "internal", msg
    return ("works" if expect is None else "silent"), ""


def _child(idx, queue):
    import resource
    resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30))
    _, fn, expect, _ = CASES[idx]
    queue.put(classify(fn, expect))


def run_case(idx, timeout=15.0):
    name, fn, expect, sub = CASES[idx]
    if not sub:
        return classify(fn, expect)
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=_child, args=(idx, q))
    p.start()
    p.join(timeout)
    if p.is_alive():
        p.kill()
        p.join()
        return "hang", f"still running after {timeout:.0f} s"
    try:
        return q.get(timeout=1.0)
    except Exception:  # noqa: BLE001
        return "internal", f"the subprocess died (exit code {p.exitcode}; memory capped at 4 GiB)"


def main(argv):
    verbose = "-v" in argv
    counts = {}
    for idx, (name, *_rest) in enumerate(CASES):
        cls, msg = run_case(idx)
        counts[cls] = counts.get(cls, 0) + 1
        if verbose or cls not in ("clear", "works"):
            print(f"{cls:9s} {name}: {msg.splitlines()[0][:160] if msg else ''}")
    print(f"{len(CASES)} cases: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))


if __name__ == "__main__":
    main(sys.argv[1:])
