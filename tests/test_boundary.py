"""The library's boundary with user code: every bad input is one clear line naming it (or works where valid).

Covers the env boundary (observations, costs, step/reset arity, shared env objects, safety boxes),
learn's own arguments, every TrainerConfig field, the number rule (complex / bool / integer inputs),
devices, and the memory and size bounds. tests/probe_boundary.py is the broader, rerunnable probe.
"""
import dataclasses
import math
import re

import gymnasium
import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

import torch_rlmpc
from torch_rlmpc import LinearMPCProblem, ParametricMPC, Trainer, TrainerConfig, learn, validation
from torch_rlmpc.learning.config import CONFIG_FIELDS
from torch_rlmpc.learning.envs import PlantBatch

NAN, INF = float("nan"), float("inf")
PB = LinearMPCProblem(nx=2, nu=1, horizon=3, gamma=0.9, state_cost=np.eye(2), input_cost=[[0.1]],
                      x_lower=[-1.0, -np.inf], x_upper=[1.0, np.inf], slack_weight=[10.0, 0.0],
                      u_lower=[-1.0], u_upper=[1.0])
FAST = settings(max_examples=15, deadline=None, derandomize=True)


def make_mpc():
    return ParametricMPC(PB, A=[[1.0, 0.1], [0.0, 1.0]], B=[[0.0], [0.1]])


MPC = make_mpc()


class Env(gymnasium.Env):
    """A 2-state plant; from step ``at`` on its outputs are replaced by the given ones."""

    observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (2,), np.float64)
    action_space = gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float64)
    _UNSET = object()

    def __init__(self, reset_obs=_UNSET, step_obs=_UNSET, reward=_UNSET, info=_UNSET, out=_UNSET, at=1,
                 terminated=False, reset_out=_UNSET):
        self.reset_obs, self.step_obs, self.reward, self.info, self.out = reset_obs, step_obs, reward, info, out
        self.at, self.terminated, self.reset_out = at, terminated, reset_out

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.k = np.array([0.5, 0.0]), 0
        if self.reset_out is not self._UNSET:
            return self.reset_out
        return (self.x.copy() if self.reset_obs is self._UNSET else self.reset_obs), {}

    def step(self, u):
        self.k += 1
        self.x = np.array([self.x[0] + 0.1 * self.x[1], self.x[1] + 0.1 * float(u[0])])
        if self.k < self.at:
            return self.x.copy(), -float(self.x @ self.x), False, False, {}
        if self.out is not self._UNSET:
            return self.out
        obs = self.x.copy() if self.step_obs is self._UNSET else self.step_obs
        reward = -float(self.x @ self.x) if self.reward is self._UNSET else self.reward
        info = {} if self.info is self._UNSET else self.info
        return obs, reward, self.terminated, False, info


def run(envs, steps=3, **kw):
    return learn(kw.pop("mpc", MPC), envs, strategy=kw.pop("strategy", "rl"), steps=steps, **kw)


def raises_one_line(exc, match, fn):
    with pytest.raises(exc, match=match) as info:
        fn()
    assert "\n" not in str(info.value), str(info.value)
    return info.value


# ---- observations -----------------------------------------------------------------------------
wrong_shapes = st.lists(st.integers(0, 4), min_size=0, max_size=3).map(tuple).filter(lambda s: s != (2,))


@FAST
@given(shape=wrong_shapes, r=st.integers(0, 2), on_step=st.booleans())
def test_an_observation_of_another_shape_names_env_and_step(shape, r, on_step):
    obs = np.zeros(shape)
    envs = [Env() for _ in range(3)]
    envs[r] = Env(step_obs=obs, at=2) if on_step else Env(reset_obs=obs)
    where = r"step 2" if on_step else r"reset\(\)"
    raises_one_line(ValueError, rf"env {r}: the observation from {where} must have shape \(2,\).*{re.escape(str(shape))}",
                    lambda: run(envs))

BAD_OBS = [(None, TypeError, "got None"), ("ab", TypeError, "'ab'"), ({"x": 1}, TypeError, "2 real numbers"),
           (np.array([1 + 1j, 0]), TypeError, "complex"), (np.array([True, False]), TypeError, "booleans"),
           (np.array([{}, []], dtype=object), TypeError, "object"), (torch.tensor([1j, 0]), TypeError, "complex")]


@pytest.mark.parametrize("obs,exc,msg", BAD_OBS, ids=[m for _, _, m in BAD_OBS])
@pytest.mark.parametrize("on_step", [False, True], ids=["reset", "step"])
def test_an_observation_of_a_bad_type_is_refused(obs, exc, msg, on_step):
    env = Env(step_obs=obs) if on_step else Env(reset_obs=obs)
    where = "step 1" if on_step else r"reset\(\)"
    raises_one_line(exc, rf"env 1: the observation from {where} .*{msg}", lambda: run([Env(), env]))


@pytest.mark.parametrize("obs", [[0.5, 0.0], np.array([1, 0]), np.array([0.5, 0.0], np.float32),
                                 torch.tensor([0.5, 0.0]), (0.5, 0)], ids=["list", "int", "float32", "tensor", "tuple"])
def test_valid_observations_of_other_types_convert(obs):
    res = run([Env(reset_obs=obs, step_obs=obs)], steps=2)
    assert res.history.states.dtype == np.float64
    assert np.allclose(res.history.states[0, 0], np.asarray(obs, dtype=np.float64))


@FAST
@given(r=st.integers(0, 2), k=st.integers(1, 3), col=st.integers(0, 1),
       value=st.sampled_from([NAN, INF, -INF]), what=st.sampled_from(["obs", "reward", "stage_cost"]))
def test_a_non_finite_observation_or_cost_names_env_step_and_value(r, k, col, value, what):
    if what == "obs":
        obs = np.zeros(2)
        obs[col] = value
        bad = Env(step_obs=obs, at=k)
    elif what == "reward":
        bad = Env(reward=value, at=k)
    else:
        bad = Env(info={"stage_cost": value}, at=k)
    envs = [Env() for _ in range(3)]
    envs[r] = bad
    label = "the observation" if what == "obs" else r"the stage cost \(info\['stage_cost'\], else -reward\)"
    cost = -value if what == "reward" else value          # the cost is -reward
    shown = "nan" if math.isnan(value) else ("-inf" if cost < 0 else r"\binf")
    raises_one_line(ValueError, rf"env {r}, step {k}: {label} is not finite \(.*{shown}", lambda: run(envs, steps=4))


@pytest.mark.parametrize("value", [NAN, INF, -INF])
def test_a_non_finite_reset_observation_names_the_env(value):
    raises_one_line(ValueError, r"env 1, reset\(\): the observation is not finite",
                    lambda: run([Env(), Env(reset_obs=np.array([0.0, value]))]))


def test_a_non_finite_value_on_the_terminating_step_ends_the_run():
    # a plant that ends once its state overflows (PaperPlant does): accepted, the run stops there
    res = run([Env(step_obs=np.array([INF, 0.0]), reward=NAN, at=2, terminated=True), Env()], steps=4)
    assert list(res.history.terminated_at) == [2, -1]
    assert np.isfinite(res.history.stage_cost[1]).all()


# ---- step / reset arity and the other outputs --------------------------------------------------
@pytest.mark.parametrize("out,msg", [
    ((np.zeros(2), 0.0, False, {}), r"5-tuple .* got a 4-tuple \(the old gym API"),
    ((np.zeros(2), 0.0, False, False, {}, None), r"5-tuple .*got a 6-tuple"),
    (None, r"5-tuple .*got None"), (np.zeros(2), r"5-tuple .*got ndarray"),
], ids=["old gym 4-tuple", "6-tuple", "None", "an array"])
def test_step_must_return_gymnasiums_5_tuple(out, msg):
    raises_one_line(TypeError, rf"env 0, step 1: step\(\) must return the {msg}", lambda: run([Env(out=out)]))


@pytest.mark.parametrize("out", [np.zeros(2), (np.zeros(2),), (np.zeros(2), {}, 1), None], ids=["obs", "1", "3", "None"])
def test_reset_must_return_obs_and_info(out):
    raises_one_line(TypeError, r"env 0: reset\(\) must return \(obs, info\)", lambda: run([Env(reset_out=out)]))


@pytest.mark.parametrize("kw,msg", [
    (dict(reward=None), "the reward must be one real number, got None"),
    (dict(reward="abc"), "the reward must be one real number"), (dict(reward=np.zeros(2)), "the reward"),
    (dict(reward=1j), "the reward"), (dict(reward=True), "the reward"),
    (dict(info={"stage_cost": "x"}), r"info\['stage_cost'\] must be one real number"),
    (dict(info=None), "info .* must be a dict"), (dict(info=[1]), "info .* must be a dict"),
    (dict(terminated=np.array([True, False])), "terminated must be a bool"), (dict(terminated="yes"), "terminated"),
])
def test_bad_costs_info_and_terminated_name_env_and_step(kw, msg):
    raises_one_line(TypeError, rf"env 0, step 2: {msg}", lambda: run([Env(at=2, **kw)]))


@pytest.mark.parametrize("reward", [np.float32(-1.0), -1, np.array(-1.0), np.array([-1.0]), torch.tensor(-1.0)],
                         ids=["float32", "int", "0-d", "1-element", "tensor"])
def test_valid_rewards_of_other_types(reward):
    res = run([Env(reward=reward)], steps=2)
    assert np.allclose(res.history.stage_cost, 1.0)


# ---- the env list -------------------------------------------------------------------------------
@FAST
@given(n=st.integers(2, 5), data=st.data())
def test_the_same_env_object_twice_is_refused_naming_the_indices(n, data):
    i = data.draw(st.integers(0, n - 2))
    j = data.draw(st.integers(i + 1, n - 1))
    envs = [Env() for _ in range(n)]
    envs[j] = envs[i]
    raises_one_line(ValueError, rf"envs {i} and {j} are the same environment object", lambda: run(envs))


def test_a_wrapped_env_and_itself_are_the_same_plant():
    e = Env()
    raises_one_line(ValueError, "envs 0 and 1 are the same", lambda: run([e, gymnasium.wrappers.OrderEnforcing(e)]))


@pytest.mark.parametrize("envs,exc,msg", [
    ([], ValueError, "envs is empty"), (None, TypeError, "envs must be"), ("abc", TypeError, "envs must be"),
    ({"a": 1}, TypeError, "envs must be"), ([Env(), 5], TypeError, r"envs\[1\] is a int"), (5, TypeError, "envs"),
], ids=["empty", "None", "str", "dict", "int entry", "int"])
def test_bad_env_lists(envs, exc, msg):
    raises_one_line(exc, msg, lambda: run(envs))


def test_generators_and_sync_vector_envs_are_env_lists():
    assert run((Env() for _ in range(2)), steps=2).history.stage_cost.shape == (2, 2)
    assert run(gymnasium.vector.SyncVectorEnv([Env, Env]), steps=2).history.stage_cost.shape == (2, 2)


@pytest.mark.parametrize("box,exc,msg", [
    (("a", "b"), TypeError, r"\[0\] must be 2 numbers"), (((0, 0, 0), (1, 1, 1)), ValueError, "hold 2 numbers"),
    (((NAN, 0), (1, 1)), ValueError, "NaN"), (((1, 1), (0, 0)), ValueError, "low < high"),
    (5, ValueError, "pair"), (((0, 0), (1, 1), (2, 2)), ValueError, "pair"), (((1j, 0), (1, 1)), TypeError, "complex"),
    (((True, False), (1, 1)), TypeError, "booleans"), ("ab", ValueError, "pair"),
], ids=["strings", "3 entries", "NaN", "low>high", "scalar", "3 corners", "complex", "bool", "str"])
def test_bad_safety_boxes_name_the_env(box, exc, msg):
    bad = Env()
    bad.safety_box = box
    raises_one_line(exc, rf"env 1's safety_box.*{msg}", lambda: PlantBatch([Env(), bad], 2, 1))


def test_a_valid_safety_box_reaches_the_guard():
    envs = [Env(), Env()]
    for e in envs:
        e.safety_box = ([-1, -INF], np.array([1, INF]))
    tr = Trainer(PB, MPC.theta().detach()[None].expand(2, -1), envs, ["rl"] * 2, [0, 1], TrainerConfig(steps=2))
    assert tr.guard.low.tolist() == [-1.0, -INF] and tr.guard.high.tolist() == [1.0, INF]


# ---- learn's own arguments ----------------------------------------------------------------------
LEARN_BAD = [
    (dict(mpc=None), TypeError, "mpc must be a ParametricMPC"), (dict(mpc="nominal"), TypeError, "mpc"),
    (dict(strategy=None), TypeError, "strategy must be a strategy name"), (dict(strategy=5), TypeError, "strategy"),
    (dict(strategy="bogus"), ValueError, "strategy must name a strategy.*'bogus'"),
    (dict(strategy=[]), ValueError, "strategy .* one per run"), (dict(strategy=["rl", 3]), ValueError, "strategy"),
    (dict(steps=0), ValueError, r"steps must be an integer in \[1, 2147483647\]"), (dict(steps="abc"), ValueError, "steps"),
    (dict(steps=1.5), ValueError, "steps"), (dict(steps=True), ValueError, "steps"), (dict(steps=None), ValueError, "steps"),
    (dict(steps=2 ** 31), ValueError, "steps"), (dict(steps=2 ** 40), ValueError, "steps"),
    (dict(seed=-1), ValueError, "seed"), (dict(seed="x"), ValueError, "seed"), (dict(seed=1.5), ValueError, "seed"),
    (dict(seed=None), ValueError, "seed"), (dict(config="x"), TypeError, "config must be a TrainerConfig"),
    (dict(config={"alpha": 1.0}), TypeError, "config"), (dict(logdir=5), TypeError, "logdir"),
    (dict(true_model=5), ValueError, "true_model"), (dict(true_model=(np.eye(2), np.zeros((2, 1)))), ValueError,
                                                     "true_model"),
    (dict(true_model=(np.eye(3), np.zeros((2, 1)), np.zeros(2))), ValueError, "true_model's A must have shape"),
    (dict(true_model=(np.eye(2), np.zeros((2, 1)), np.full(2, NAN))), ValueError, "true_model's b contains NaN"),
    (dict(true_model=(np.eye(2) * 1j, np.zeros((2, 1)), np.zeros(2))), TypeError, "true_model's A .*complex"),
    (dict(config=TrainerConfig(guard_low=(0, 0, 0), guard_high=(1, 1, 1))), ValueError,
     r"guard_low and guard_high must hold 2 numbers"),
]


@pytest.mark.parametrize("kw,exc,msg", LEARN_BAD, ids=[f"{next(iter(k))}={next(iter(k.values()))!r}"[:40]
                                                       for k, _, _ in LEARN_BAD])
def test_learns_arguments_are_named(kw, exc, msg):
    calls = []

    class Spy(Env):
        def reset(self, **k):
            calls.append(1)
            return super().reset(**k)
    raises_one_line(exc, msg, lambda: run([Spy()], **{"steps": 3, **kw}))
    if "config" not in kw:
        assert not calls, "the arguments are checked before any env is reset"


def test_the_records_memory_is_estimated_before_running(monkeypatch):
    monkeypatch.setattr(validation, "machine_memory", lambda: 2 ** 20)   # a 1 MiB machine
    raises_one_line(ValueError, r"steps=10000 for 2 run\(s\) would keep about .* GiB of per-step records",
                    lambda: run([Env(), Env()], steps=10_000))
    tr = Trainer(PB, MPC.theta().detach()[None], [Env()], ["rl"], [0], TrainerConfig(steps=2))
    raises_one_line(ValueError, "steps=10000000 for 1 run", lambda: tr.run(10 ** 7))
    raises_one_line(ValueError, "steps must be an integer", lambda: tr.run("x"))


# ---- TrainerConfig ------------------------------------------------------------------------------
NUMERIC = [f for f in CONFIG_FIELDS if f not in ("pem_data", "exploration", "backend", "device", "guard_low", "guard_high",
                                                "extra_options", "bounds")]


@pytest.mark.parametrize("field", NUMERIC)
@pytest.mark.parametrize("value", ["x", None, NAN, True, 1j, [1.0], -10 ** 30],
                         ids=["str", "None", "nan", "bool", "complex", "list", "huge negative"])
def test_every_numeric_config_field_names_itself(field, value):
    raises_one_line(ValueError, rf"^{field} must be .*got", lambda: TrainerConfig(**{field: value}))


@pytest.mark.parametrize("field", ["pem_data", "exploration", "backend", "device"])
@pytest.mark.parametrize("value", [5, None, "nonexistent", 1.0], ids=["int", "None", "unknown", "float"])
def test_every_choice_config_field_names_itself(field, value):
    raises_one_line(ValueError, rf"^{field} must be", lambda: TrainerConfig(**{field: value}))


@pytest.mark.parametrize("low,high,msg", [
    (("a", "b"), (1, 1), "guard_low must be a non-empty sequence of real numbers"), (5, (1, 1), "guard_low must be"),
    ((0, 0), "ab", "guard_high must be"), ((NAN, 0), (1, 1), "guard_low .*NaN"), ((0, 0), None, "together"),
    ((1, 1), (0, 0), "guard_low < guard_high"), ((0,), (1, 1), "equal count"), ((), (), "non-empty"),
    ((1j, 0), (1, 1), "guard_low"), ((True, 0), (1, 1), "guard_low"),
])
def test_guard_boxes_in_the_config(low, high, msg):
    raises_one_line(ValueError, msg, lambda: TrainerConfig(guard_low=low, guard_high=high))


def test_config_values_are_normalised_to_plain_numbers():
    cfg = TrainerConfig(steps=np.int64(5), alpha=1, guard_low=np.array([0, -INF]), guard_high=[1, INF])
    assert type(cfg.steps) is int and type(cfg.alpha) is float and cfg.guard_low == (0.0, -INF)
    assert TrainerConfig(steps=2 ** 31 - 1).steps == 2 ** 31 - 1


@pytest.mark.parametrize("field,value", [("device", "cuda"), ("batch_size", 0), ("alpha", "x"), ("guard_low", (0,))])
def test_a_config_changed_after_construction_is_checked_by_the_trainer(field, value):
    if field == "device" and torch.cuda.is_available():
        pytest.skip("CUDA is present")
    cfg = TrainerConfig(steps=2)
    setattr(cfg, field, value)
    raises_one_line(ValueError, field if field != "guard_low" else "together",
                    lambda: Trainer(PB, MPC.theta().detach()[None], [Env()], ["rl"], [0], cfg))


@pytest.mark.parametrize("kw,msg", [(dict(steps=2 ** 31), r"steps must be an integer in \[1, 2147483647\]"),
                                    (dict(steps=2 ** 40), "steps must be"), (dict(seed=-1), r"seed must be .*non-negative")])
def test_the_limits_a_config_cannot_know_alone_are_checked_by_the_trainer(kw, msg):
    # the config takes them (the CLIs word their own checks of the same limits), the trainer refuses them
    cfg = TrainerConfig(**kw)
    raises_one_line(ValueError, msg, lambda: Trainer(PB, MPC.theta().detach()[None], [Env()], ["rl"], [0], cfg))


def test_config_lives_in_config_py_and_is_reexported():
    from torch_rlmpc.learning import config, trainer
    assert torch_rlmpc.TrainerConfig is config.TrainerConfig is trainer.TrainerConfig
    assert trainer.EXPLORATION_KINDS == config.EXPLORATION_KINDS


@pytest.mark.parametrize("kw,exc,msg", [
    (dict(problem={}), TypeError, "problem must be a LinearMPCProblem"),
    (dict(config={"steps": 2}), TypeError, "config must be a TrainerConfig"),
    (dict(theta=torch.zeros(1, 20, dtype=torch.int64)), TypeError, "theta must be a floating-point tensor"),
    (dict(theta=torch.full((1, 20), NAN)), ValueError, "theta contains NaN"), (dict(theta="x"), TypeError, "theta"),
    (dict(theta=torch.zeros(1, 20, dtype=torch.complex128)), TypeError, "theta .*complex"),
    (dict(seeds=["a"]), ValueError, "seeds must be an integer"), (dict(seeds="a"), TypeError, "seeds must be a list"),
    (dict(strategies="rl"), TypeError, "strategies must be a list"), (dict(strategies=[3]), TypeError, "strategies"),
    (dict(logdirs=[3]), TypeError, "logdirs"), (dict(logdirs="abc"), TypeError, "logdirs"),
])
def test_trainer_arguments_are_named(kw, exc, msg):
    args = dict(problem=PB, theta=MPC.theta().detach()[None], envs=[Env()], strategies=["rl"], seeds=[0],
                config=TrainerConfig(steps=2))
    args.update(kw)
    raises_one_line(exc, msg, lambda: Trainer(**args))


# ---- the number rule ----------------------------------------------------------------------------
P = PB.num_params
S1 = torch.tensor([[0.5, 0.0]], dtype=torch.float64)
ENTRY = {  # input name -> a call taking the hostile value
    "state_cost": lambda v: dataclasses.replace(PB, state_cost=v),
    "input_cost": lambda v: dataclasses.replace(PB, input_cost=v),
    "x_upper": lambda v: dataclasses.replace(PB, x_upper=v),
    "A": lambda v: ParametricMPC(PB, A=v, B=[[0.0], [0.1]]),
    "b": lambda v: ParametricMPC(PB, A=[[1.0, 0.1], [0.0, 1.0]], B=[[0.0], [0.1]], b=v),
    "state": lambda v: MPC.policy(v),
    "action": lambda v: MPC.q_value(S1.expand(v.shape[0], -1) if hasattr(v, "shape") else S1, v),
    "theta": lambda v: MPC(S1, theta=v),
    "set_theta": lambda v: make_mpc().set_theta(v),
    "x": lambda v: MPC.predict(v, torch.zeros(1, 1, dtype=torch.float64)),
}
SHAPE = {"state_cost": (2, 2), "input_cost": (1, 1), "x_upper": (2,), "A": (2, 2), "b": (2,), "state": (1, 2),
         "action": (1, 1), "theta": (P,), "set_theta": (P,), "x": (1, 2)}
NAME = {"set_theta": "theta"}
KINDS = {
    "complex array": (lambda s: np.full(s, 0.1 + 0.5j), "complex"),
    "complex tensor": (lambda s: torch.full(s, 0.1 + 0j), "complex"),
    "bool array": (lambda s: np.ones(s, dtype=bool), "booleans"),
    "bool tensor": (lambda s: torch.ones(s, dtype=torch.bool), "booleans"),
    "int tensor": (lambda s: torch.ones(s, dtype=torch.int64), "floating-point tensor"),
}


@pytest.mark.parametrize("kind", list(KINDS))
@pytest.mark.parametrize("entry", list(ENTRY))
def test_complex_bool_and_integer_tensors_are_refused_everywhere(entry, kind):
    make, msg = KINDS[kind]
    if entry in ("theta", "set_theta") and "array" in kind:
        pytest.skip("theta overrides are tensors only (a TypeError of its own)")
    if entry in ("theta", "set_theta", "action", "state", "x") and kind == "bool array":
        pytest.skip("covered by the bool tensor")
    raises_one_line(TypeError, rf"{NAME.get(entry, entry)} must be (real numbers|a floating-point tensor).*{msg}|"
                               rf"{NAME.get(entry, entry)} must be a floating-point tensor",
                    lambda: ENTRY[entry](make(SHAPE[entry])))


@pytest.mark.parametrize("value", [None, "ab", [["a", "b"], ["c", "d"]], [[1.0], [1.0, 2.0]], {"a": 1}],
                         ids=["None", "str", "strings", "ragged", "dict"])
@pytest.mark.parametrize("field", ["state_cost", "x_lower"])
def test_problem_fields_that_are_not_numbers_are_a_valueerror_naming_them(field, value):
    raises_one_line(ValueError, rf"^{field} must be an array of real numbers",
                    lambda: dataclasses.replace(PB, **{field: value}))


@pytest.mark.parametrize("entry", ["state_cost", "input_cost", "A", "b", "state", "x"])
def test_integer_lists_and_arrays_convert_to_float64(entry):
    value = np.ones(SHAPE[entry], dtype=np.int64) if entry != "A" else np.array([[1, 1], [0, 1]])
    if entry == "state_cost":
        value = np.eye(2, dtype=np.int64)
    out = ENTRY[entry](value.tolist() if entry in ("state_cost", "A") else value)
    assert out is not None


# ---- devices ------------------------------------------------------------------------------------
@pytest.mark.parametrize("what", ["parameters", "state", "action", "theta", "warm_start", "predict", "learn"])
def test_tensors_on_unsupported_devices_are_named(what):
    meta = lambda t: t.to("meta")  # noqa: E731
    calls = {
        "parameters": (lambda: make_mpc().to("meta").policy(S1), "the module's parameter A is on device 'meta'"),
        "state": (lambda: MPC.policy(meta(S1)), "state is on device 'meta'"),
        "action": (lambda: MPC.q_value(S1, meta(torch.zeros(1, 1, dtype=torch.float64))), "action is on device"),
        "theta": (lambda: MPC(S1, theta=meta(MPC.theta().detach())), "theta is on device 'meta'"),
        "warm_start": (lambda: MPC(S1, warm_start=meta(torch.zeros(1, PB.rows().m, dtype=torch.bool))), "warm_start"),
        "predict": (lambda: make_mpc().to("meta").predict(S1, torch.zeros(1, 1)), "parameter A is on device"),
        "learn": (lambda: run([Env()], mpc=make_mpc().to("meta")), "mpc's parameter A is on device 'meta'"),
    }
    fn, msg = calls[what]
    err = raises_one_line(ValueError, msg, fn)
    assert "cpu" in str(err)


@pytest.mark.parametrize("ws,exc", [(torch.zeros(1, 3, dtype=torch.bool), ValueError),
                                    (torch.zeros(1, PB.rows().m), TypeError), ("x", TypeError)])
def test_warm_starts_are_checked(ws, exc):
    raises_one_line(exc, "warm_start must", lambda: MPC(S1, warm_start=ws))


# ---- sizes and memory ---------------------------------------------------------------------------
@pytest.mark.parametrize("horizon", [0, -1, validation.MAX_HORIZON + 1, 10 ** 9, 2.0, "10"])
def test_absurd_horizons_are_refused_by_the_constructor(horizon):
    raises_one_line(ValueError, r"horizon must be an integer", lambda: dataclasses.replace(PB, horizon=horizon))


def test_a_horizon_whose_one_qp_is_too_big_is_refused_before_allocating():
    raises_one_line(ValueError, r"horizon=10000 with nx=2, nu=1 makes one condensed QP that needs about .* GiB",
                    lambda: dataclasses.replace(PB, horizon=10_000))


def test_a_batch_over_the_memory_bound_is_refused_before_solving(monkeypatch):
    # the default backend holds a chunk of the batch in dense form (all 50 of these tiny QPs)
    monkeypatch.setattr(validation, "MAX_SOLVE_BYTES", validation.solve_bytes(PB, 50, dense=50))
    assert MPC.policy(S1.expand(50, -1)).shape == (50, 1)
    for call in (lambda s: MPC.policy(s), lambda s: MPC.jacobian(s)):
        raises_one_line(ValueError, r"the solve of 51 problem\(s\) with horizon 3 .* over the limit",
                        lambda: call(S1.expand(51, -1)))
    raises_one_line(ValueError, r"an update's Q\(s, a\) solve of 60 problem",
                    lambda: Trainer(PB, MPC.theta().detach()[None].expand(6, -1), [Env() for _ in range(6)],
                                    ["rl"] * 6, list(range(6)), TrainerConfig(steps=2)))


def test_the_memory_estimate_grows_as_the_horizon_squared():
    b1 = validation.solve_bytes(dataclasses.replace(PB, horizon=100), 1)
    b2 = validation.solve_bytes(dataclasses.replace(PB, horizon=200), 1)
    assert 3.5 < b2 / b1 < 4.5 and validation.solve_bytes(PB, 10) == 10 * validation.solve_bytes(PB, 1)
    assert math.isclose(validation.record_bytes(10, 2, 2, 1, 7), 2 * 10 * (8 * 2 * 10 + 112 * 9))
