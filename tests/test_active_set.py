"""The warm-startable active-set backend: exactness, warm starts, fallbacks, the mask maps, and the
canonical duals at the kink of Q(s, pi(s))."""
import numpy as np
import pytest
import torch

from conftest import exact_values, random_actions, random_states
from test_mpc import perturbed_theta
from torch_rlmpc import ParametricMPC, SolverSettings, SolveStatus, build_qp, param_index, solve_mpc
from torch_rlmpc.active_set import active_mask, v_mask_to_q_mask
from torch_rlmpc.solvers import solve


def _qp(n, seed, with_action, scenario="nominal"):
    th = perturbed_theta(seed) if scenario == "nominal" else ParametricMPC("poor").theta().detach()
    s = random_states(n, seed=seed)
    a = random_actions(n, seed=seed) if with_action else None
    return build_qp(th.expand(n, -1), s, a, ParametricMPC().config)


@pytest.mark.parametrize("scenario", ["nominal", "poor"])
@pytest.mark.parametrize("with_action", [False, True])
def test_cold_solve_is_exact(scenario, with_action):
    qp = _qp(128, 21, with_action, scenario)
    sol = solve(qp, "active")
    assert (sol.status == SolveStatus.OK).all()
    ref_v, ref_z = exact_values(qp)
    v = qp.objective(sol.u, sol.sigma).numpy()
    assert np.max(np.abs(v - ref_v) / (1 + np.abs(ref_v))) < 1e-10
    assert np.max(np.abs(sol.u.numpy() - ref_z[:, :qp.nu])) < 1e-9


@pytest.mark.parametrize("with_action", [False, True])
def test_any_warm_start_gives_the_same_exact_solution(with_action):
    qp = _qp(96, 22, with_action)
    ref = solve(qp, "active")
    g = torch.Generator().manual_seed(5)
    garbage = torch.rand(qp.n, qp.m, generator=g) < 0.3
    warm_bad = solve(qp, "active", warm_start=garbage)
    assert (warm_bad.status == SolveStatus.OK).all()
    assert torch.allclose(warm_bad.u, ref.u, atol=1e-10, rtol=0)
    # warm-started from its own active set, every problem passes the check at the first solve
    own = active_mask(qp, ref.u, ref.sigma, ref.lam)
    warm = solve(qp, "active", warm_start=own)
    assert warm.iterations == 1 and not warm.fallback.any()
    assert torch.allclose(warm.u, ref.u, atol=1e-12, rtol=0)
    assert torch.allclose(warm.lam, ref.lam, atol=1e-9, rtol=0)


def test_warm_start_of_the_wrong_shape_is_refused():
    qp = _qp(4, 23, False)
    with pytest.raises(ValueError, match=r"warm_start must be a bool tensor of shape \(4, 80\)"):
        solve(qp, "active", warm_start=torch.zeros(4, 78, dtype=torch.bool))


def test_unfinished_problems_go_to_the_interior_point():
    qp = _qp(64, 24, False, "poor")
    settings = SolverSettings(active_max_iter=2, active_daqp=False)
    sol = solve(qp, "active", settings)
    assert sol.fallback.any() and (~sol.fallback).any()
    assert (sol.status == SolveStatus.OK).all()
    ref_v, _ = exact_values(qp)
    v = qp.objective(sol.u, sol.sigma).numpy()
    assert np.max(np.abs(v - ref_v) / (1 + np.abs(ref_v))) < 1e-10


def test_v_mask_to_q_mask_drops_the_rows_of_u0():
    N = 10
    n = 3
    # a mask that encodes each row's index in its bit pattern is mapped row by row
    rows = torch.arange(8 * N)
    bits = ((rows.unsqueeze(0) >> torch.arange(7).unsqueeze(1)) & 1).bool()       # (7, 80)
    q = v_mask_to_q_mask(bits, N)
    back = (q.long() << torch.arange(7).unsqueeze(1)).sum(0)
    expect = [r for r in range(8 * N) if r not in (6 * N, 7 * N)]
    assert back.tolist() == expect
    with pytest.raises(ValueError, match="shape"):
        v_mask_to_q_mask(torch.zeros(n, 78, dtype=torch.bool), N)
    # functionally: Q(s, pi(s)) has V(s)'s solution, so the mapped active set solves it at once
    qp_v = _qp(64, 25, False)
    sol_v = solve(qp_v, "active")
    mpc = ParametricMPC()
    th = perturbed_theta(25).expand(64, -1)
    s = random_states(64, seed=25)
    a = sol_v.u[:, :1]
    qp_q = build_qp(th, s, a, mpc.config)
    warm = v_mask_to_q_mask(active_mask(qp_v, sol_v.u, sol_v.sigma, sol_v.lam), N)
    sol_q = solve(qp_q, "active", SolverSettings(active_max_iter=1, active_daqp=False), warm_start=warm)
    assert sol_q.fallback.float().mean() <= 0.1
    assert torch.allclose(sol_q.u, sol_v.u[:, 1:], atol=1e-9, rtol=0)


def _states_with_x1_on_a_bound(mpc, th, n=400):
    """States whose V(s) solution holds x_1 on a state bound (so x_1 is a constant of Q(s, pi(s)))."""
    s = random_states(n, seed=31)
    with torch.no_grad():
        res = solve_mpc(th.expand(n, -1), s, None, mpc.config, "active")
    x1 = res.states[:, 1]
    lo = torch.tensor(mpc.config.x_lower, dtype=torch.float64)
    hi = torch.tensor(mpc.config.x_upper, dtype=torch.float64)
    on = ((x1 - lo).abs() < 1e-12).any(1) | ((x1 - hi).abs() < 1e-12).any(1)
    return s[on], res.action[on]


def test_kink_of_q_at_its_own_policy_gets_the_mean_one_sided_derivative():
    mpc = ParametricMPC()
    th = ParametricMPC().theta().detach()
    s, a = _states_with_x1_on_a_bound(mpc, th)
    assert s.shape[0] >= 3, "the oracle needs states whose plan holds x_1 on a bound"
    s, a = s[:6], a[:6]
    n = s.shape[0]
    out, ok = {}, {}
    for backend in ("active", "ipm", "qpth", "daqp"):
        v, J, res = ParametricMPC(backend=backend).jacobian(s, a, theta=th)
        out[backend], ok[backend] = J, res.status == SolveStatus.OK
    for b in ("active", "ipm", "daqp"):
        assert ok[b].all(), b
    # qpth's interior point is inaccurate on these problems (the constant row on its bound
    # duplicates a slack row): those samples must be flagged, the others must agree
    assert ok["qpth"].any()
    for b in ("ipm", "qpth", "daqp"):
        d = (out[b] - out["active"]).abs().max(1).values / (1 + out["active"].abs().max(1).values)
        assert d[ok[b]].max() < 1e-8, b
    # oracle: the mean of the one-sided finite differences in the bound offsets x_lb, x_ub
    h = 1e-6
    J = out["active"]
    for name in ("x_lb", "x_ub"):
        for k in range(param_index(name).start, param_index(name).stop):
            e = torch.zeros_like(th)
            e[k] = h
            q = lambda t: solve_mpc(t.expand(n, -1), s, a, mpc.config, "active").value
            with torch.no_grad():
                q0, qp_, qm = q(th), q(th + e), q(th - e)
            mean = 0.5 * ((qp_ - q0) / h + (q0 - qm) / h)
            assert torch.allclose(J[:, k], mean, atol=1e-4, rtol=1e-6), (name, k)
