"""The point-mass case study: exact discretisation, gymnasium conventions, checkpoints, termination."""
import copy
import io
import itertools
import math
import warnings

import numpy as np
import pytest
import scipy.linalg
import torch
from gymnasium.utils.env_checker import check_env

from torch_rlmpc.cases import pointmass as pm
from torch_rlmpc.cases.pointmass import PointMassEnv

DT, M, C, K = 0.1, 1.0, 0.1, pm.VORTEX_STRENGTH
J = np.array([[0.0, -1.0], [1.0, 0.0]])


def rhs(x, force):
    """The real plant's continuous dynamics, written out from the physics (not from the module)."""
    p, v = x[:2], x[2:]
    wind = K * J @ (p - np.asarray(pm.VORTEX_CENTRE)) + np.asarray(pm.MEAN_WIND)
    return np.concatenate([v, (force - C * v + wind) / M])


def rk4(x, force, n=400):
    h = DT / n
    for _ in range(n):
        k1 = rhs(x, force)
        k2 = rhs(x + 0.5 * h * k1, force)
        k3 = rhs(x + 0.5 * h * k2, force)
        k4 = rhs(x + h * k3, force)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def test_check_env_passes():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(PointMassEnv(), skip_render_check=True)      # no render modes to check
    # the only warnings left are the unbounded observation space's, which the plant convention fixes
    others = [str(w.message) for w in caught if "infinity" not in str(w.message)]
    assert others == []


def test_exact_discretisation_against_rk4():
    A, B, b = pm.true_model()
    rng = np.random.default_rng(0)
    gust_mean = 0.5 * (np.asarray(pm.GUST_LOW) + np.asarray(pm.GUST_HIGH))
    for _ in range(5):
        x = rng.uniform(-2.0, 2.0, 4)
        u = rng.uniform(-1.0, 1.0, 2)
        # no gust: the affine term without the gusts' mean
        np.testing.assert_allclose(rk4(x, u), A @ x + B @ u + b - B @ gust_mean, rtol=0, atol=1e-9)
        # a gust held over the step enters like a force
        g = rng.uniform(pm.GUST_LOW, pm.GUST_HIGH)
        np.testing.assert_allclose(rk4(x, u + g), A @ x + B @ u + b + B @ (g - gust_mean), rtol=0, atol=1e-9)


def test_step_is_the_true_model_plus_the_drawn_gust():
    env = PointMassEnv()
    x, _ = env.reset(seed=3)
    A, B, b = pm.true_model()
    gust_mean = 0.5 * (np.asarray(pm.GUST_LOW) + np.asarray(pm.GUST_HIGH))
    for u in ([0.3, -0.7], [1.0, 1.0], [-1.0, 0.0]):
        twin = copy.deepcopy(env.np_random)
        g = twin.uniform(pm.GUST_LOW, pm.GUST_HIGH)
        x_next, *_ = env.step(np.array(u))
        np.testing.assert_allclose(x_next, A @ x + B @ np.array(u) + b + B @ (g - gust_mean), rtol=0, atol=1e-14)
        x = x_next


def test_nominal_and_poor_models_closed_form():
    a = math.exp(-C * DT / M)
    I, Z = np.eye(2), np.zeros((2, 2))
    A = np.block([[I, DT * I], [Z, a * I]])
    B = np.vstack([Z, (1 - a) / C * I])
    np.testing.assert_allclose(pm.SCENARIOS["nominal"]["A"], A, rtol=0, atol=1e-15)
    np.testing.assert_allclose(pm.SCENARIOS["nominal"]["B"], B, rtol=0, atol=1e-15)
    # its velocity rows are the exact ZOH of m v' = u - c v (the wind-free plant)
    A0, B0 = pm.discretise(np.block([[Z, I], [Z, -C / M * I]]), np.vstack([Z, I / M]), DT)
    np.testing.assert_allclose(A[2:], A0[2:], rtol=0, atol=1e-14)
    np.testing.assert_allclose(B[2:], B0[2:], rtol=0, atol=1e-14)
    # poor: frictionless, twice the mass, so B is about half the true one
    Ap, Bp = pm.SCENARIOS["poor"]["A"], pm.SCENARIOS["poor"]["B"]
    np.testing.assert_allclose(Ap, np.block([[I, DT * I], [Z, I]]), rtol=0, atol=0)
    np.testing.assert_allclose(Bp, np.vstack([DT ** 2 / 4 * I, DT / 2 * I]), rtol=0, atol=1e-15)
    _, Bt, _ = pm.true_model()
    assert 0.49 < Bp[2, 0] / Bt[2, 0] < 0.51
    for scen in pm.SCENARIOS.values():
        assert scen["A"].shape == (4, 4) and scen["B"].shape == (4, 2)
        assert scen["A"].dtype == np.float64 and scen["B"].dtype == np.float64


def test_true_model_shapes_eigenvalues_and_copies():
    A, B, b = pm.true_model()
    assert A.shape == (4, 4) and B.shape == (4, 2) and b.shape == (4,)
    A[0, 0] = 99.0
    assert pm.true_model()[0][0, 0] != 99.0
    Ac, _, _ = pm.continuous_model()
    lam = np.sort_complex(np.linalg.eigvals(Ac))
    lu, ls = pm.LAMBDA_UNSTABLE, pm.LAMBDA_STABLE
    np.testing.assert_allclose(lam, np.sort_complex(np.array([lu, lu.conjugate(), ls, ls.conjugate()])), atol=1e-12)
    assert lu.real > 0 > ls.real
    np.testing.assert_allclose(np.linalg.eigvals(pm.true_model()[0]).real.max(),
                               math.exp(lu.real * DT) * math.cos(lu.imag * DT), rtol=1e-6)


def test_reset_seed_reproducible():
    def rollout(seed, n=20):
        env = PointMassEnv()
        obs, info = env.reset(seed=seed)
        assert info == {} and obs.dtype == np.float64 and obs.shape == (4,)
        np.testing.assert_array_equal(obs, np.asarray(pm.DEFAULT_X0))
        rng = np.random.default_rng(123)
        return np.array([env.step(rng.uniform(-1, 1, 2))[0] for _ in range(n)])

    np.testing.assert_array_equal(rollout(7), rollout(7))
    assert not np.array_equal(rollout(7), rollout(8))
    env = PointMassEnv(x0=(0.2, 0.3, 0.0, 0.1))
    np.testing.assert_array_equal(env.reset(seed=0)[0], [0.2, 0.3, 0.0, 0.1])
    obs = env.reset()[0]
    obs[0] = 5.0                                   # the returned observation is a copy
    assert env.step(np.zeros(2))[0][0] < 1.0
    with pytest.raises(ValueError, match="x0"):
        PointMassEnv(x0=(0.0, 0.0, np.nan, 0.0))


def test_get_set_state_continues_bit_for_bit():
    env = PointMassEnv()
    env.reset(seed=11)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (30, 2))
    for a in actions[:10]:
        env.step(a)
    buf = io.BytesIO()
    torch.save(env.get_state(), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)
    rest = [env.step(a) for a in actions[10:]]
    other = PointMassEnv()
    other.reset(seed=999)
    other.set_state(state)
    again = [other.step(a) for a in actions[10:]]
    for (o1, r1, t1, _, i1), (o2, r2, t2, _, i2) in zip(rest, again):
        assert np.array_equal(o1, o2) and r1 == r2 and t1 == t2 and i1 == i2
    # the snapshot holds only plain types and does not alias the environment
    snap = env.get_state()
    assert isinstance(snap["x"], list) and all(type(v) is float for v in snap["x"])
    env.step(actions[0])
    assert snap != env.get_state()
    with pytest.raises(ValueError):
        other.set_state({"x": None})


@pytest.mark.parametrize("bad", [np.zeros(3), np.zeros((1, 2)), [0.0], [np.nan, 0.0], [0.0, np.inf],
                                 [1.0 + 1e-9, 0.0], [0.0, -1.0 - 1e-9], ["a", "b"], None])
def test_bad_actions_raise(bad):
    env = PointMassEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        env.step(bad)


def test_actions_within_tolerance_are_accepted_and_step_needs_reset():
    env = PointMassEnv()
    with pytest.raises(RuntimeError):
        env.step(np.zeros(2))
    env.reset(seed=0)
    obs, *_ = env.step([1.0 + 1e-13, -1.0 - 1e-13])
    assert obs.shape == (4,) and np.all(np.isfinite(obs))


def test_reward_is_minus_stage_cost():
    env = PointMassEnv(x0=(-0.2, 1.3, 0.5, -0.5))
    env.reset(seed=0)
    u = np.array([0.4, -0.6])
    expected = (0.04 + 1.69 + 0.1 * (0.25 + 0.25)) + 0.1 * (0.16 + 0.36) + 100.0 * (0.2 + 0.3)
    _, reward, terminated, truncated, info = env.step(u)
    assert info == {"stage_cost": pytest.approx(expected, rel=1e-14)}
    assert reward == -info["stage_cost"] and terminated is False and truncated is False
    x = np.array([0.5, 0.5, 3.0, -4.0])                  # inside the box: no slack, velocities unbounded
    assert pm.stage_cost(x, np.zeros(2)) == pytest.approx(0.25 + 0.25 + 0.1 * 25.0, rel=1e-14)


def test_problem_kwargs_and_safety_box():
    kw = pm.problem_kwargs()
    assert set(kw) == {"nx", "nu", "horizon", "gamma", "state_cost", "input_cost", "x_lower", "x_upper",
                       "slack_weight", "u_lower", "u_upper"}
    assert (kw["nx"], kw["nu"], kw["horizon"], kw["gamma"]) == (4, 2, pm.HORIZON, pm.GAMMA)
    shapes = {"state_cost": (4, 4), "input_cost": (2, 2), "x_lower": (4,), "x_upper": (4,),
              "slack_weight": (4,), "u_lower": (2,), "u_upper": (2,)}
    for k, s in shapes.items():
        assert kw[k].shape == s and kw[k].dtype == np.float64
    assert np.isfinite(kw["x_lower"][:2]).all() and np.isinf(kw["x_lower"][2:]).all()
    assert (kw["x_lower"] < kw["x_upper"]).all()
    env = PointMassEnv()
    np.testing.assert_array_equal(env.action_space.low, kw["u_lower"])
    np.testing.assert_array_equal(env.action_space.high, kw["u_upper"])
    lo, hi = env.safety_box
    assert len(lo) == len(hi) == 4
    assert all(lo[i] < pm.X_LOWER[i] for i in range(2)) and all(hi[i] > pm.X_UPPER[i] for i in range(2))
    # the rollback box lies well inside the region the plant can still be brought back from
    assert max(abs(pm.unstable_mode(np.array(v))) for v in itertools.product(*zip(lo, hi))) < 0.7 * pm.ESCAPE_LIMIT


def test_terminated_when_lost_or_not_finite():
    env = PointMassEnv()
    env.reset(seed=0)
    assert env.step(np.zeros(2))[2] is False
    # at rest, 6 m from the vortex centre: still inside the escape limit; at 7 m: lost
    for r, lost in ((6.0, False), (7.0, True)):
        env = PointMassEnv(x0=(0.5 + r, 0.5, 0.0, 0.0))
        env.reset(seed=0)
        assert env.step(np.zeros(2))[2] is lost
    env = PointMassEnv(x0=(1e300, 0.0, 1e300, 0.0))
    env.reset(seed=0)
    with np.errstate(over="ignore", invalid="ignore"):
        _, _, terminated, *_ = env.step(np.zeros(2))
    assert terminated is True


def test_escape_is_for_good():
    """Past ESCAPE_LIMIT, |eta| grows over a step whatever the (admissible) force and gust."""
    rng = np.random.default_rng(1)
    A, B, _ = pm.true_model()
    _, _, f = pm.continuous_model()
    forces = [np.array(c) for c in itertools.product((-1.0, 1.0), repeat=2)] + list(rng.uniform(-1, 1, (4, 2)))
    gusts = [np.array(c) for c in itertools.product(*zip(pm.GUST_LOW, pm.GUST_HIGH))]
    checked = 0
    while checked < 200:
        x = rng.normal(size=4) * 4.0
        eta = abs(pm.unstable_mode(x))
        if not pm.ESCAPE_LIMIT < eta < 1.5 * pm.ESCAPE_LIMIT:
            continue
        for u, g in itertools.product(forces, gusts):
            assert abs(pm.unstable_mode(A @ x + B @ (u + f + g))) > eta
        checked += 1


def test_nominal_controller_rides_outside_the_box():
    """The case study matters: the nominal model's LQR settles outside the box; the true model's
    one-step prediction is far better than the nominal one's."""
    An, Bn = pm.SCENARIOS["nominal"]["A"], pm.SCENARIOS["nominal"]["B"]
    Q, R = pm.STATE_COST, pm.INPUT_COST
    P = scipy.linalg.solve_discrete_are(An, Bn, Q, R)
    Kn = np.linalg.solve(R + Bn.T @ P @ Bn, Bn.T @ P @ An)
    A, B, b = pm.true_model()
    env = PointMassEnv()
    x, _ = env.reset(seed=0)
    outside, err_nom, err_true = 0, [], []
    for t in range(300):
        u = np.clip(-Kn @ x, -1.0, 1.0)
        x_next, _, terminated, *_ = env.step(u)
        assert not terminated
        outside += t >= 100 and bool(np.any(x_next[:2] < pm.X_LOWER[:2]) or np.any(x_next[:2] > pm.X_UPPER[:2]))
        err_nom.append(x_next - An @ x - Bn @ u)
        err_true.append(x_next - A @ x - B @ u - b)
        x = x_next
    assert outside > 0.9 * 200
    rms = lambda e: np.sqrt((np.array(e) ** 2).mean(0))
    assert (rms(err_nom) > 2.0 * rms(err_true)).all()
