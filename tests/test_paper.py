"""The paper's case study (torch_rlmpc.cases.paper): the real process as a gymnasium environment, its
dynamics, stage cost, disturbance statistics and seeding, the batched step, and the preset's data."""
import io
import math
import warnings

import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from .helpers import PROBLEM
from torch_rlmpc.cases import paper
from torch_rlmpc.learning.envs import PlantBatch
from torch_rlmpc.cases.paper import ESCAPE_LIMIT, SAFETY_BOX, TRUE_A, TRUE_B, PaperPlant

A, B, b = paper.true_model()


def stage_cost(x, u):
    """Lbar written out: ||x||^2 + 0.5 ||u||^2 + 100 (violations of [0, -1] <= x <= [1, 1])."""
    x, u = np.atleast_2d(x), np.atleast_2d(u)
    viol = np.maximum(np.array([0.0, -1.0]) - x, 0) + np.maximum(x - np.array([1.0, 1.0]), 0)
    return (x * x).sum(-1) + 0.5 * (u * u).sum(-1) + 100.0 * viol.sum(-1)


def test_check_env_passes():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(PaperPlant(), skip_render_check=True)      # no render modes to check
    # the only warnings left are the unbounded observation space's (a plant's state has no box)
    others = [str(w.message) for w in caught if "infinity" not in str(w.message)]
    assert others == []


def test_disturbance_mean_and_support():
    envs = [PaperPlant() for _ in range(4)]
    for k, env in enumerate(envs):
        env.reset(seed=k)
    es = []
    for _ in range(2500):
        for env in envs:                          # from x = 0 with u = 0 the next state is (e_t, 0)
            env.state = np.zeros(2)
        X2, _, _ = PaperPlant.step_batch(envs, np.zeros((4, 1)))
        es.append(X2[:, 0])
        assert (X2[:, 1] == 0.0).all()            # x_2 is not disturbed
    e = np.concatenate(es)
    assert e.min() >= -0.1 and e.max() <= 0.0
    # mean -0.05, std of U[-0.1, 0] is 0.1/sqrt(12); 10^4 draws: 5 standard errors is 1.4e-3
    assert abs(float(e.mean()) + 0.05) < 5 * (0.1 / np.sqrt(12)) / np.sqrt(e.size)
    np.testing.assert_array_equal(b, [-0.05, 0.0])
    np.testing.assert_array_equal(A, [[0.9, 0.35], [0.0, 1.1]])
    np.testing.assert_array_equal(B, [[0.0813], [0.2]])


def test_reset_seed_gives_the_old_plants_disturbance_stream():
    """reset(seed) draws e_t from np.random.default_rng(seed).uniform(-0.1, 0), one per step, as the
    old LinearPlant did: from x = 0 and u = 0 the next state is exactly (e_t, 0)."""
    for seed in (0, 3, 12345):
        ref = np.random.default_rng(seed)
        single, batched = PaperPlant(x0=(0.0, 0.0)), PaperPlant(x0=(0.0, 0.0))
        single.reset(seed=seed)
        batched.reset(seed=seed)
        for _ in range(50):
            e = ref.uniform(-0.1, 0.0)
            single.state = np.zeros(2)
            batched.state = np.zeros(2)
            x, *_ = single.step(np.zeros(1))
            X, _, _ = PaperPlant.step_batch([batched], np.zeros((1, 1)))
            assert x[0] == e and x[1] == 0.0 and X[0, 0] == e and X[0, 1] == 0.0


def test_dynamics_are_the_true_model_plus_disturbance():
    env = PaperPlant(x0=(0.4, -0.3))
    x, info = env.reset(seed=1)
    assert info == {} and x.dtype == np.float64 and x.shape == (2,)
    np.testing.assert_array_equal(x, [0.4, -0.3])
    e = np.random.default_rng(1).uniform(-0.1, 0.0)
    u = np.array([0.5])
    x1, reward, term, trunc, info = env.step(u)
    np.testing.assert_allclose(x1, A @ x + B @ u + np.array([e, 0.0]), rtol=0, atol=1e-15)
    assert info == {"stage_cost": pytest.approx(float(stage_cost(x, u)[0]), rel=1e-14)}
    assert reward == -info["stage_cost"]
    assert term is False and trunc is False
    x1[0] = 5.0                                   # the returned observation is a copy
    assert env.state[0] != 5.0


def test_stage_cost_closed_form():
    x = np.array([[0.5, 0.5], [-0.2, 0.0], [0.0, 1.5]])
    u = np.array([[1.0], [0.0], [-0.5]])
    expected = np.array([0.5 + 0.5, 0.04 + 100 * 0.2, 2.25 + 0.125 + 100 * 0.5])
    np.testing.assert_allclose(stage_cost(x, u), expected, rtol=1e-14)
    # the env's stage cost, the batched step's and the problem's baseline stage cost are all Lbar
    envs = [PaperPlant(x0=xi) for xi in x]
    for env in envs:
        env.reset(seed=0)
    costs = []
    for xi, ui in zip(x, u):
        single = PaperPlant(x0=xi)
        single.reset(seed=0)
        costs.append(single.step(ui)[4]["stage_cost"])
    np.testing.assert_allclose(costs, expected, rtol=1e-14)
    _, c, _ = PaperPlant.step_batch(envs, u)
    np.testing.assert_allclose(c, expected, rtol=1e-14)
    np.testing.assert_allclose(PROBLEM.stage_cost(torch.tensor(x), torch.tensor(u)).numpy(), expected, rtol=1e-14)


def rollout(envs, seeds, steps=30, batched=True):
    for env, s in zip(envs, seeds):
        env.reset(seed=s)
    xs, cs, ts = [], [], []
    for t in range(steps):
        u = np.full((len(envs), 1), 0.3 * np.sin(t))
        if batched:
            x, c, term = PaperPlant.step_batch(envs, u)
        else:
            out = [env.step(ui) for env, ui in zip(envs, u)]
            x = np.stack([o[0] for o in out])
            c = np.array([o[4]["stage_cost"] for o in out])
            term = np.array([o[2] for o in out])
        xs.append(x.copy())
        cs.append(c)
        ts.append(term)
    return np.stack(xs, 1), np.stack(cs, 1), np.stack(ts, 1)


def test_seeding_is_reproducible_and_step_batch_matches_stepping_each_env():
    seeds = [3, 7, 11]
    batch = rollout([PaperPlant() for _ in seeds], seeds)
    again = rollout([PaperPlant() for _ in seeds], seeds)
    singles = rollout([PaperPlant() for _ in seeds], seeds, batched=False)
    for k in range(3):
        assert np.array_equal(batch[k], again[k])
    # exactly the same trajectories (one elementwise formula for both paths)
    assert np.array_equal(batch[0], singles[0]) and np.array_equal(batch[1], singles[1])
    assert np.array_equal(batch[2], singles[2])
    for r, s in enumerate(seeds):
        alone = rollout([PaperPlant()], [s])
        assert np.array_equal(alone[0][0], rollout([PaperPlant()], [s], batched=False)[0][0])  # R = 1: exact
        assert np.array_equal(batch[0][r], alone[0][0])
    assert not np.array_equal(batch[0][0], batch[0][1])


def test_step_batch_gives_exactly_the_numbers_of_stepping_each_env():
    X0 = [[-0.4, -0.15], [-0.94, -0.75], [0.34, 0.29]]
    U = np.array([[0.23], [-0.23], [0.99]])
    singles, batched = [PaperPlant(x0=x) for x in X0], [PaperPlant(x0=x) for x in X0]
    for env in singles + batched:
        env.reset(seed=0)
    one_by_one = [env.step(u) for env, u in zip(singles, U)]
    X2, cost, term = PaperPlant.step_batch(batched, U)
    assert np.array_equal(np.stack([o[0] for o in one_by_one]), X2)
    assert np.array_equal(np.array([o[4]["stage_cost"] for o in one_by_one]), cost)
    assert np.array_equal(np.array([o[2] for o in one_by_one]), term)
    seeds = [3, 7, 11]
    for a, b_ in zip(rollout([PaperPlant() for _ in seeds], seeds),
                     rollout([PaperPlant() for _ in seeds], seeds, batched=False)):
        assert np.array_equal(a, b_)


class LoopedPlant(PaperPlant):
    """The paper's plant without its batched step: PlantBatch steps it env by env."""
    step_batch = None


def test_plant_batch_fast_path_equals_the_loop_and_skips_dead_runs():
    seeds = [2, 5, 9]
    fast = PlantBatch([PaperPlant() for _ in seeds], 2, 1)
    slow = PlantBatch([LoopedPlant() for _ in seeds], 2, 1)
    assert fast._batch_step is not None and slow._batch_step is None
    assert fast.safety_box == SAFETY_BOX == PaperPlant.safety_box
    assert torch.equal(fast.reset(seeds), slow.reset(seeds))
    alive = np.array([True, False, True])
    for t in range(20):
        u = torch.full((3, 1), 0.5 * math.cos(t), dtype=torch.float64)
        xf, cf, tf = fast.step(u, alive)
        xs, cs, ts = slow.step(u, alive)
        # exactly: one elementwise formula serves both paths
        assert torch.equal(xf, xs)
        np.testing.assert_array_equal(cf.numpy(), cs.numpy())   # NaN where dead, in both
        assert np.array_equal(tf, ts) and not tf[1]
        assert torch.isnan(cf[1]) and torch.equal(xf[1], torch.tensor(paper.DEFAULT_X0, dtype=torch.float64))
    with pytest.raises(ValueError, match="observation_space"):
        PlantBatch([PaperPlant()], 3, 1)
    with pytest.raises(ValueError, match="one seed per env"):
        fast.reset([0])


def test_state_roundtrip_continues_bit_for_bit():
    env = PaperPlant()
    env.reset(seed=5)
    for _ in range(7):
        env.step(np.array([0.2]))
    buf = io.BytesIO()
    torch.save(env.get_state(), buf)                          # plain data: a safe checkpoint entry
    buf.seek(0)
    snap = torch.load(buf, weights_only=True)
    a = [env.step(np.array([0.1 * k])) for k in range(10)]
    other = PaperPlant()
    other.reset(seed=99)
    other.set_state(snap)
    b_ = [other.step(np.array([0.1 * k])) for k in range(10)]
    for (o1, r1, t1, _, i1), (o2, r2, t2, _, i2) in zip(a, b_):
        assert np.array_equal(o1, o2) and r1 == r2 and t1 == t2 and i1 == i2
    assert all(type(v) is float for v in env.get_state()["state"])


@pytest.mark.parametrize("u", [np.array([1.5]), np.array([np.nan]), np.zeros(2), "a", None])
def test_plant_rejects_bad_inputs(u):
    env = PaperPlant()
    env.reset(seed=0)
    before, rng_before = env.state.copy(), env.np_random.bit_generator.state
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        env.step(u)
    assert np.array_equal(env.state, before)
    # the batched step checks every action before it draws or moves anything
    envs = [PaperPlant(), PaperPlant()]
    for k, e in enumerate(envs):
        e.reset(seed=k)
    rngs = [e.np_random.bit_generator.state for e in envs]
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        PaperPlant.step_batch(envs, np.array([[0.0], [1.5]]))
    assert all(e.np_random.bit_generator.state == r for e, r in zip(envs, rngs))
    assert all(np.array_equal(e.state, np.asarray(paper.DEFAULT_X0)) for e in envs)
    assert env.np_random.bit_generator.state == rng_before


def test_actions_within_rounding_of_the_bounds_are_accepted():
    env = PaperPlant()
    env.reset(seed=0)
    x, *_ = env.step(np.array([1.0 + 1e-13]))
    assert np.isfinite(x).all()


def test_x0_is_validated():
    with pytest.raises(ValueError, match="x0"):
        PaperPlant(x0=(0.0, float("inf")))
    with pytest.raises(ValueError, match="x0"):
        PaperPlant(x0=(0.0, 0.1, 0.2))


def test_step_before_reset():
    with pytest.raises(RuntimeError):
        PaperPlant().step(np.zeros(1))


def test_terminated_marks_the_unrecoverable_states():
    # x_2+ = 1.1 x_2 + 0.2 u: past u_max |b_2| / (a_22 - 1) = 0.2 / 0.1 no admissible input brings x_2 back
    assert TRUE_A[1, 0] == 0.0
    assert abs(ESCAPE_LIMIT - abs(TRUE_B[1, 0]) * 1.0 / (TRUE_A[1, 1] - 1.0)) < 1e-12
    # x_2 = 1.9 can still be pulled back with u = -1; 2.05 grows whatever u is
    envs = [PaperPlant(x0=(0.0, 1.9)), PaperPlant(x0=(0.0, 2.05)), PaperPlant(x0=(0.0, -2.05))]
    for k, env in enumerate(envs):
        env.reset(seed=k)
    x, _, term = PaperPlant.step_batch(envs, np.array([[-1.0], [-1.0], [1.0]]))
    assert term.tolist() == [False, True, True]
    assert x[0, 1] < 1.9 and x[1, 1] > 2.05 and x[2, 1] < -2.05
    single = PaperPlant(x0=(0.0, 2.05))
    single.reset(seed=0)
    assert single.step(np.array([-1.0]))[2] is True
    huge = PaperPlant(x0=(1e308, 1e308))
    huge.reset(seed=0)
    with np.errstate(over="ignore", invalid="ignore"):
        assert huge.step(np.array([0.0]))[2] is True


def test_preset_problem_scenarios_and_safety_box():
    assert PaperPlant.problem is PROBLEM
    assert (PROBLEM.nx, PROBLEM.nu, PROBLEM.horizon, PROBLEM.gamma) == (2, 1, 10, 0.9)
    assert PROBLEM.x_lower == (0.0, -1.0) and PROBLEM.x_upper == (1.0, 1.0)
    assert PROBLEM.slack_weight == (100.0, 100.0) and PROBLEM.u_lower == (-1.0,) and PROBLEM.u_upper == (1.0,)
    assert PROBLEM.state_cost == ((1.0, 0.0), (0.0, 1.0)) and PROBLEM.input_cost == ((0.5,),)
    assert sorted(paper.SCENARIOS) == ["nominal", "poor"]
    with pytest.raises(ValueError, match="valid scenarios"):
        paper.initial_model("great")
    m = paper.true_model()
    m[0][0, 0] = 7.0                                   # copies
    assert paper.TRUE_A[0, 0] == 0.9
    lo, hi = SAFETY_BOX
    # the rollback box contains the MPC's bounds and lies inside the region the plant can be brought back from
    assert all(lo[k] <= PROBLEM.x_lower[k] and hi[k] >= PROBLEM.x_upper[k] for k in range(2))
    assert max(abs(lo[1]), abs(hi[1])) < ESCAPE_LIMIT
