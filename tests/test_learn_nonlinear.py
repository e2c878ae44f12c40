"""Learning on a nonlinear MPC: ``learn`` and the Trainer on a NonlinearMPC, the Gauss-Newton
PEM window, checkpoints and TensorBoard.

- the model window (learning/pem_model.py) with a linear model given as a module has the normal
  equations of the linear model's exact window (learning/pem.py), and its full Gauss-Newton step
  is the least-squares fit;
- on the pendulum (torch_rlmpc.cases.pendulum, wrong coefficients), Gauss-Newton steps of the window
  reduce the one-step prediction error on held-out transitions to the noise level;
- ``learn`` runs every strategy for 200 steps on the pendulum without a lost run or a non-finite
  parameter; the strategies with a SYSID part reduce the held-out prediction error and the
  parameter error;
- a nonlinear run saved and resumed continues bit for bit; a checkpoint of another model is refused.
"""
import math

import numpy as np
import pytest
import torch

from experiments import neural_model
from torch_rlmpc import LinearMPCProblem, ParametricMPC, Trainer, TrainerConfig, learn
from torch_rlmpc.cases import paper
from torch_rlmpc.cases import pendulum as pd
from torch_rlmpc.learning.hook import LinearHook, ModelHook, hook_for
from torch_rlmpc.learning.pem import PEMWindow
from torch_rlmpc.learning.pem_model import ModelWindow, window_capacity
from torch_rlmpc.learning.trainer import load_checkpoint
from torch_rlmpc.sqp.models import LinearModel

SEVEN = ("rl", "sum", "hierarchical", "parallel", "orthogonal", "nullspace", "svd")
"""The paper's strategies (other tests may register more)."""
# the case's problem with a shorter horizon: the same learning, cheaper SQP solves for a test
SHORT = LinearMPCProblem(**{**pd.PROBLEM.to_dict(), "horizon": 5})


def pendulum_mpc(scenario="nominal", problem=SHORT):
    return ParametricMPC(problem, model=pd.initial_model(scenario), tol=1e-9, max_iter=30)


def held_out(n=400, seed=7):
    """Transitions of the true plant from random states and inputs: ``(x (n, 2), u (n, 1), x+ (n, 2))``."""
    return neural_model.held_out(neural_model.BROAD, n, seed)


def prediction_rms(params, data) -> float:
    """The one-step prediction RMS of the pendulum model with ``params`` on ``data``."""
    return neural_model.prediction_rms(pd.PendulumModel(params), data)


# ---- the window -------------------------------------------------------------------------------------
def test_model_window_of_a_linear_model_is_the_exact_least_squares():
    lin = ParametricMPC("poor")
    P = paper.PROBLEM.unflatten(lin.theta().detach())
    nl = ParametricMPC(paper.PROBLEM, model=LinearModel(P["A"], P["B"], P["b"]),
                       **{k: P[k] for k in ("V0", "f", "S", "x_lb", "x_ub")})
    theta = lin.theta().detach().unsqueeze(0)
    assert torch.equal(theta, nl.theta().detach().unsqueeze(0))
    exact = hook_for(paper.PROBLEM).pem_window(1, 50.0)
    model = hook_for(nl).pem_window(1, 50.0)
    assert isinstance(exact, PEMWindow) and isinstance(model, ModelWindow)
    g = np.random.default_rng(0)
    for _ in range(120):
        s, a = torch.from_numpy(g.normal(size=(1, 2))), torch.from_numpy(g.uniform(-1, 1, (1, 1)))
        s2 = torch.from_numpy(g.normal(size=(1, 2)))
        live = torch.ones(1, dtype=torch.bool)
        exact.add(s, a, s2, live)
        model.add(s, a, s2, live)
    Je, ee = exact.compressed(theta)
    Jm, em = model.compressed(theta)
    np.testing.assert_allclose((Jm.mT @ Jm).numpy(), (Je.mT @ Je).numpy(), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose((Jm.mT @ em.unsqueeze(-1)).numpy(), (Je.mT @ ee.unsqueeze(-1)).numpy(),
                               rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(model.fit_loss().numpy(), exact.fit_loss().numpy(), rtol=1e-8)
    np.testing.assert_allclose((em * em).sum().item(), (ee * ee).sum().item(), rtol=1e-8)


def test_affine_models_window_statistics_equal_the_relinearised_window():
    """The O(1) statistics of a model affine in its parameters (pendulum) give the normal equations and
    the fit of the O(K) relinearisation, after the ring has wrapped (transitions leaving it) and with a
    run that is not live; and they survive a checkpoint."""
    hook = hook_for(pendulum_mpc("poor"))
    assert hook.function.affine
    stats = hook.pem_window(2, 4.0)                        # K = 20, lambda = 0.75
    args = (2, 2, 1, hook.num_params, hook.model_slice, hook.function.parameter_jacobian, 4.0)
    plain = ModelWindow(*args)
    assert stats.stats is not None and plain.stats is None
    x, u, x2 = held_out(n=130, seed=3)
    for k in range(65):
        live = torch.tensor([True, k % 3 != 0])
        for w in (stats, plain):
            w.add(x[2 * k:2 * k + 2], u[2 * k:2 * k + 2], x2[2 * k:2 * k + 2], live)
    theta = torch.stack([hook.mpc.theta().detach(), hook.mpc.theta().detach() + 0.3])
    (Js, es), (Jp, ep) = stats.compressed(theta), plain.compressed(theta)
    np.testing.assert_allclose((Js.mT @ Js).numpy(), (Jp.mT @ Jp).numpy(), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose((Js.mT @ es.unsqueeze(-1)).numpy(), (Jp.mT @ ep.unsqueeze(-1)).numpy(),
                               rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(stats.fit_loss().numpy(), plain.fit_loss().numpy(), rtol=1e-8, atol=1e-12)
    again = hook.pem_window(2, 4.0)
    again.load_state_dict(stats.state_dict())
    assert all(torch.equal(again.stats[k], stats.stats[k]) for k in ("G", "h", "yy"))
    with pytest.raises(ValueError, match="pem.G"):
        again.load_state_dict(plain.state_dict())


def test_window_capacity_and_forgetting():
    assert window_capacity(10.0) == 50 and window_capacity(math.inf) == window_capacity(1e9)
    with pytest.raises(ValueError, match="memory must be >= 1"):
        window_capacity(0.5)
    hook = hook_for(pendulum_mpc())
    w = hook.pem_window(2, 2.0)                       # K = 10, lambda = 0.5
    for t in range(13):
        z = torch.full((2, 2), float(t), dtype=torch.float64)
        w.add(z, torch.zeros(2, 1, dtype=torch.float64), z, torch.tensor([True, t % 2 == 0]))
    weights = w.weights()
    assert int(w.count[0]) == 13 and int(w.count[1]) == 7
    np.testing.assert_allclose(sorted(weights[0].tolist(), reverse=True), [0.5 ** k for k in range(10)])
    assert float(weights[1].sum()) == pytest.approx(sum(0.5 ** k for k in range(7)))
    assert float(w.s[0][weights[0].argmax(), 0]) == 12.0 and float(w.s[1][weights[1].argmax(), 0]) == 12.0


def test_gauss_newton_on_the_window_fits_the_pendulum():
    mpc = pendulum_mpc("poor")
    hook = hook_for(mpc)
    data = held_out(n=300, seed=1)
    window = hook.pem_window(1, math.inf)
    for k in range(300):
        window.add(data[0][k:k + 1], data[1][k:k + 1], data[2][k:k + 1], torch.ones(1, dtype=torch.bool))
    test = held_out(seed=2)
    theta = mpc.theta().detach().unsqueeze(0).clone()
    ms = hook.model_slice
    before = prediction_rms(theta[0, ms], test)
    losses = []
    for _ in range(3):
        J, e = window.compressed(theta)
        step = torch.linalg.pinv(J[0]) @ e[0]            # the full Gauss-Newton step
        theta = theta + step
        losses.append(float(window.fit_loss()[0]))
    after = prediction_rms(theta[0, ms], test)
    noise = 0.5 * pd.DT / math.sqrt(3.0) / math.sqrt(2.0)   # the torque noise's RMS over both coordinates
    assert after < 0.1 * before and after == pytest.approx(noise, rel=0.15)
    np.testing.assert_allclose(theta[0, ms].numpy(), pd.TRUE_PARAMS, atol=0.3)
    assert losses[-1] == pytest.approx(losses[-2], rel=1e-9)      # linear in (a, c, k, d): one step is exact


# ---- learn on the pendulum -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def learned():
    strategies = list(SEVEN)
    mpc = pendulum_mpc("nominal")
    cfg = TrainerConfig(exploration="gaussian", exploration_scale=0.1)
    out = learn(mpc, [pd.PendulumEnv() for _ in strategies], strategy=strategies, steps=200, seed=0, config=cfg,
                true_model=pd.true_model())
    return mpc, strategies, out


def test_learn_runs_every_strategy_on_the_pendulum(learned):
    mpc, strategies, out = learned
    h = out.history
    assert h.stage_cost.shape == (len(strategies), 200)
    assert (h.terminated_at == -1).all() and np.isfinite(h.theta).all() and np.isfinite(h.stage_cost).all()
    assert (h.solver_failures <= 2).all(), h.solver_failures
    assert (h.rejected_steps == 0).all()
    assert np.isfinite(h.param_error).all() and np.isfinite(h.td_abs[:, -1]).all()
    assert h.param_error[0, 0] == pytest.approx(np.linalg.norm(np.subtract(pd.SCENARIOS["nominal"], pd.TRUE_PARAMS)))
    for r, m in enumerate(out.mpcs):
        assert type(m) is type(mpc) and m is not mpc
        np.testing.assert_allclose(m.theta().detach().numpy(), h.theta[r], rtol=0, atol=1e-12)   # S re-projected
    np.testing.assert_array_equal(mpc.model.p.detach().numpy(), pd.SCENARIOS["nominal"])   # not modified


def test_learning_with_sysid_reduces_the_prediction_error(learned):
    mpc, strategies, out = learned
    h, ms = out.history, mpc.layout.model_slice
    test = held_out()
    before = prediction_rms(torch.tensor(pd.SCENARIOS["nominal"]), test)
    after = {name: prediction_rms(torch.from_numpy(h.theta[r, ms]), test) for r, name in enumerate(strategies)}
    for r, name in enumerate(strategies):
        if name != "rl":                  # every strategy with a SYSID part
            assert after[name] < before, (name, before, after[name])
            assert h.param_error[r, -1] < h.param_error[r, 0], name
    # measured (200 steps): 0.174 before; after 0.03-0.05 (sum, orthogonal, svd), 0.10-0.11 (nullspace,
    # hierarchical), 0.15 (parallel), 0.17 (rl); the true model's 0.020 (the noise)
    assert np.median([v for k, v in after.items() if k != "rl"]) < 0.6 * before
    cost_first = np.nanmean(h.stage_cost[:, :50], axis=1)
    cost_last = np.nanmean(h.stage_cost[:, -50:], axis=1)
    assert np.median(cost_last) < np.median(cost_first)


def test_the_updates_solves_start_from_the_stored_plans():
    """Q(s, a) starts from the plan at s, V(s') from the plan at s' (the next transition's; the newest's
    own shifted); a linear trainer's buffer keeps no plans (its checkpoints are unchanged)."""
    from torch_rlmpc.learning.buffer import ReplayBuffer
    buf = ReplayBuffer(1, 3, 2, 1, 4, horizon=2)
    z = torch.zeros(1, 2, dtype=torch.float64)
    for t in range(4):                                  # slots 1, 2, 0 hold the plans of t = 1, 2, 3
        plan = torch.tensor([[[10.0 * t], [10.0 * t + 1]]], dtype=torch.float64)
        buf.add(z, torch.zeros(1, 1, dtype=torch.float64), torch.zeros(1, dtype=torch.float64), z,
                torch.zeros(1, 4, dtype=torch.bool), plan)
    first_q, first_v = buf.plan_warm_starts()
    assert first_q[:, :, 0].tolist() == [[30.0, 31.0], [10.0, 11.0], [20.0, 21.0]]
    assert first_v[:, :, 0].tolist() == [[31.0, 31.0], [20.0, 21.0], [30.0, 31.0]]
    assert ReplayBuffer(1, 3, 2, 1, 4).plan_warm_starts() == (None, None)
    assert "plans" not in ReplayBuffer(1, 3, 2, 1, 4).state_dict()
    tr = _trainer(pendulum_mpc(), ["sum"], TrainerConfig(steps=12))
    tr.run()
    assert torch.equal(tr.buffer.plans[:, tr.buffer.newest], tr.plan)


def test_true_model_must_name_the_models_parameters():
    mpc = pendulum_mpc()
    for bad, match in (((np.eye(2), np.ones((2, 1)), np.zeros(2)), "dict of the model's parameters"),
                       ({"q": [1.0] * 4}, r"\['p'\]"), ({"p": [1.0] * 3}, r"true_model\['p'\] must have shape \(4,\)"),
                       ({"p": [1.0, 2.0, math.nan, 0.0]}, "NaN")):
        with pytest.raises(ValueError, match=match):
            learn(mpc, pd.PendulumEnv(), strategy="sum", steps=5, true_model=bad)
    out = learn(mpc, pd.PendulumEnv(), strategy="sum", steps=3)
    assert np.isnan(out.history.param_error).all()


def test_hooks_expose_the_layouts():
    lin, nl = hook_for(paper.PROBLEM), hook_for(pendulum_mpc())
    assert isinstance(lin, LinearHook) and isinstance(nl, ModelHook) and hook_for(nl) is nl
    assert lin.model_slice == paper.PROBLEM.model_slice and lin.describe_model() is None
    assert nl.param_labels()[nl.model_slice] == ["model.p[0]", "model.p[1]", "model.p[2]", "model.p[3]"]
    assert nl.describe_model() == {"names": ["p"], "shapes": [[4]]}
    with pytest.raises(TypeError, match="problem must be a LinearMPCProblem or a NonlinearMPC"):
        hook_for("pendulum")


def test_bounds_name_the_models_entries():
    mpc = pendulum_mpc()
    cfg = TrainerConfig(steps=20, bounds={"model.p[2]": (0.0, None)})
    out = learn(mpc, pd.PendulumEnv(), strategy="sum", steps=20, config=cfg)
    assert out.history.theta[0, mpc.layout.model_slice][2] >= 0.0
    with pytest.raises(ValueError, match="model.p\\[0\\]"):
        learn(mpc, pd.PendulumEnv(), strategy="sum", steps=5, config=TrainerConfig(bounds={"A": (0.0, 1.0)}))



@pytest.mark.slow
def test_the_cases_bound_keeps_parallels_learned_angle_bound_at_least_the_plants():
    """Without PARAM_BOUNDS parallel's SYSID part (along dQ) loosens the angle bound's offset below 0
    within 100 steps (nominal, seed 0); with it the offset stays >= 0 at every step."""
    mpc = pendulum_mpc()
    lb = mpc.layout.slices["x_lb"].start
    ends = {}
    for bounds in (None, pd.PARAM_BOUNDS):
        seen = []
        tr = _trainer(mpc, ["parallel"], TrainerConfig(steps=100, bounds=bounds))
        tr.run(callback=lambda t: seen.append(float(t.theta[0, lb])))
        ends[bounds is None] = min(seen)
    assert ends[True] < -0.01 <= 0.0 <= ends[False]
def _trainer(mpc, strategies, cfg, logdirs=None):
    R = len(strategies)
    theta = mpc.theta().detach().unsqueeze(0).expand(R, -1).clone()
    return Trainer(mpc, theta, [pd.PendulumEnv() for _ in range(R)], strategies, list(range(R)), cfg,
                   logdirs=logdirs, true_model=pd.true_model())


def test_checkpoint_round_trip_of_a_nonlinear_run(tmp_path):
    mpc = pendulum_mpc("poor")
    cfg = TrainerConfig(steps=40, exploration="gaussian", exploration_scale=0.1, pem_memory=30.0)
    strategies = ["parallel", "nullspace"]
    whole = _trainer(mpc, strategies, cfg).run()
    first = _trainer(mpc, strategies, cfg)
    first.run(25)
    path = first.save_checkpoint(str(tmp_path / "trainer.pt"))
    sd = load_checkpoint(path)                              # weights_only, validated
    assert sd["model"] == {"names": ["p"], "shapes": [[4]]} and sd["pem"]["s"].shape == (2, 150, 2)
    resumed = _trainer(mpc, strategies, cfg)
    resumed.load_state_dict(sd)
    rest = resumed.run()
    for name in ("states", "theta", "stage_cost", "td_abs", "param_error", "model_residual"):
        np.testing.assert_array_equal(getattr(rest, name), getattr(whole, name), err_msg=name)
    other = ParametricMPC(SHORT, model=LinearModel([[1.0, 0.1], [0.0, 1.0]], [[0.0], [0.1]], [0.0, 0.0]))
    stranger = Trainer(other, other.theta().detach().expand(2, -1).clone(), [pd.PendulumEnv() for _ in range(2)],
                       strategies, [0, 1], cfg)
    with pytest.raises(ValueError, match="model"):
        stranger.load_state_dict(sd)
    bad = dict(sd, model={"names": ["p"], "shapes": [[5]]})
    with pytest.raises(ValueError, match="theta"):
        _trainer(mpc, strategies, cfg).load_state_dict(bad)


def test_tensorboard_logs_the_models_parameters(tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    mpc = pendulum_mpc()
    cfg = TrainerConfig(steps=20, log_every=10)
    tr = _trainer(mpc, ["sum"], cfg, logdirs=[str(tmp_path / "run0")])
    tr.run()
    tr.close()
    acc = EventAccumulator(str(tmp_path / "run0"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"params/model.p[0]", "params/model.p[3]", "params/S[0,1]"} <= tags
    assert "params/S[1,0]" not in tags
