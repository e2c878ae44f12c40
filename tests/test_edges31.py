"""The edges issue 31 found after the boundary work: each case fails on 096f589 and passes here.

Strings as numbers, an env's action bounds, the memory gate and the dense form, J_Q at horizon 1,
Trainer with a theta that requires grad, vmap over the module, and the smaller cases (the theta
shape message, an overflowing cost, NaN parameters through load_state_dict). The CLI cases
(--resume '', --checkpoint-every, Ctrl-C during imports) are in tests/test_cli_boundary.py.
"""
import dataclasses
import re

import gymnasium
import numpy as np
import pytest
import torch

import torch_rlmpc.qp.condensed as condensed
from torch_rlmpc import LinearMPCProblem, ParametricMPC, Trainer, TrainerConfig, learn, validation
from torch_rlmpc.learning.envs import PlantBatch
from torch_rlmpc.solve import solve_mpc
from torch_rlmpc.solvers.registry import get_backend

PB = LinearMPCProblem(nx=2, nu=1, horizon=3, gamma=0.9, state_cost=np.eye(2), input_cost=[[0.1]],
                      x_lower=[-1.0, -np.inf], x_upper=[1.0, np.inf], slack_weight=[10.0, 0.0],
                      u_lower=[-1.0], u_upper=[1.0])
AB = dict(A=[[1.0, 0.1], [0.0, 1.0]], B=[[0.0], [0.1]])
S1 = torch.tensor([[0.5, 0.0]], dtype=torch.float64)


def raises_one_line(exc, match, fn):
    with pytest.raises(exc, match=match) as info:
        fn()
    assert "\n" not in str(info.value), str(info.value)
    return info.value


# ---- 5: the memory gate counts the dense form -------------------------------------------------------
BIG = LinearMPCProblem(nx=200, nu=1, horizon=50, gamma=0.9, state_cost=np.eye(200), input_cost=[[0.1]],
                       x_lower=-np.ones(200), x_upper=np.ones(200), slack_weight=np.ones(200),
                       u_lower=[-1.0], u_upper=[1.0])


def test_the_estimate_of_the_issues_case_counts_its_dense_inequality_matrix():
    gd = 30100 * 10050 * 8                     # Gd of dense_form: 3 N nb + 2 N nu rows, N (nb + nu) columns
    assert validation.dense_bytes(BIG) > gd
    assert validation.solve_bytes(BIG, 1, dense=get_backend("active").dense_qps(BIG, 1)) > gd
    assert validation.solve_bytes(BIG, 1, dense=1) > validation.MAX_SOLVE_BYTES       # so the solve is refused


@pytest.mark.parametrize("backend", ["active", "daqp"])
def test_a_solve_just_over_the_gate_with_its_dense_form_is_refused_before_building(monkeypatch, backend):
    m = ParametricMPC(PB, backend=backend, **AB)
    # the old estimate (no dense form) exactly fits the gate: the dense form puts it over
    monkeypatch.setattr(validation, "MAX_SOLVE_BYTES", validation.solve_bytes(PB, 1))

    def built(*a, **k):
        raise AssertionError("a QP was built")
    monkeypatch.setattr("torch_rlmpc.solve.build_qp", built)
    monkeypatch.setattr("torch_rlmpc.solve.solve_small", built)
    raises_one_line(ValueError, r"the solve of 1 problem\(s\) .* for the dense form of 1 QP\(s\), over the limit",
                    lambda: m(S1))


def test_the_gate_that_passed_once_runs_again_when_the_limit_the_backend_or_the_batch_changes(monkeypatch):
    # the module remembers the last (backend, problem, batch, limit) the gate passed: a change of any is seen
    m = ParametricMPC(PB, backend="ipm", **AB)
    assert m(S1).value.shape == (1,)
    monkeypatch.setattr(validation, "MAX_SOLVE_BYTES", validation.solve_bytes(PB, 1))
    assert m(S1).value.shape == (1,)                                    # the structured ipm: no dense form
    m.backend = get_backend("active")                                   # holds one QP in dense form
    raises_one_line(ValueError, r"the solve of 1 problem\(s\) .* over the limit", lambda: m(S1))
    monkeypatch.setattr(validation, "MAX_SOLVE_BYTES", validation.solve_bytes(PB, 2, dense=2))
    assert m(S1.expand(2, -1)).value.shape == (2,)
    raises_one_line(ValueError, r"the solve of 3 problem\(s\)", lambda: m(S1.expand(3, -1)))
    monkeypatch.setattr(validation, "MAX_SOLVE_BYTES", validation.solve_bytes(PB, 2, dense=2) - 1)
    raises_one_line(ValueError, r"the solve of 2 problem\(s\)", lambda: m(S1.expand(2, -1)))


def test_the_structured_ipm_holds_no_dense_form(monkeypatch):
    monkeypatch.setattr(validation, "MAX_SOLVE_BYTES", validation.solve_bytes(PB, 1))
    assert ParametricMPC(PB, backend="ipm", **AB)(S1).value.shape == (1,)


def test_daqp_makes_its_form_a_chunk_at_a_time(monkeypatch):
    """DAQP's formulation (both entries) is made for a chunk of QPs at a time, never for the whole
    batch's dense form: each dense_form call holds at most the chunk, and the result is the same."""
    from torch_rlmpc.solvers import daqp_backend
    m = ParametricMPC(PB, backend="daqp", **AB)
    s = torch.tensor([[0.9, 0.5], [-0.9, 2.0], [0.2, -3.0], [0.0, 0.0], [1.5, 1.0]], dtype=torch.float64)
    th = m.theta().detach().unsqueeze(0) + torch.zeros(5, 1, dtype=torch.float64)     # five thetas
    whole = solve_mpc(th, s, None, PB, m.backend, small_batch=False)
    sizes = []
    real = daqp_backend.dense_form

    def dense_form(H, T, rho):
        sizes.append(T.shape[0])
        return real(H, T, rho)

    def no_batch_dense(self):
        raise AssertionError("the batch's dense form was made")
    monkeypatch.setattr(daqp_backend, "dense_form", dense_form)
    monkeypatch.setattr(condensed.MPCQP, "dense", no_batch_dense)
    monkeypatch.setattr(validation, "DENSE_CHUNK_BYTES", 2 * validation.dense_bytes(PB))
    chunked = solve_mpc(th, s, None, PB, m.backend, small_batch=False)
    assert sizes == [2, 2, 1]
    assert torch.equal(chunked.value, whole.value) and torch.equal(chunked.active, whole.active)


# ---- 2: strings are not numbers; an overflowing cost -----------------------------------------------
@pytest.mark.parametrize("field,value,rng", [("gamma", "0.9", r"\(0, 1\]"), ("gamma", b"0.9", r"\(0, 1\]"),
                                             ("gamma", np.str_("1"), r"\(0, 1\]"), ("gamma", [0.9], r"\(0, 1\]"),
                                             ("slack_ridge", "1e-6", "> 0"), ("slack_ridge", np.array("1e-6"), "> 0")])
def test_a_string_is_not_a_number_for_gamma_and_slack_ridge(field, value, rng):
    raises_one_line(ValueError, rf"{field} must be a (finite )?number (in )?{rng}, got",
                    lambda: dataclasses.replace(PB, **{field: value}))


@pytest.mark.parametrize("value", [np.float32(0.5), np.float64(0.5), 1, np.int64(1), torch.tensor(0.5),
                                   np.array(0.5)])
def test_real_scalars_of_other_types_are_numbers(value):
    pb = dataclasses.replace(PB, gamma=value, slack_ridge=value)
    assert type(pb.gamma) is float and pb.gamma == float(value) and pb.slack_ridge == float(value)


@pytest.mark.parametrize("field", ["state_cost", "input_cost"])
def test_a_cost_that_overflows_when_squared_is_refused_as_such(field):
    eye = np.eye(2 if field == "state_cost" else 1)
    raises_one_line(ValueError, rf"{field} has entries up to 1e\+300, over 1.34e\+154 .* overflow",
                    lambda: dataclasses.replace(PB, **{field: 1e300 * eye}))
    assert dataclasses.replace(PB, **{field: 1e150 * eye})       # large but squarable: accepted


# ---- smaller: the theta shape message, NaN through load_state_dict --------------------------------
@pytest.mark.parametrize("shape,batch", [((7,), 1), ((1, 7), 1), ((3, 20), 1), ((7,), 2), ((3, 20), 2)])
def test_a_wrong_theta_shape_shows_the_shape_given_and_each_valid_shape_once(shape, batch):
    m = ParametricMPC(PB, **AB)
    p = PB.num_params
    valid = rf"\({p},\) or \(1, {p}\)" if batch == 1 else rf"\({p},\), \(1, {p}\) or \({batch}, {p}\)"
    raises_one_line(ValueError, rf"^theta must have shape {valid}, got {re.escape(str(shape))}$",
                    lambda: m(S1.expand(batch, -1), theta=torch.zeros(shape, dtype=torch.float64)))


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_load_state_dict_refuses_non_finite_parameters_as_set_theta_does(bad):
    src, dst = ParametricMPC(PB, **AB), ParametricMPC(PB, **AB)
    sd = {k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in src.state_dict().items()}
    sd["A"][0, 1] = bad
    before = dst.theta().detach().clone()
    raises_one_line(ValueError, r"the state_dict's parameter 'A' contains NaN or inf", lambda: dst.load_state_dict(sd))
    assert torch.equal(dst.theta().detach(), before)                   # nothing was copied
    outer = torch.nn.Sequential(dst)                                   # as a submodule (a prefixed key)
    raises_one_line(ValueError, r"parameter 'A'",
                    lambda: outer.load_state_dict({f"0.{k}": v for k, v in sd.items()}))
    with pytest.raises(ValueError, match="theta contains NaN or inf"):
        dst.set_theta(dst.problem.flatten(dict(dst.named_parameters())).detach() * bad)
    sd["A"][0, 1] = 0.1
    dst.load_state_dict(sd)                                            # a finite one loads


# ---- 6: J_Q at horizon 1 (no free input left) on the small path ------------------------------------
@pytest.mark.parametrize("states", [[[0.5, 0.0]], [[1.5, -0.3]], [[0.5, 0.0], [1.5, -0.3], [-2.0, 1.0]]],
                         ids=["one", "one-violating", "three"])
def test_j_q_at_horizon_1_on_the_small_path_matches_autograd_and_finite_differences(monkeypatch, states):
    import torch_rlmpc.jacobians as jacobians
    m = ParametricMPC(dataclasses.replace(PB, horizon=1), f=[0.1, -0.2, 0.3], b=[0.01, -0.02], **AB)
    s = torch.tensor(states, dtype=torch.float64)
    a = torch.linspace(-0.7, 0.9, s.shape[0], dtype=torch.float64)[:, None]
    calls = []
    real = jacobians.value_jacobian_small
    monkeypatch.setattr(jacobians, "value_jacobian_small", lambda *x, **k: calls.append(1) or real(*x, **k))
    q, J, res = m.jacobian(s, a)
    assert calls and bool((res.status == 0).all())                 # the small path, every sample OK
    q_ag, J_ag, _ = m.jacobian(s, a, method="autograd")
    torch.testing.assert_close(q, q_ag, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(J, J_ag, rtol=1e-9, atol=1e-10)
    th, eps = m.theta().detach(), 1e-6
    for k in range(th.numel()):
        d = torch.zeros_like(th)
        d[k] = eps
        fd = (m.q_value(s, a, theta=th + d) - m.q_value(s, a, theta=th - d)) / (2 * eps)
        torch.testing.assert_close(J[:, k], fd, rtol=1e-5, atol=1e-6)


# ---- 3: an env's action bounds; 7: Trainer with a theta that requires grad --------------------------
class Plant(gymnasium.Env):
    """A 2-state plant; ``low, high``: its action space's bounds; counts its resets."""

    observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (2,), np.float64)

    def __init__(self, low=-1.0, high=1.0, dtype=np.float64):
        self.action_space = gymnasium.spaces.Box(low, high, (1,), dtype)
        self.resets, self.actions = 0, []

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.resets += 1
        self.x = np.array([0.9, 0.0])
        return self.x.copy(), {}

    def step(self, u):
        self.actions.append(float(u[0]))
        self.x = np.array([self.x[0] + 0.1 * self.x[1], self.x[1] + 0.1 * float(u[0])])
        return self.x.copy(), -float(self.x @ self.x), False, False, {}


NARROW = [(-0.1, 0.1), (-1.0, 0.5), (-0.99, 1.0)]


@pytest.mark.parametrize("low,high", NARROW)
def test_learn_refuses_an_action_space_narrower_than_the_input_bounds_before_any_reset(low, high):
    envs = [Plant(), Plant(low, high)]
    raises_one_line(ValueError, r"env 1: action_space bounds \[.*\] are narrower than the problem's input bounds "
                                r"u_lower \[-1.0\], u_upper \[1.0\]",
                    lambda: learn(ParametricMPC(PB, **AB), envs, strategy="rl", steps=3))
    assert [e.resets for e in envs] == [0, 0]


@pytest.mark.parametrize("low,high", NARROW)
def test_plantbatch_refuses_a_narrower_action_space_given_the_input_bounds(low, high):
    raises_one_line(ValueError, r"env 0: action_space bounds .* narrower",
                    lambda: PlantBatch([Plant(low, high)], 2, 1, u_bounds=(PB.u_lower, PB.u_upper)))


@pytest.mark.parametrize("low,high,dtype", [(-1.0, 1.0, np.float64), (-2.0, np.inf, np.float64),
                                            (-1.0, 1.0, np.float32), (-0.7, 0.7, np.float32)])
def test_an_action_space_as_wide_or_wider_is_fine(low, high, dtype):
    pb = dataclasses.replace(PB, u_lower=[-0.7], u_upper=[0.7]) if low == -0.7 else PB
    env = Plant(low, high, dtype)
    out = learn(ParametricMPC(pb, **AB), [env], strategy="rl", steps=3)
    assert out.history.stage_cost.shape == (1, 3)
    assert env.resets == 1 and len(env.actions) == 3


def test_trainer_refuses_a_narrower_action_space_before_any_reset():
    env = Plant(-0.1, 0.1)
    th = ParametricMPC(PB, **AB).theta().detach().unsqueeze(0)
    with pytest.raises(ValueError, match="narrower"):
        Trainer(PB, th, [env], ["rl"], [0], TrainerConfig(steps=3))
    assert env.resets == 0


def test_trainer_takes_a_theta_that_requires_grad():
    m = ParametricMPC(PB, **AB)
    theta = m.theta().unsqueeze(0)
    assert theta.requires_grad
    history = Trainer(m.problem, theta, [Plant()], ["rl"], [0], TrainerConfig(steps=3)).run()
    assert history.stage_cost.shape == (1, 3) and np.isfinite(history.stage_cost).all()
    assert m.A.grad is None                                   # nothing flowed back into the module


# ---- 8: torch.func.vmap over the module -------------------------------------------------------------
VS = torch.tensor([[0.5, 0.2], [-0.3, 1.0], [0.9, -0.4]], dtype=torch.float64)
VU = torch.tensor([[0.1], [-0.5], [0.7]], dtype=torch.float64)


def test_the_modules_predict_is_vmap_able():
    m = ParametricMPC(PB, b=[0.01, -0.02], **AB)
    out = torch.func.vmap(lambda x, u: m.predict(x[None], u[None])[0])(VS, VU)
    torch.testing.assert_close(out, m.predict(VS, VU), rtol=0, atol=0)
    J = torch.func.vmap(torch.func.jacrev(lambda x, u: m.predict(x[None], u[None])[0]))(VS, VU)
    torch.testing.assert_close(J, m.A.detach().expand(3, 2, 2), rtol=0, atol=0)
    thetas = m.theta().detach() + 0.01 * torch.arange(3, dtype=torch.float64)[:, None]
    out = torch.func.vmap(lambda th: m.predict(VS[:1], VU[:1], theta=th)[0])(thetas)
    torch.testing.assert_close(out, torch.stack([m.predict(VS[:1], VU[:1], theta=t)[0] for t in thetas]))


def test_predict_outside_vmap_still_refuses_non_finite_inputs():
    m = ParametricMPC(PB, **AB)
    bad = VS.clone()
    bad[1, 0] = float("nan")
    raises_one_line(ValueError, "x contains NaN or inf", lambda: m.predict(bad, VU))
    raises_one_line(ValueError, "theta contains NaN or inf",
                    lambda: m.predict(VS, VU, theta=m.theta().detach() * float("nan")))


@pytest.mark.parametrize("call", [
    lambda m: torch.func.vmap(lambda x: m(x[None]).value[0])(VS),
    lambda m: torch.func.vmap(lambda x, u: m.q_value(x[None], u[None])[0])(VS, VU),
    lambda m: torch.func.vmap(lambda x: m.policy(x[None])[0])(VS),
    lambda m: torch.func.vmap(lambda x, u: m.jacobian(x[None], u[None])[1][0])(VS, VU),
    lambda m: torch.func.vmap(lambda th: m(VS[:1], theta=th).value[0])(m.theta().detach().expand(3, -1)),
], ids=["forward", "q_value", "policy", "jacobian", "theta"])
def test_a_solve_under_vmap_is_one_clear_error(call):
    raises_one_line(RuntimeError, r"cannot run under torch.func.vmap: its active-set solver branches on the data",
                    lambda: call(ParametricMPC(PB, **AB)))


def test_grad_and_jacrev_of_a_solve_still_work():
    m = ParametricMPC(PB, **AB)
    x = VS[:1].clone().requires_grad_()
    m(x).value.sum().backward()
    for transform in (torch.func.grad, torch.func.jacrev):
        torch.testing.assert_close(transform(lambda s: m(s[None]).value[0])(VS[0]), x.grad[0])
