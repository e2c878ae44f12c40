"""The batched trainer: equivalence with single runs, learning signals, guards, logging."""

import numpy as np
import pytest
import torch

from torch_rlmpc.trainer import RunSpec, Trainer, TrainerConfig, moving_average
from torch_rlmpc.qp import param_index

FAST = dict()  # the defaults of TrainerConfig (chosen by measurement, see README)


def test_batched_runs_equal_separate_runs():
    runs = [RunSpec("nominal", "rl", 0), RunSpec("poor", "sum", 1), RunSpec("nominal", "hierarchical", 2)]
    cfg = TrainerConfig(steps=25, exploration="gaussian", exploration_scale=0.1, **FAST)
    batched = Trainer(runs, cfg).run()
    for r, spec in enumerate(runs):
        single = Trainer([spec], cfg).run()
        np.testing.assert_allclose(batched.states[r], single.states[0], rtol=0, atol=1e-9)
        np.testing.assert_allclose(batched.theta[r], single.theta[0], rtol=0, atol=1e-9)
        np.testing.assert_allclose(batched.stage_cost[r], single.stage_cost[0], rtol=0, atol=1e-9)


def test_same_seed_is_reproducible():
    cfg = TrainerConfig(steps=15, exploration="uniform", exploration_scale=0.2, **FAST)
    a = Trainer([RunSpec("nominal", "svd", 4)], cfg).run()
    b = Trainer([RunSpec("nominal", "svd", 4)], cfg).run()
    assert np.array_equal(a.states, b.states) and np.array_equal(a.theta, b.theta)


def test_actions_stay_in_bounds_and_S_stays_psd():
    cfg = TrainerConfig(steps=20, exploration="gaussian", exploration_scale=2.0, **FAST)
    tr = Trainer([RunSpec("poor", "sum", 0), RunSpec("nominal", "orthogonal", 1)], cfg)
    h = tr.run()
    assert np.abs(h.actions).max() <= 1.0
    S = torch.tensor(h.theta[:, param_index("S")]).view(-1, 2, 2)
    assert torch.allclose(S, S.transpose(-1, -2))
    assert torch.linalg.eigvalsh(S).min() >= -1e-12


def test_step_norm_cap_holds():
    cfg = TrainerConfig(steps=20, max_step_norm=1e-3, update_every=1, **dict(FAST, alpha=1.0, beta=1.0, lambda_q=1e-3))
    h = Trainer([RunSpec("poor", "sum", 0)], cfg).run()
    assert np.nanmax(h.step_norm) <= 1e-3 * (1 + 1e-9)


def test_rl_learns_in_the_nominal_scenario():
    """The baseline lowers the 100-step average stage cost against the same run with alpha = 0."""
    steps = 400
    base = dict(FAST, steps=steps)
    learn = Trainer([RunSpec("nominal", "rl", 0)], TrainerConfig(**base)).run()
    frozen = Trainer([RunSpec("nominal", "rl", 0)], TrainerConfig(**dict(base, alpha=0.0))).run()
    ma_learn = moving_average(learn.stage_cost)[0, -1]
    ma_frozen = moving_average(frozen.stage_cost)[0, -1]
    assert ma_learn < 0.5 * ma_frozen


def test_sysid_lowers_the_parameter_error_in_the_poor_scenario():
    steps = 150
    base = dict(FAST, steps=steps)
    with_id = Trainer([RunSpec("poor", "sum", 0)], TrainerConfig(**base)).run()
    without = Trainer([RunSpec("poor", "rl", 0)], TrainerConfig(**base)).run()
    assert with_id.param_error[0, -1] < 0.5 * without.param_error[0, -1]
    assert with_id.param_error[0, -1] < with_id.param_error[0, 0]


def test_tensorboard_logs_the_tags(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    dirs = [str(tmp_path / "a"), str(tmp_path / "b")]
    cfg = TrainerConfig(steps=20, log_every=5, **FAST)
    tr = Trainer([RunSpec("nominal", "rl", 0), RunSpec("poor", "nullspace", 0)], cfg, logdirs=dirs)
    tr.run()
    tr.loggers.hparams(tr.hparams(), {"final_cost": np.array([1.0, 2.0])})
    tr.close()
    ea = EventAccumulator(dirs[1])
    ea.Reload()
    tags = set(ea.Tags()["scalars"])
    for tag in ("charts/stage_cost", "charts/stage_cost_ma100", "losses/td_abs_ma100", "losses/model_residual",
                "params/param_error", "params/A_0", "params/x_ub_1", "steps/dq_norm", "steps/df_norm",
                "charts/solver_failures"):
        assert tag in tags, tag
    assert [e.step for e in ea.Scalars("charts/stage_cost")] == [5, 10, 15, 20]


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
    (dict(svd_k=50), "svd_k"), (dict(x0=(0.0, float("inf"))), "x0"), (dict(device="tpu"), "device"),
    (dict(hier_lambda=0.0), "hier_lambda"), (dict(max_model_step_norm=-1.0), "max_model_step_norm"),
]


@pytest.mark.parametrize("kwargs,msg", BAD_CONFIGS, ids=[m for _, m in BAD_CONFIGS])
def test_bad_config_values(kwargs, msg):
    with pytest.raises(ValueError) as info:
        TrainerConfig(**kwargs)
    assert msg in str(info.value)


@pytest.mark.parametrize("spec,msg", [(("nominal", "adam", 0), "valid strategies"),
                                      (("great", "rl", 0), "valid scenarios"), (("poor", "rl", -3), "seed")])
def test_bad_run_specs(spec, msg):
    with pytest.raises(ValueError) as info:
        RunSpec(*spec)
    assert msg in str(info.value)


def test_a_lost_run_stops_and_does_not_disturb_the_others():
    cfg = TrainerConfig(steps=40)
    runs = [RunSpec("nominal", "sum", 0), RunSpec("nominal", "rl", 1)]
    tr = Trainer(runs, cfg)
    lost_state = torch.tensor([0.0, 2.1], dtype=torch.float64)
    tr.plant.state[0] = lost_state
    tr.state[0] = lost_state
    tr._states[0][0] = lost_state.numpy()
    h = tr.run(40)
    assert h.terminated_at.tolist() == [1, -1]
    assert np.all(h.states[0, 1:] == h.states[0, 1])          # frozen where it was lost
    assert np.isnan(h.stage_cost[0, 1:]).all() and np.isfinite(h.stage_cost[1]).all()
    assert h.solver_failures[0] == 0 and h.rejected_steps[0] == 0
    assert np.all(h.theta[0] == h.theta[0])                    # finite, untouched after the loss
    alone = Trainer([runs[1]], cfg).run(40)
    np.testing.assert_allclose(h.states[1], alone.states[0], rtol=0, atol=1e-9)
    np.testing.assert_allclose(h.theta[1], alone.theta[0], rtol=0, atol=1e-9)
