"""The warm-startable active-set backend: exactness, warm starts, fallbacks, the mask maps, and the
canonical duals at the kink of Q(s, pi(s))."""
import numpy as np
import pytest
import torch

from .helpers import PROBLEM, exact_values, perturbed_theta, random_actions, random_states, scenario_theta
from torch_rlmpc import BACKENDS, ActiveSetBackend, ParametricMPC, SolveStatus
from torch_rlmpc.qp.condensed import build_qp
from torch_rlmpc.solvers.registry import solve
from torch_rlmpc.functional import solve_mpc
from torch_rlmpc.qp.kkt import active_mask


def _qp(n, seed, with_action, scenario="nominal"):
    th = perturbed_theta(seed) if scenario == "nominal" else scenario_theta("poor")
    s = random_states(n, seed=seed)
    a = random_actions(n, seed=seed) if with_action else None
    return build_qp(th.expand(n, -1), s, a, PROBLEM)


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
    assert qp.m == PROBLEM.rows(False).m == 80
    with pytest.raises(ValueError, match=r"warm_start must be a bool tensor of shape \(4, 80\)"):
        solve(qp, "active", warm_start=torch.zeros(4, 78, dtype=torch.bool))


def test_unfinished_problems_go_to_the_interior_point():
    qp = _qp(64, 24, False, "poor")
    sol = solve(qp, ActiveSetBackend(max_iter=2, use_daqp=False))
    assert sol.fallback.any() and (~sol.fallback).any()
    assert (sol.status == SolveStatus.OK).all()
    ref_v, _ = exact_values(qp)
    v = qp.objective(sol.u, sol.sigma).numpy()
    assert np.max(np.abs(v - ref_v) / (1 + np.abs(ref_v))) < 1e-10


def test_stragglers_go_to_daqp_before_the_interior_point():
    """With DAQP on, the problems the batched iterations leave are solved exactly on DAQP's active set."""
    qp = _qp(64, 24, False, "poor")
    unfinished = solve(qp, ActiveSetBackend(max_iter=2, use_daqp=False)).fallback
    sol = solve(qp, ActiveSetBackend(max_iter=2, use_daqp=True))
    assert unfinished.any() and sol.fallback.sum() < unfinished.sum()
    assert (sol.status == SolveStatus.OK).all()
    ref_v, _ = exact_values(qp)
    v = qp.objective(sol.u, sol.sigma).numpy()
    assert np.max(np.abs(v - ref_v) / (1 + np.abs(ref_v))) < 1e-10


def test_v_to_q_mask_drops_the_rows_of_u0():
    N = PROBLEM.horizon
    n = 3
    rv, rq = PROBLEM.rows(False), PROBLEM.rows(True)
    assert (rv.m, rq.m) == (8 * N, 8 * N - 2)
    # a mask that encodes each row's index in its bit pattern is mapped row by row
    rows = torch.arange(8 * N)
    bits = ((rows.unsqueeze(0) >> torch.arange(7).unsqueeze(1)) & 1).bool()       # (7, 80)
    q = PROBLEM.v_to_q_mask(bits)
    back = (q.long() << torch.arange(7).unsqueeze(1)).sum(0)
    expect = [r for r in range(8 * N) if r not in (rv.bu.start, rv.bl.start)]        # u_0's bounds: rows 60, 70
    assert (rv.bu.start, rv.bl.start) == (6 * N, 7 * N)
    assert back.tolist() == expect
    with pytest.raises(ValueError, match="shape"):
        PROBLEM.v_to_q_mask(torch.zeros(n, 78, dtype=torch.bool))
    # functionally: Q(s, pi(s)) has V(s)'s solution, so the mapped active set solves it at once
    qp_v = _qp(64, 25, False)
    sol_v = solve(qp_v, "active")
    th = perturbed_theta(25).expand(64, -1)
    s = random_states(64, seed=25)
    a = sol_v.u[:, :1]
    qp_q = build_qp(th, s, a, PROBLEM)
    warm = PROBLEM.v_to_q_mask(active_mask(qp_v, sol_v.u, sol_v.sigma, sol_v.lam))
    sol_q = solve(qp_q, ActiveSetBackend(max_iter=1, use_daqp=False), warm_start=warm)
    assert sol_q.fallback.float().mean() <= 0.1
    assert torch.allclose(sol_q.u, sol_v.u[:, 1:], atol=1e-9, rtol=0)


def _states_with_x1_on_a_bound(th, n=400):
    """States whose V(s) solution holds x_1 on a state bound (so x_1 is a constant of Q(s, pi(s)))."""
    s = random_states(n, seed=31)
    with torch.no_grad():
        res = solve_mpc(th.expand(n, -1), s, None, PROBLEM, "active")
    x1 = res.states[:, 1]
    lo = torch.tensor(PROBLEM.x_lower, dtype=torch.float64)
    hi = torch.tensor(PROBLEM.x_upper, dtype=torch.float64)
    on = ((x1 - lo).abs() < 1e-12).any(1) | ((x1 - hi).abs() < 1e-12).any(1)
    return s[on], res.action[on]


def test_kink_of_q_at_its_own_policy_gets_the_mean_one_sided_derivative():
    th = scenario_theta("nominal")
    s, a = _states_with_x1_on_a_bound(th)
    assert s.shape[0] >= 3, "the oracle needs states whose plan holds x_1 on a bound"
    s, a = s[:6], a[:6]
    n = s.shape[0]
    out, ok = {}, {}
    for backend in BACKENDS:            # every registered backend
        v, J, res = ParametricMPC(backend=backend).jacobian(s, a, theta=th)
        out[backend], ok[backend] = J, res.status == SolveStatus.OK
    for b in BACKENDS:
        if b != "qpth":
            assert ok[b].all(), b
    # qpth's interior point is inaccurate on these problems (the constant row on its bound
    # duplicates a slack row): those samples must be flagged, the others must agree
    assert ok["qpth"].any()
    for b in BACKENDS:
        d = (out[b] - out["active"]).abs().max(1).values / (1 + out["active"].abs().max(1).values)
        assert d[ok[b]].max() < 1e-8, b
    # oracle: the mean of the one-sided finite differences in the bound offsets x_lb, x_ub
    h = 1e-6
    J = out["active"]

    def q(t):
        return solve_mpc(t.expand(n, -1), s, a, PROBLEM, "active").value
    for name in ("x_lb", "x_ub"):
        sl = PROBLEM.param_slices[name]
        for k in range(sl.start, sl.stop):
            e = torch.zeros_like(th)
            e[k] = h
            with torch.no_grad():
                q0, qp_, qm = q(th), q(th + e), q(th - e)
            mean = 0.5 * ((qp_ - q0) / h + (q0 - qm) / h)
            assert torch.allclose(J[:, k], mean, atol=1e-4, rtol=1e-6), (name, k)


def test_kkt_residual_polish_and_canonical_duals():
    """kkt.py's pieces on their own: the check, the differentiable polish, the canonical dual split."""
    from .helpers import exact_qp
    from torch_rlmpc.solvers.ipm import solve_ipm
    from torch_rlmpc.qp.kkt import QPSolution, canonical_duals, kkt_residual, polish, status_of
    qp = _qp(32, 26, True)
    Hd, qd, Gd, hd = (t.numpy() for t in qp.dense())
    zs, lams = zip(*(exact_qp(Hd[i], qd[i], Gd[i], hd[i]) for i in range(qp.n)))
    u, sigma = qp.split(torch.tensor(np.array(zs)))
    lam = qp.full_duals(torch.tensor(np.array(lams)))
    res = kkt_residual(qp, u, sigma, lam)
    assert res.max() < 1e-12
    bad = kkt_residual(qp, u + 1e-3, sigma, lam)
    assert bad.min() > 1e-6
    assert (status_of(bad, 1e-6) == SolveStatus.INACCURATE).all()
    assert (status_of(torch.tensor([float("nan"), 0.0]), 1e-6) == torch.tensor([2, 0])).all()
    # polish: an interior point's (unrefined) point re-solved on its active set with autograd on
    th = perturbed_theta(26).expand(qp.n, -1).clone().requires_grad_(True)
    qp_g = build_qp(th, random_states(qp.n, seed=26), random_actions(qp.n, seed=26), PROBLEM)
    rough = solve_ipm(qp_g, tol=1e-10, refine=False)   # accurate enough to detect the active set
    pol = polish(qp_g, rough, 1e-12, 1e-6)
    assert pol.u.requires_grad and (pol.status == SolveStatus.OK).all()
    assert pol.residual.max() < 1e-12 < rough.residual.max()
    assert torch.allclose(pol.u.detach(), u, atol=1e-10, rtol=0)
    # canonical duals: with x_1 a constant on its bound (Q(s, pi(s))), the two coinciding rows share
    # their total dual equally; values and primal solutions do not change
    th0 = scenario_theta("nominal")
    s, a = _states_with_x1_on_a_bound(th0)
    qp_k = build_qp(th0.expand(s.shape[0], -1), s, a, PROBLEM)
    sol = solve(qp_k, "daqp")
    L = qp_k.layout
    on = qp_k.constant_rows() & ((qp_k.hu.abs() <= 1e-9) | (qp_k.hl.abs() <= 1e-9))
    assert on.any()
    side = sol.lam[:, L.up] + sol.lam[:, L.lo]
    assert torch.allclose(side[on], sol.lam[:, L.nn][on], atol=1e-12, rtol=0)
    # an uneven split of the same total is optimal too, and canonical_duals evens it out
    lam_skew = sol.lam.clone()
    total = side + sol.lam[:, L.nn]
    lam_skew[:, L.nn] = torch.where(on, total, sol.lam[:, L.nn])
    lam_skew[:, L.up] = torch.where(on, torch.zeros_like(total), sol.lam[:, L.up])
    lam_skew[:, L.lo] = torch.where(on, torch.zeros_like(total), sol.lam[:, L.lo])
    skew = sol.replace(lam=lam_skew)
    assert kkt_residual(qp_k, skew.u, skew.sigma, skew.lam).max() < 1e-10
    fixed = canonical_duals(qp_k, skew)
    assert torch.allclose(fixed.lam, sol.lam, atol=1e-10, rtol=0) and torch.equal(fixed.u, sol.u)
    assert isinstance(fixed, QPSolution)


@pytest.mark.parametrize("iters", [1, 10])
def test_the_host_entry_solves_each_qp_as_it_does_inside_a_batch(monkeypatch, iters):
    """The host entry's kernel works one QP at a time: one QP of a cached theta's batch gets the same
    HostSolution, bit for bit, alone as inside the batch, from cold, wrong and right warm starts (the
    DAQP step included); without numba the host entry declines (the torch entry solves the batch)."""
    from torch_rlmpc.qp import small
    from torch_rlmpc.qp.small_qp import select_qp
    from torch_rlmpc.solvers import pdas_compiled
    from torch_rlmpc.solvers import active_set
    from torch_rlmpc.solvers.active_set import solve_active_host

    daqp_calls = []
    real = active_set.daqp_active_sets_host
    monkeypatch.setattr(active_set, "daqp_active_sets_host", lambda qp: daqp_calls.append(qp.n) or real(qp))
    be = ActiveSetBackend()
    th = scenario_theta("poor")[None]
    s = torch.cat([random_states(6, seed=4), torch.tensor([[0.0, 0.0], [4.0, -4.0], [0.0, 1.1]],
                                                           dtype=torch.float64)])
    n = s.shape[0]
    g = torch.Generator().manual_seed(1)
    args = (be.tol, be.accept_tol, iters, be.c, be.use_daqp)
    for a in (None, torch.full((n, 1), 0.4, dtype=torch.float64)):
        m = PROBLEM.rows(a is not None).m
        cold = solve_active_host(small.host_qp(th, s, a, PROBLEM), None, *args)
        assert cold is not None
        for warm in (None, (torch.rand(n, m, generator=g) > 0.5).numpy(), cold.mask):
            qp = small.host_qp(th, s, a, PROBLEM)
            whole = solve_active_host(qp, warm, *args)
            assert whole is not None
            for i in range(n):
                one = solve_active_host(select_qp(qp, np.array([i])), None if warm is None else warm[i:i + 1], *args)
                assert one is not None
                for f in ("u", "sigma", "lam", "mask", "residual", "bound", "slack"):
                    x, y = getattr(one, f), getattr(whole, f)[i:i + 1]
                    assert x.shape == y.shape and x.dtype == y.dtype and x.tobytes() == y.tobytes(), f
    assert daqp_calls or iters > 1                     # one pass from a wrong set: DAQP's sets compared too
    monkeypatch.setattr(pdas_compiled, "AVAILABLE", False)
    assert solve_active_host(small.host_qp(th, s, None, PROBLEM), None, *args) is None


def test_daqps_sets_of_a_batch_are_its_sets_one_qp_at_a_time():
    """The torch entry's DAQP formulation, made for a chunk of QPs at once, hands DAQP the same problem
    as one QP at a time: the same active sets, bit for bit (DAQP reads its arrays' memory as
    C-ordered; a strided row of the batch's arrays gave it other constraints)."""
    from torch_rlmpc.solvers import daqp_backend
    from torch_rlmpc.solvers.arrays import QPArrays
    th = torch.stack([perturbed_theta(k) for k in range(12)])          # each QP its own theta part
    for action in (None, random_actions(12, seed=3)):
        qp = QPArrays(build_qp(th, 3 * random_states(12, seed=5), action, PROBLEM))
        batch, found = daqp_backend.daqp_active_sets_host(qp)
        one = [daqp_backend.daqp_active_set_host(qp, i) for i in range(qp.n)]
        assert found.all() and all(o is not None for o in one)
        assert np.array_equal(batch, np.stack(one))
        assert batch[:, :qp.m2].any()                   # state rows active: the general rows were read
