"""The batched trainer: equivalence with single runs and with ``learn``, learning signals, guards, logging."""
import dataclasses

import numpy as np
import pytest
import torch

from .helpers import PROBLEM, make_trainer, scenario_theta
from torch_rlmpc import ParametricMPC, Trainer, TrainerConfig, learn
from torch_rlmpc.learning.history import moving_average
from torch_rlmpc.cases import paper
from torch_rlmpc.cases.paper import SAFETY_BOX, PaperPlant


def test_batched_runs_equal_separate_runs():
    runs = [("nominal", "rl", 0), ("poor", "sum", 1), ("nominal", "hierarchical", 2)]
    cfg = TrainerConfig(steps=25, exploration="gaussian", exploration_scale=0.1)
    batched = make_trainer(runs, cfg).run()
    for r, spec in enumerate(runs):
        single = make_trainer([spec], cfg).run()
        np.testing.assert_allclose(batched.states[r], single.states[0], rtol=0, atol=1e-9)
        np.testing.assert_allclose(batched.theta[r], single.theta[0], rtol=0, atol=1e-9)
        np.testing.assert_allclose(batched.stage_cost[r], single.stage_cost[0], rtol=0, atol=1e-9)


def test_same_seed_is_reproducible():
    cfg = TrainerConfig(steps=15, exploration="uniform", exploration_scale=0.2)
    a = make_trainer([("nominal", "svd", 4)], cfg).run()
    b = make_trainer([("nominal", "svd", 4)], cfg).run()
    assert np.array_equal(a.states, b.states) and np.array_equal(a.theta, b.theta)
    c = make_trainer([("nominal", "svd", 5)], cfg).run()
    assert not np.array_equal(a.states, c.states)


def test_learn_is_the_trainer_on_copies_of_the_mpc():
    mpc = ParametricMPC("poor")
    before = mpc.theta().detach().clone()
    cfg = TrainerConfig(steps=999, exploration="gaussian", exploration_scale=0.05)
    out = learn(mpc, [PaperPlant(), PaperPlant()], strategy=["sum", "nullspace"], steps=20, seed=3, config=cfg,
                true_model=paper.true_model())
    ref = make_trainer([("poor", "sum", 3), ("poor", "nullspace", 4)], dataclasses.replace(cfg, steps=20, seed=3)).run()
    for name in ("states", "theta", "stage_cost", "param_error", "actions"):
        assert np.array_equal(getattr(out.history, name), getattr(ref, name), equal_nan=True), name
    assert out.history.stage_cost.shape == (2, 20)
    assert torch.equal(mpc.theta().detach(), before)                       # the given MPC is not modified
    for r, m in enumerate(out.mpcs):
        assert m is not mpc and m.problem == mpc.problem
        np.testing.assert_allclose(m.theta().detach().numpy(), out.history.theta[r], rtol=0, atol=1e-12)
    one = learn(mpc, PaperPlant(), strategy="rl", steps=5)                  # one env: one run
    assert len(one.mpcs) == 1 and one.history.states.shape == (1, 6, 2)
    with pytest.raises(TypeError, match="ParametricMPC"):
        learn(object(), PaperPlant(), strategy="rl", steps=5)


def test_actions_stay_in_bounds_and_S_stays_psd():
    cfg = TrainerConfig(steps=20, exploration="gaussian", exploration_scale=2.0)
    h = make_trainer([("poor", "sum", 0), ("nominal", "orthogonal", 1)], cfg).run()
    assert np.abs(h.actions).max() <= 1.0 and h.actions.shape == (2, 20, 1)
    S = torch.tensor(h.theta[:, PROBLEM.param_slices["S"]]).view(-1, 2, 2)
    assert torch.allclose(S, S.transpose(-1, -2))
    assert torch.linalg.eigvalsh(S).min() >= -1e-12


def test_step_norm_cap_holds():
    cfg = TrainerConfig(steps=20, max_step_norm=1e-3, update_every=1, alpha=1.0, beta=1.0, lambda_q=1e-3)
    h = make_trainer([("poor", "sum", 0)], cfg).run()
    assert np.nanmax(h.step_norm) <= 1e-3 * (1 + 1e-9)
    assert np.nanmax(h.step_norm) > 0.5e-3                  # the cap acted


def test_rl_learns_in_the_nominal_scenario():
    """The baseline lowers the 100-step average stage cost against the same run with alpha = 0."""
    steps = 300
    learned = make_trainer([("nominal", "rl", 0)], TrainerConfig(steps=steps)).run()
    # alpha = 0 freezes theta: the same closed loop without learning (one update only, to save time)
    frozen = make_trainer([("nominal", "rl", 0)], TrainerConfig(steps=steps, alpha=0.0, update_every=steps)).run()
    assert np.allclose(frozen.theta, scenario_theta("nominal").numpy()[None], atol=1e-12)
    ma_learn = moving_average(learned.stage_cost)[0, -1]
    ma_frozen = moving_average(frozen.stage_cost)[0, -1]
    assert ma_learn < 0.5 * ma_frozen


def test_sysid_lowers_the_parameter_error_in_the_poor_scenario():
    h = make_trainer([("poor", "sum", 0), ("poor", "rl", 0)], TrainerConfig(steps=150)).run()
    with_id, without = h.param_error[0], h.param_error[1]
    assert with_id[-1] < 0.5 * without[-1]
    assert with_id[-1] < with_id[0]
    A, B, b = paper.true_model()
    true = np.concatenate([A.ravel(), B.ravel(), b])
    assert h.param_error[0, -1] == pytest.approx(np.linalg.norm(h.theta[0, PROBLEM.model_slice] - true), rel=1e-12)
    # without a true model there is no parameter error to record
    none = make_trainer([("poor", "sum", 0)], TrainerConfig(steps=3), true_model=None).run()
    assert np.isnan(none.param_error).all()


def test_tensorboard_logs_the_tags(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    dirs = [str(tmp_path / "a"), str(tmp_path / "b")]
    cfg = TrainerConfig(steps=20, log_every=5)
    tr = make_trainer([("nominal", "rl", 0), ("poor", "nullspace", 0)], cfg, logdirs=dirs)
    tr.run()
    tr.loggers.hparams(tr.hparams(), {"final_cost": np.array([1.0, 2.0])})
    tr.close()
    ea = EventAccumulator(dirs[1])
    ea.Reload()
    tags = set(ea.Tags()["scalars"])
    for tag in ("charts/stage_cost", "charts/stage_cost_ma100", "losses/td_abs_ma100", "losses/model_residual",
                "charts/param_error", "params/A[0,0]", "params/x_ub[1]", "params/S[0,1]", "steps/dq_norm",
                "steps/df_norm", "steps/step_norm", "counters/solver_failures", "counters/rollbacks"):
        assert tag in tags, tag
    assert "params/S[1,0]" not in tags                  # S is symmetric: its lower triangle is left out
    assert [e.step for e in ea.Scalars("charts/stage_cost")] == [5, 10, 15, 20]
    assert [tr.hparams()[r]["strategy"] for r in range(2)] == ["rl", "nullspace"]


def test_moving_average():
    x = np.arange(1.0, 301.0)[None]
    ma = moving_average(x, 100)
    assert ma[0, 0] == 1.0 and ma[0, 99] == 50.5 and ma[0, 299] == np.mean(np.arange(201.0, 301.0))
    y = np.array([[1.0, np.nan, 3.0]])
    assert np.allclose(moving_average(y, 2), [[1.0, 1.0, 3.0]])


BAD_CONFIGS = [
    (dict(steps=0), "steps"), (dict(batch_size=-1), "batch_size"), (dict(alpha=-0.1), "alpha"),
    (dict(lambda_q=0.0), "lambda_q"), (dict(lambda_f=-1.0), "lambda_f"), (dict(beta=float("nan")), "beta"),
    (dict(exploration="boltzmann"), "exploration"), (dict(max_step_norm=0.0), "max_step_norm"),
    (dict(backend="gurobi"), "valid backends"), (dict(fault_rate=1.5), "fault_rate"),
    (dict(svd_k=-2), "svd_k"), (dict(device="tpu"), "device"),
    (dict(hier_lambda=0.0), "hier_lambda"), (dict(max_model_step_norm=-1.0), "max_model_step_norm"),
    (dict(guard_low=(0.0, 0.0)), "together"), (dict(guard_low=(1.0, 0.0), guard_high=(0.0, 1.0)), "guard_low"),
    (dict(guard_cost_factor=1.0), "guard_cost_factor"), (dict(guard_shrink=0.0), "guard_shrink"),
    (dict(guard_window=0), "guard_window"),
]


@pytest.mark.parametrize("kwargs,msg", BAD_CONFIGS, ids=[m for _, m in BAD_CONFIGS])
def test_bad_config_values(kwargs, msg):
    with pytest.raises(ValueError) as info:
        TrainerConfig(**kwargs)
    assert msg in str(info.value)


def _trainer_with(**changes):
    args = dict(problem=PROBLEM, theta=scenario_theta("nominal")[None], envs=[PaperPlant()], strategies=["rl"],
                seeds=[0])
    args.update(changes)
    return Trainer(**args)


def _pointmass_env():
    from torch_rlmpc.cases.pointmass import PointMassEnv
    return PointMassEnv()


BAD_RUNS = [
    pytest.param(lambda: _trainer_with(strategies=["adam"]), "valid strategies", id="unknown strategy"),
    pytest.param(lambda: make_trainer([("great", "rl", 0)]), "valid scenarios", id="unknown scenario"),
    pytest.param(lambda: _trainer_with(theta=torch.zeros(1, 19, dtype=torch.float64)), "theta must have shape",
                 id="theta width"),
    pytest.param(lambda: _trainer_with(theta=torch.zeros(20, dtype=torch.float64)), "theta must have shape",
                 id="theta 1-D"),
    pytest.param(lambda: _trainer_with(strategies=["rl", "sum"]), "one entry per run", id="strategies per run"),
    pytest.param(lambda: _trainer_with(seeds=[0, 1]), "one entry per run", id="seeds per run"),
    pytest.param(lambda: _trainer_with(envs=[PaperPlant(), PaperPlant()]), "one environment per run",
                 id="envs per run"),
    pytest.param(lambda: _trainer_with(envs=[_pointmass_env()]), "observation_space", id="env of another size"),
    pytest.param(lambda: _trainer_with(envs=[object()]), "gymnasium.Env", id="no env"),
    pytest.param(lambda: _trainer_with(true_model=(np.eye(2), np.zeros((2, 1)), np.zeros(3))), "true_model",
                 id="true model size"),
    pytest.param(lambda: _trainer_with(seeds=[-3]), "seed", id="negative seed"),
]


@pytest.mark.parametrize("call,msg", BAD_RUNS)
def test_bad_runs_raise_clear_errors(call, msg):
    with pytest.raises((ValueError, TypeError)) as info:
        call()
    assert msg in str(info.value)


def test_default_safety_box_is_the_envs():
    tr = make_trainer([("nominal", "rl", 0)], TrainerConfig(steps=1))
    assert tr.guard.low.tolist() == list(SAFETY_BOX[0]) and tr.guard.high.tolist() == list(SAFETY_BOX[1])
    cfg = TrainerConfig(steps=1, guard_low=(-1.0, -1.0), guard_high=(1.0, 1.0))
    assert make_trainer([("nominal", "rl", 0)], cfg).guard.high.tolist() == [1.0, 1.0]


def test_a_lost_run_stops_and_does_not_disturb_the_others():
    cfg = TrainerConfig(steps=40)
    runs = [("nominal", "sum", 0), ("nominal", "rl", 1)]
    # run 0 starts beyond the escape limit's reach: x_2 = 2.1 grows whatever the input
    tr = make_trainer(runs, cfg, envs=[PaperPlant(x0=(0.0, 2.1)), PaperPlant()])
    h = tr.run(40)
    assert h.terminated_at.tolist() == [1, -1]
    assert np.all(h.states[0, 1:] == h.states[0, 1])          # frozen where it was lost
    assert np.isnan(h.stage_cost[0, 1:]).all() and np.isfinite(h.stage_cost[1]).all()
    assert h.solver_failures[0] == 0 and h.rejected_steps[0] == 0
    assert np.isfinite(h.theta[0]).all()
    np.testing.assert_array_equal(h.theta[0], scenario_theta("nominal").numpy())   # untouched after the loss
    alone = make_trainer([runs[1]], cfg).run(40)
    np.testing.assert_allclose(h.states[1], alone.states[0], rtol=0, atol=1e-9)
    np.testing.assert_allclose(h.theta[1], alone.theta[0], rtol=0, atol=1e-9)


def test_guard_nan_to_num_is_numpys():
    """The guard's three-ufunc nan_to_num gives numpy's bytes (NaN, +-inf, -0.0, extremes)."""
    from torch_rlmpc.learning.guard import _nan_to_num
    rng = np.random.default_rng(0)
    for _ in range(300):
        c = rng.normal(size=6) * 10.0 ** rng.integers(-300, 300, 6)
        for v, p in ((np.nan, 0.2), (np.inf, 0.1), (-np.inf, 0.1), (-0.0, 0.1)):
            c[rng.random(6) < p] = v
        for nan in (0.0, np.inf):
            assert _nan_to_num(c, nan).tobytes() == np.nan_to_num(c, nan=nan).tobytes()


def test_paper_step_batch_checks_like_step():
    """The batch's one vectorised action check refuses what a plant's own step refuses, with its error."""
    envs = [PaperPlant(), PaperPlant()]
    for k, env in enumerate(envs):
        env.reset(seed=k)
    with pytest.raises(ValueError, match="action must be 1 finite number"):
        PaperPlant.step_batch(envs, np.array([[0.5], [np.nan]]))
    with pytest.raises(ValueError, match="action must be 1 finite number"):
        PaperPlant.step_batch(envs, np.array([[1.5], [0.0]]))
    with pytest.raises(RuntimeError, match="reset"):
        PaperPlant.step_batch([PaperPlant()], np.array([[0.0]]))
    a, b = [PaperPlant() for _ in range(2)]
    a.reset(seed=4), b.reset(seed=4)
    x2, cost, lost = PaperPlant.step_batch([a], np.array([[0.3]]))
    obs, _, term, _, info = b.step(np.array([0.3]))
    assert x2[0].tobytes() == obs.tobytes() and cost[0] == info["stage_cost"] and lost[0] == term
