"""The PEM data window (torch_rlmpc/learning/pem.py) against the stacked least-squares problem it compresses,
and the divergence rule of the study's summaries."""
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

from .helpers import examples, make_trainer
from torch_rlmpc import LinearMPCProblem, TrainerConfig
from torch_rlmpc.learning.history import divergence
from torch_rlmpc.jacobians import model_jacobian
from torch_rlmpc.learning.pem import PEMWindow
from torch_rlmpc.learning.steps import gauss_newton_step
from torch_rlmpc.learning.checkpoint import check_checkpoint


def _problem(nx, nu):
    return LinearMPCProblem(nx=nx, nu=nu, horizon=3, gamma=0.9, state_cost=np.eye(nx), input_cost=np.eye(nu),
                            x_lower=[-1.0] * nx, x_upper=[1.0] * nx, slack_weight=[1.0] * nx,
                            u_lower=[-1.0] * nu, u_upper=[1.0] * nu)


def _stacked(theta, S, A, S2, weights, pb):
    """The oracle: the weighted stacked J_f and e of every transition, from autograd."""
    R, K, nx = S.shape
    th = theta.unsqueeze(1).expand(R, K, -1).reshape(R * K, -1)
    f, Jf = model_jacobian(th, S.reshape(R * K, nx), A.reshape(R * K, -1), pb)
    w = weights.sqrt()
    Jf = (Jf.view(R, K, nx, -1) * w[None, :, None, None]).reshape(R, K * nx, -1)
    e = ((S2 - f.view(R, K, nx)) * w[None, :, None]).reshape(R, K * nx)
    return Jf, e


@settings(max_examples=examples(25), deadline=None)
@given(nx=st.integers(1, 4), nu=st.integers(1, 3), K=st.integers(1, 12), memory=st.sampled_from([math.inf, 1.0, 3.0, 50.0]),
       seed=st.integers(0, 10_000))
def test_compressed_window_has_the_normal_equations_of_the_stacked_problem(nx, nu, K, memory, seed):
    """J^T J and J^T e of the square-root form equal those of the stacked, forgotten data, for any
    sizes, including fewer transitions than regressors (a rank-deficient window)."""
    pb = _problem(nx, nu)
    g = torch.Generator().manual_seed(seed)
    R = 2
    theta = torch.randn(R, pb.num_params, generator=g, dtype=torch.float64)
    S, A, S2 = (torch.randn(R, K, n, generator=g, dtype=torch.float64) for n in (nx, nu, nx))
    win = PEMWindow(R, pb, memory)
    for k in range(K):
        win.add(S[:, k], A[:, k], S2[:, k], torch.ones(R, dtype=torch.bool))
    J, e = win.compressed(theta)
    assert J.shape == (R, nx * (nx + nu + 1), pb.num_params) and e.shape == (R, nx * (nx + nu + 1))
    lam = win.forgetting
    Jf, ef = _stacked(theta, S, A, S2, torch.tensor([lam ** (K - 1 - k) for k in range(K)], dtype=torch.float64), pb)
    scale = 1.0 + float((Jf.transpose(1, 2) @ Jf).abs().max())
    torch.testing.assert_close(J.transpose(1, 2) @ J, Jf.transpose(1, 2) @ Jf, rtol=0, atol=1e-10 * scale)
    torch.testing.assert_close(J.transpose(1, 2) @ e.unsqueeze(-1), Jf.transpose(1, 2) @ ef.unsqueeze(-1),
                               rtol=0, atol=1e-9 * scale)


def test_a_full_step_on_exact_data_lands_on_the_true_model_and_dead_runs_keep_their_data():
    pb = _problem(2, 1)
    g = torch.Generator().manual_seed(0)
    R, K = 3, 40
    truth = torch.randn(R, pb.num_params, generator=g, dtype=torch.float64)
    theta = torch.randn(R, pb.num_params, generator=g, dtype=torch.float64)
    win = PEMWindow(R, pb, 20.0)
    live = torch.tensor([True, True, False])
    for _ in range(K):
        s, a = torch.randn(R, 2, generator=g, dtype=torch.float64), torch.randn(R, 1, generator=g, dtype=torch.float64)
        th_s = pb.unflatten(truth)
        s2 = (th_s["A"] @ s.unsqueeze(-1)).squeeze(-1) + (th_s["B"] @ a.unsqueeze(-1)).squeeze(-1) + th_s["b"]
        win.add(s, a, s2, live)
    J, e = win.compressed(theta)
    new = theta + gauss_newton_step(J, e, 1e-12)
    ms = pb.model_slice
    torch.testing.assert_close(new[:2, ms], truth[:2, ms], rtol=0, atol=1e-8)
    assert torch.equal(win.G[2], torch.zeros_like(win.G[2]))           # a run not alive adds nothing
    assert torch.equal(new[2], theta[2])                              # and has no step
    others = [i for i in range(pb.num_params) if not ms.start <= i < ms.stop]
    assert torch.equal(new[:, others], theta[:, others])              # PEM moves only the model


@settings(max_examples=examples(25), deadline=None)
@given(nx=st.integers(1, 3), nu=st.integers(1, 2), K=st.integers(1, 15), memory=st.sampled_from([math.inf, 2.0, 30.0]),
       constant_input=st.booleans(), seed=st.integers(0, 10_000))
def test_least_squares_is_the_weighted_fit_closest_to_theta(nx, nu, K, memory, constant_input, seed):
    """PEMWindow.least_squares against numpy's least squares on the stacked, forgotten data (the
    oracle): the same fit where the data determine it (few transitions or a constant input leave
    directions without data: there the fit keeps theta's values, so it is the fit closest to theta);
    the cost's entries untouched; information() the smallest eigenvalue of the regressors' weighted Gram."""
    pb = _problem(nx, nu)
    rng = np.random.default_rng(seed)
    R = 2
    theta = torch.from_numpy(rng.standard_normal((R, pb.num_params)))
    win = PEMWindow(R, pb, memory)
    S, U, S2 = rng.standard_normal((K, R, nx)), rng.standard_normal((K, R, nu)), rng.standard_normal((K, R, nx))
    if constant_input:
        U[:] = 0.7
    for k in range(K):
        win.add(*(torch.from_numpy(v[k]) for v in (S, U, S2)), torch.ones(R, dtype=torch.bool))
    fit = win.least_squares(theta)
    lam = 1.0 - 1.0 / memory if math.isfinite(memory) else 1.0
    w = np.sqrt(lam ** np.arange(K - 1, -1, -1))[:, None]
    index = win.index.numpy()
    ms = pb.model_slice
    for r in range(R):
        Z = np.concatenate([S[:, r], U[:, r], np.ones((K, 1))], axis=1) * w        # (K, d)
        W0 = theta[r].numpy()[index]                                              # (nx, d)
        D, *_ = np.linalg.lstsq(Z, S2[:, r] * w - Z @ W0.T, rcond=1e-8)            # minimum-norm step
        np.testing.assert_allclose(fit[r].numpy()[index], W0 + D.T, rtol=0, atol=1e-7 * (1 + np.abs(W0 + D.T).max()))
        eig = np.linalg.eigvalsh(Z.T @ Z)[0]
        assert abs(float(win.information()[r]) - max(eig, 0.0)) <= 1e-9 * max(1.0, np.abs(Z).max() ** 2 * K)
    others = [i for i in range(pb.num_params) if not ms.start <= i < ms.stop]
    assert torch.equal(fit[:, others], theta[:, others])


def test_memory_must_be_at_least_one_transition():
    with pytest.raises(ValueError, match="memory must be >= 1"):
        PEMWindow(1, _problem(1, 1), 0.5)
    with pytest.raises(ValueError, match="pem_memory"):
        TrainerConfig(pem_memory=0.0)
    with pytest.raises(ValueError, match="pem_data must be one of"):
        TrainerConfig(pem_data="all")


def test_window_and_batch_settings_differ_only_in_the_model_step_and_checkpoints_carry_the_window():
    runs = [("poor", "sum", 0), ("poor", "rl", 1)]
    a = make_trainer(runs, TrainerConfig(steps=30, pem_data="window")).run()
    b = make_trainer(runs, TrainerConfig(steps=30, pem_data="batch")).run()
    # the rl run never applies a model step: identical either way; the sum run differs
    np.testing.assert_array_equal(a.theta[1], b.theta[1])
    assert not np.array_equal(a.theta[0], b.theta[0])
    tr = make_trainer(runs, TrainerConfig(steps=12))
    tr.run()
    sd = tr.state_dict()
    check_checkpoint(sd)
    sd["pem"]["G"] = sd["pem"]["G"][:, :2]
    with pytest.raises(ValueError, match="pem.G"):
        check_checkpoint(sd)


def test_divergence_rule():
    T = 300
    cost = np.ones((5, T))
    cost[1, -100:] = 2.5          # more than twice its start: diverged
    cost[2, -100:] = 1.5          # above its start, not diverged
    cost[3] = 11.0                # above the absolute limit from the start: diverged, not above start
    cost[4, 150:] = np.nan        # lost: neither
    div, above = divergence(cost, cost_limit=10.0)
    assert div.tolist() == [False, True, False, True, False]
    assert above.tolist() == [False, True, True, False, False]
    div, _ = divergence(cost)      # no absolute limit
    assert div.tolist() == [False, True, False, False, False]
