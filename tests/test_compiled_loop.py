"""The compiled active-set loop (torch_rlmpc/solvers/pdas_compiled.py) against the batched torch loop
it replaces on the CPU: the same method, so the same solutions, sets, checks and iteration counts, to
rounding; its uncompiled Python form is the same code; the backend falls back to the torch loop
where the compiled one does not apply."""
import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

from .helpers import PROBLEM, exact_values, perturbed_theta, random_actions, random_states, scenario_theta
from torch_rlmpc import ActiveSetBackend, LinearMPCProblem, ParametricMPC, SolveStatus
from torch_rlmpc.cases import pointmass
from torch_rlmpc.qp.condensed import build_qp
from torch_rlmpc.qp.kkt import active_mask, normalise, pdas_mask, relative_parts, solve_reduced
from torch_rlmpc.solvers import active_set, pdas_compiled
from torch_rlmpc.solvers.arrays import QPArrays
from torch_rlmpc.solvers.registry import solve

pytestmark = pytest.mark.skipif(not pdas_compiled.AVAILABLE, reason="numba is not installed")

POINTMASS = LinearMPCProblem(**pointmass.problem_kwargs())
ONE_SIDED = LinearMPCProblem(nx=2, nu=1, horizon=8, gamma=0.9, state_cost=np.eye(2), input_cost=[[0.5]],
                             x_lower=(0.0, -np.inf), x_upper=(np.inf, 1.0), slack_weight=(100.0, 100.0),
                             u_lower=(-1.0,), u_upper=(1.0,))
"""The paper's plant with one bound per state coordinate: the other rows are absent."""


def _paper_qp(n, seed, with_action, scenario="nominal", violate=True):
    th = perturbed_theta(seed) if scenario == "nominal" else scenario_theta("poor")
    s = random_states(n, seed=seed, violate=violate)
    a = random_actions(n, seed=seed) if with_action else None
    return build_qp(th.expand(n, -1), s, a, PROBLEM)


def _pointmass_qp(n, seed, with_action):
    g = torch.Generator().manual_seed(seed)
    A, B, b = pointmass.true_model()
    th = ParametricMPC(POINTMASS, A=A, B=B, b=b).theta().detach()
    th = th + 0.02 * torch.randn(th.shape, generator=g, dtype=torch.float64) * (th != 0)
    s = torch.randn(n, POINTMASS.nx, generator=g, dtype=torch.float64) * 2.0
    a = (torch.rand(n, POINTMASS.nu, generator=g, dtype=torch.float64) * 2 - 1) if with_action else None
    return build_qp(th.expand(n, -1), s, a, POINTMASS)


def _warm(qp, kind, seed):
    if kind == "cold":
        return torch.zeros(qp.n, qp.m, dtype=torch.bool)
    g = torch.Generator().manual_seed(seed)
    return torch.rand(qp.n, qp.m, generator=g) < 0.3


def _compare(qp, warm, max_iter=3):
    """Iteration by iteration from the same sets: one pass of the compiled loop against the torch
    loop's exact solve and residual (the pass, the solution, its residual and exactness), and its
    next set against the primal-dual rule's, on every QP whose iterate is well-posed (and its
    multipliers moderate); both go on from
    the rule's set. (On a singular Schur complement both regularise, and the huge multipliers round
    differently: there the sets are not compared, and whole loops may part.) Then both whole loops:
    where both pass, the same (unique) solution. Returns the compiled loop's ``solved (n,)``."""
    tol = 1e-12
    mask = normalise(qp, warm)
    compared = 0
    for _ in range(max_iter):
        u, s, lam, res, num, solved, exact, _, _ = pdas_compiled.solve_batch(qp, mask, tol, 1.0, 1)
        U, S, L, ok, fac = solve_reduced(qp, mask, check=False)
        R, B, slack = relative_parts(qp, U, S, L)
        # well-posed iterates with moderate multipliers (after a regularised solve the next iterates
        # can carry multipliers of 1e8, whose rounding the condition estimate's 1e12 lets reach 1e-1)
        well = ok & fac.well() & torch.isfinite(L).all(-1) & (L.abs().amax(-1) <= 1e4)
        if fac.S is not None:        # and truly independent rows (the probe misses duplicated ones)
            ev = torch.linalg.eigvalsh(fac.S)
            well = well & (ev[:, 0] >= 1e-10 * ev[:, -1])
        compared += int(well.sum())
        # a residual at tol to rounding may pass in one loop only; none of these does
        assert torch.equal(solved[well], (R <= tol)[well])
        assert torch.equal(exact[solved & well], well[solved & well])
        sc = 1.0 + L[well].abs().amax(-1)
        assert torch.all((u[well] - U[well]).abs().amax(-1) <= 1e-8 * sc)
        assert torch.all((s[well] - S[well]).abs().amax(-1) <= 1e-8 * sc)
        assert torch.all((lam[well] - L[well]).abs().amax(-1) <= 1e-8 * sc)
        assert torch.all((res[solved & well] - R[solved & well]).abs() <= tol)
        nxt = pdas_mask(qp, U, S, L, 1.0, slack)
        go = well & (R > tol)
        act2 = pdas_compiled.solve_batch(qp, mask, tol, 1.0, 2)[7]
        # the set the compiled loop moved to: its second pass's (where the first did not pass); a row
        # whose score lam - c (h - G z) is zero to rounding (weakly active) may go either way
        score = L - slack
        differ = (act2 != nxt) & (go & ~solved)[:, None]
        assert torch.all(score[differ].abs() <= 1e-9 * (1.0 + L.abs().amax(-1, keepdim=True).expand_as(L)[differ]))
        mask = torch.where((ok & (R > tol))[:, None], nxt, mask)      # both loops go on from the torch rule's set
    assert compared >= qp.n                      # (the comparison has content: a pass per QP at least)
    u, s, lam, res, num, solved, exact, act, iters = pdas_compiled.solve_batch(qp, warm, tol, 1.0, max_iter)
    U, S, L, R, B, SOL, EX, ACT, IT = active_set._iterate(qp, normalise(qp, warm), tol, max_iter, 1.0)
    both = solved & SOL
    assert torch.allclose(u[both], U[both], atol=1e-8, rtol=0)
    return solved


@pytest.mark.parametrize("scenario", ["nominal", "poor"])
@pytest.mark.parametrize("with_action", [False, True])
@pytest.mark.parametrize("warm", ["cold", "garbage"])
def test_paper_qps_match_the_torch_loop(scenario, with_action, warm):
    qp = _paper_qp(96, 31, with_action, scenario)
    _compare(qp, _warm(qp, warm, 3), max_iter=10)


@pytest.mark.parametrize("with_action", [False, True])
def test_two_inputs_per_step_match_the_torch_loop(with_action):
    """The point mass: two inputs per step, unbounded velocities (no slacks for them)."""
    qp = _pointmass_qp(64, 32, with_action)
    _compare(qp, _warm(qp, "cold", 0), max_iter=10)
    _compare(qp, _warm(qp, "garbage", 1), max_iter=10)


@pytest.mark.parametrize("with_action", [False, True])
def test_absent_rows_match_the_torch_loop(with_action):
    """Infinite state bounds: their rows absent (no dual, no slack, no residual term)."""
    th = ParametricMPC(ONE_SIDED, A=np.array([[1.0, 0.25], [0.0, 1.0]]), B=np.array([[0.03], [0.25]])).theta().detach()
    s = random_states(64, seed=38)
    a = random_actions(64, seed=38) if with_action else None
    qp = build_qp(th.expand(64, -1), s, a, ONE_SIDED)
    assert not qp.all_valid
    warm = _warm(qp, "garbage", 4)
    _compare(qp, warm, max_iter=10)
    # a garbage warm start holds absent rows too: normalised away, never active, their duals 0
    out = pdas_compiled.solve_batch(qp, warm, 1e-12, 1.0, 10)
    act, lam = out[7], out[2]
    assert not act[:, ~qp.valid].any() and bool((lam[:, ~qp.valid] == 0).all())


def test_constant_rows_on_their_bounds():
    """x_0 exactly on a bound (a constant row with h = 0: the data decide its mode) and on both."""
    s = random_states(32, seed=33)
    s[:4] = torch.tensor([[0.0, 0.3], [1.0, -1.0], [0.0, 1.0], [0.5, 0.0]], dtype=torch.float64)
    qp = build_qp(perturbed_theta(33).expand(32, -1), s, None, PROBLEM)
    assert bool(qp.constant_rows().any())
    _compare(qp, _warm(qp, "cold", 0))
    _compare(qp, _warm(qp, "garbage", 2))


def test_exact_solutions_in_one_pass_from_their_own_sets():
    qp = _paper_qp(64, 34, False, violate=False)
    ref_v, ref_z = exact_values(qp)
    sol = solve(qp, ActiveSetBackend(compiled=True))
    assert (sol.status == SolveStatus.OK).all()
    assert np.max(np.abs(sol.u.numpy() - ref_z[:, :qp.nu])) < 1e-9
    own = active_mask(qp, sol.u, sol.sigma, sol.lam)
    u, _, _, _, _, solved, exact, _, iters = pdas_compiled.solve_batch(qp, own, 1e-12, 1.0, 3)
    assert iters == 1 and bool(solved.all()) and bool(exact.all())
    assert torch.allclose(u, sol.u, atol=1e-12, rtol=0)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 40), with_action=st.booleans(),
       scale=st.sampled_from([0.02, 0.1, 0.25]))
def test_property_random_models_match_the_torch_loop(seed, n, with_action, scale):
    g = torch.Generator().manual_seed(seed)
    P = {k: v.clone() for k, v in PROBLEM.unflatten(scenario_theta("nominal")).items()}
    P["A"] = P["A"] + scale * torch.randn(P["A"].shape, generator=g, dtype=torch.float64)
    P["B"] = P["B"] + scale * torch.randn(P["B"].shape, generator=g, dtype=torch.float64)
    P["f"] = P["f"] + scale * torch.randn(P["f"].shape, generator=g, dtype=torch.float64)
    s = (torch.rand(n, 2, generator=g, dtype=torch.float64) - 0.5) * 4.0
    a = (torch.rand(n, 1, generator=g, dtype=torch.float64) * 2 - 1) if with_action else None
    qp = build_qp(PROBLEM.flatten(P).expand(n, -1), s, a, PROBLEM)
    _compare(qp, _warm(qp, "cold", seed), max_iter=6)


def test_uncompiled_form_is_the_same_code():
    """numba's dispatcher keeps the Python function it compiled (``py_func``): run as plain Python, it
    gives the compiled loop's results (the fallback, if there were one, could only be this code)."""
    qp = _paper_qp(12, 35, True)
    warm = _warm(qp, "garbage", 3)
    out_c = pdas_compiled.solve_batch(qp, warm, 1e-12, 1.0, 3, 4)      # (the rule, then one row at a time)
    saved = {name: getattr(pdas_compiled, name) for name in
             ("pdas_batch", "_solve_on", "_system", "_assemble", "_residual", "_normalise", "_cholesky",
              "_forward", "_backward", "_flip", "_rows_and_scale", "_second_start")}
    try:
        for name, f in saved.items():
            setattr(pdas_compiled, name, f.py_func)
        out_p = pdas_compiled.solve_batch(qp, warm, 1e-12, 1.0, 3, 4)
    finally:
        for name, f in saved.items():
            setattr(pdas_compiled, name, f)
    assert out_c[-1] == out_p[-1]
    for a, b in zip(out_c[:-1], out_p[:-1]):
        if a.dtype == torch.bool:
            assert torch.equal(a, b)
        else:
            fin = torch.isfinite(a)
            assert torch.equal(fin, torch.isfinite(b))
            assert torch.allclose(a[fin], b[fin], atol=1e-13, rtol=1e-13)


def test_backend_statuses_and_values_do_not_depend_on_the_loop():
    qp = _paper_qp(128, 36, False, "poor")
    a = solve(qp, ActiveSetBackend(compiled=True))
    b = solve(qp, ActiveSetBackend(compiled=False))
    assert torch.equal(a.status, b.status) and (a.status == SolveStatus.OK).all()
    assert torch.allclose(a.u, b.u, atol=1e-10, rtol=0)
    assert torch.allclose(a.lam, b.lam, atol=1e-8, rtol=0)


def test_the_torch_loop_takes_what_the_compiled_one_does_not(monkeypatch):
    """float32 QPs, and a machine without numba, are solved by the torch loop (the same results)."""
    def refuse(*args, **kwargs):
        raise AssertionError("the compiled loop was called")
    qp = _paper_qp(16, 37, False)
    ref = solve(qp, ActiveSetBackend(compiled=True))
    monkeypatch.setattr(pdas_compiled, "solve_batch", refuse)
    qp32 = _paper_qp(16, 37, False)
    qp32.H = qp32.H.float()
    assert not active_set.compiled_applies(qp32)
    monkeypatch.setattr(pdas_compiled, "AVAILABLE", False)
    assert not active_set.compiled_applies(qp)
    sol = solve(qp, ActiveSetBackend(compiled=True))
    assert torch.equal(sol.status, ref.status)
    assert torch.allclose(sol.u, ref.u, atol=1e-10, rtol=0)


def test_setting_round_trips():
    from torch_rlmpc import get_backend
    be = ActiveSetBackend(compiled=False, max_iter=4)
    again = get_backend(be.to_dict())
    assert again.compiled is False and again.max_iter == 4 and again.compiled_max_iter == 10
    assert again.host_flips == 10 and get_backend(ActiveSetBackend(host_flips=3).to_dict()).host_flips == 3
    assert ActiveSetBackend().compiled is True
    with pytest.raises(ValueError, match="host_flips must be a positive integer"):
        ActiveSetBackend(host_flips=0)


def test_a_shared_theta_reads_its_one_copy():
    """Arrays of one shared theta (the small path's: ``H``, ``T`` with a leading dimension of 1, ``w``
    one row) give, bit for bit, what the same arrays repeated per QP give."""
    qp = _paper_qp(9, 39, False)
    warm = _warm(qp, "cold", 5).numpy()

    class Shared:
        n, m2, nu, m = qp.n, qp.m2, qp.nu, qp.m
        H, T, w = qp.H[:1].numpy(), qp.T[:1].numpy(), qp.w[0].numpy()
        q, hu, hl, ub, lb, valid = (t.numpy() for t in (qp.q, qp.hu, qp.hl, qp.ub, qp.lb, qp.valid))
        rho, all_valid = qp.rho, qp.all_valid
    assert torch.equal(qp.H, qp.H[:1].expand_as(qp.H))         # (perturbed_theta: one theta for all)
    a = pdas_compiled.solve_arrays(Shared, warm, 1e-12, 1.0, 10)
    b = pdas_compiled.solve_arrays(QPArrays(qp), warm, 1e-12, 1.0, 10)
    assert a[8] == b[8] and a[5].any()
    for x, y in zip(a[:8] + a[9:], b[:8] + b[9:]):
        assert np.array_equal(x, y)


def test_a_host_entry_that_would_decline_every_batch_is_not_asked(monkeypatch):
    """``Backend.hosts()``: the active backend's host entry is the compiled loop, so with
    ``compiled=False`` (or without numba) the dispatch sends its small batches straight to the torch
    entry, without building their host QPs first; the results are the torch path's."""
    from torch_rlmpc import ParametricMPC, get_backend
    from torch_rlmpc.qp import small
    from torch_rlmpc.solve import solve_mpc
    s = torch.tensor([[0.3, -0.2], [0.9, 0.4]], dtype=torch.float64)
    ref = ParametricMPC("poor", backend=ActiveSetBackend(compiled=False))
    th = ref.theta().detach().unsqueeze(0).expand(2, -1)
    want = solve_mpc(th, s, None, ref.problem, ActiveSetBackend(compiled=False), small_batch=False)
    assert ActiveSetBackend().hosts() and get_backend("daqp").hosts()
    assert not ActiveSetBackend(compiled=False).hosts() and not small.has_host_entry(ActiveSetBackend(compiled=False))

    def refuse(*args, **kwargs):
        raise AssertionError("a host QP was built for an entry that declines it")
    monkeypatch.setattr(small, "host_qp", refuse)
    with torch.no_grad():
        got = ref(s)
    assert torch.equal(got.status, want.status) and torch.equal(got.action, want.action)
    monkeypatch.setattr(pdas_compiled, "AVAILABLE", False)
    assert not ActiveSetBackend().hosts() and not get_backend("daqp").hosts()
    with torch.no_grad():
        assert bool(ParametricMPC("poor", backend="daqp")(s).ok.all())


def test_flip_changes_the_row_that_disagrees_most():
    """``_flip``: the one row whose score (positive: the rule holds it) disagrees with the set by the
    most; rows that agree, a zero score and NaN are never taken; False where nothing disagrees."""
    trial = np.array([True, False, False, True, False])
    score = np.array([-0.5, 2.0, -9.0, 3.0, np.nan])     # rows 0 and 1 disagree; 1 by more
    assert pdas_compiled._flip(trial, score)
    assert trial.tolist() == [True, True, False, True, False]
    assert pdas_compiled._flip(trial, score) and trial.tolist() == [False, True, False, True, False]
    assert not pdas_compiled._flip(trial, score)         # every row agrees now (NaN is no disagreement)
    zero = np.array([False, True])                       # row 1 disagrees with a score of 0: not taken
    assert not pdas_compiled._flip(zero, np.array([0.0, 0.0])) and zero.tolist() == [False, True]
    agree = np.array([False, True])
    assert not pdas_compiled._flip(agree, np.array([-1.0, 1.0])) and agree.tolist() == [False, True]


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 10_000), off=st.integers(1, 3), with_action=st.booleans())
def test_property_one_row_at_a_time_ends_on_the_exact_solution(seed, off, with_action):
    """Guesses ``off`` present rows away from each QP's own active set, the rule given one solve
    (``max_iter = 1``: every guess it does not solve goes on to the second phase): a QP the first
    phase solves is left as it was, bit for bit; every QP the second solves is exact, passes the
    check and is the oracle's solution; and the phase solves some (the test has content)."""
    n = 24
    qp = _paper_qp(n, seed, with_action)
    sol = solve(qp, ActiveSetBackend(compiled=True, host_flips=1))
    assert (sol.status == SolveStatus.OK).all()
    own = active_mask(qp, sol.u, sol.sigma, sol.lam)
    g = np.random.default_rng(seed)
    guess = own.clone()
    present = np.flatnonzero(qp.valid.numpy())
    for i in range(n):
        rows = g.choice(present, size=off, replace=False)
        guess[i, rows] = ~guess[i, rows]
    first = pdas_compiled.solve_batch(qp, guess, 1e-12, 1.0, 1, 0)
    both = pdas_compiled.solve_batch(qp, guess, 1e-12, 1.0, 1, 10)
    s0, s1 = first[5] & first[6], both[5] & both[6]
    assert bool((s1 | ~s0).all())                        # the second phase loses nothing
    for a, b in zip(first[:8], both[:8]):               # ... and leaves what the first solved alone
        assert torch.equal(a[s0], b[s0])
    new = s1 & ~s0
    assert int(new.sum()) >= n // 4
    _, ref_z = exact_values(qp)
    u, res = both[0], both[3]
    assert bool((res[new] <= 1e-12).all())
    assert np.max(np.abs(u[new].numpy() - ref_z[new.numpy(), :qp.nu])) < 1e-9
    assert torch.allclose(u[new], sol.u[new], atol=1e-12, rtol=0)


def test_the_host_entry_puts_the_closed_loops_wandering_guesses_right(monkeypatch):
    """Along the paper's closed loop, warm-started from the previous solve, the rule wanders on a
    few guesses a row or two off (10 solves, no pass). With ``host_flips`` the host entry solves them
    itself, on the set DAQP finds: the same actions and sets as with DAQP's pass, and DAQP not called."""
    from experiments.cases import get_case
    from torch_rlmpc.solvers import daqp_backend
    case = get_case("paper")
    ref = ParametricMPC(case.problem, **case.scenarios["nominal"], backend=ActiveSetBackend(host_flips=1))
    env = case.make_env(case.x0)
    x = torch.from_numpy(env.reset(seed=0)[0]).unsqueeze(0)
    states, warms, ws = [], [], None
    with torch.no_grad():
        for _ in range(60):
            res = ref(x, warm_start=ws)
            states.append(x), warms.append(ws)
            ws = res.active
            x = torch.from_numpy(env.step(res.action[0].numpy())[0]).unsqueeze(0)
    wander = []
    for s, w in zip(states, warms):
        qp = build_qp(ref.theta().detach().unsqueeze(0), s, None, ref.problem)
        guess = torch.zeros(1, qp.m, dtype=torch.bool) if w is None else w
        if not bool(pdas_compiled.solve_batch(qp, guess, 1e-12, 1.0, 10)[5][0]):
            wander.append((s, w))
    assert len(wander) >= 2
    calls = []
    real = daqp_backend.daqp_active_sets_host
    monkeypatch.setattr(active_set, "daqp_active_sets_host", lambda qp: calls.append(1) or real(qp))
    fixed = ParametricMPC(case.problem, **case.scenarios["nominal"])          # host_flips at its default
    assert fixed.backend.host_flips > 1
    with torch.no_grad():
        for s, w in wander:
            a = ref(s, warm_start=w)
            n_ref = len(calls)
            b = fixed(s, warm_start=w)
            assert len(calls) == n_ref                  # the default host entry did not call DAQP
            assert bool(a.ok.all()) and bool(b.ok.all())
            assert torch.equal(a.active, b.active) and torch.allclose(a.action, b.action, atol=1e-13, rtol=0)
            assert torch.allclose(a.value, b.value, atol=1e-12, rtol=1e-12)
    assert calls                                        # ... where the reference's did
