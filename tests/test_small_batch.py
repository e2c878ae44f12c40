"""The small-batch path (torch_rlmpc/qp/small.py, numpy + DAQP) against the batched torch path, its oracle.

Every comparison solves the same QPs both ways (``small_batch=True`` / ``False``) and asks for the
same values, actions, trajectories, slacks, duals, statuses and reasons (1e-9 on the problem's
scale), the same active sets (up to rows that are active only by rounding: dual and slack both
below 1e-9) and the same J_Q; on random states, states exactly on their bounds, states so far out
that every input saturates, infeasible-without-slack states, Q at the policy's own action (the kink
of canonical_duals), duplicated rows, ill-conditioned and non-convex QPs, float32, and a hypothesis
property test over all of them. Where the small path declines a batch, the torch path's answer is
what the caller gets, so the results are the same by construction; the tests also check that it
declines only what it must (the common cases are solved on it).
"""
import dataclasses

import numpy as np
import pytest
import torch
from torch import Tensor
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from .helpers import PROBLEM, examples, perturbed_theta, random_states, scenario_theta
from .test_layer_trust import _theta
from torch_rlmpc import LinearMPCProblem, ParametricMPC, SolveStatus, get_backend
from torch_rlmpc.qp import kkt, small
from torch_rlmpc.cases import pointmass as pm
from torch_rlmpc.solve import solve_mpc, solve_small
from torch_rlmpc.jacobians import value_jacobian, value_jacobian_small

TOL = 1e-9
POINTMASS = LinearMPCProblem(**pm.problem_kwargs())
CART = LinearMPCProblem(nx=2, nu=1, horizon=15, gamma=0.95, state_cost=np.eye(2), input_cost=[[0.1]],
                        x_lower=[0.0, -np.inf], x_upper=[np.inf, np.inf], slack_weight=[100.0, 0.0],
                        u_lower=[-1.0], u_upper=[1.0])
"""The README's own problem: infinite bounds (absent rows), an unbounded coordinate (no slacks)."""


ROUNDING = 10.0
"""Two exact solutions of one QP (the torch path, the numpy path) agree to ``ROUNDING eps cond(H)``
relative: the forward error of a solve with the condensed Hessian. Never looser than ``TOL``."""


def _tolerance(qp) -> float:
    """The agreement that the conditioning of a batch's condensed Hessians allows (relative)."""
    H = qp.H.detach().double()
    if H.numel() == 0 or not bool(torch.isfinite(H).all()):
        return TOL
    ev = torch.linalg.eigvalsh(H)
    if not bool((ev[:, 0] > 0).all()):
        return TOL
    cond = float((ev[:, -1] / ev[:, 0]).max())
    return max(TOL, ROUNDING * torch.finfo(torch.float64).eps * cond)


def _kkt_bound(qp) -> float:
    """The scaled KKT residual an optimal point of ``qp`` may show: the certification's 1e-6, or what
    the conditioning allows where that is more. Certification checks a point before its duals are
    split canonically (:func:`~torch_rlmpc.qp.kkt.canonical_duals`); on an ill-conditioned QP with
    duals of 1e10 that split rounds at 1e-4 absolute, which the slack block's stationarity term, scaled
    by its net (not its separate) terms, reads as 1e-6."""
    return max(1e-6, _tolerance(qp))


def _close(a, b, what, tol=TOL):
    a, b = a.detach().double(), b.detach().double()
    both_nan = torch.isnan(a) & torch.isnan(b)
    assert torch.equal(torch.isnan(a), torch.isnan(b)), f"{what}: NaN pattern differs"
    a, b = torch.where(both_nan, 0.0, a), torch.where(both_nan, 0.0, b)
    err = float((a - b).abs().max()) if a.numel() else 0.0
    scale = 1.0 + (float(b.abs().max()) if b.numel() else 0.0)
    assert err <= tol * scale, f"{what}: differs by {err:.3g} (scale {scale:.3g}, tolerance {tol:.3g})"
    return err / scale


def weakly_active(res) -> Tensor:
    """``(n,)`` bool: a row sits on its bound with a zero dual (no strict complementarity), or a
    constant row sits on its bound, where the optimal duals form a set rather than a point: each path returns one member of it (both pass the
    KKT check), and J_Q, the Lagrangian's derivative at those duals, is one subgradient of a value
    that has a kink there."""
    sol = res.solution
    slack = (res.qp.h() - res.qp.G_times(sol.u, sol.sigma)).abs()
    on = slack <= 1e-9 * (1.0 + res.qp.h().abs())
    if not res.qp.all_valid:
        on = on & res.qp.valid
    weak = (on & (sol.lam.abs() <= 1e-9)).any(-1)
    # a constant state row on its bound (x_1 in Q(s, pi(s))): its bound row and its slack's row
    # coincide, any split of their dual is optimal, and the value has one-sided derivatives there
    up, lo = kkt.on_bound(res.qp)
    return weak | (up | lo).any(-1)


def compare(pb, theta, state, action=None, backend="active", warm=None, expect_small=None, degenerate=False):
    """Solve both ways and compare everything; returns ``(torch result, small result or None)``.

    ``degenerate``: the batch is degenerate by construction (Q(s, pi(s))); there one path may flag a
    sample INACCURATE that the other certifies, provided the certified point is a KKT point (a
    conservative flag, not a wrong OK: known for the torch path's daqp backend at the paper's
    nominal s = (-1, 1), a = pi(s), whose DAQP active set leaves a residual of 0.75)."""
    be = get_backend(backend)
    n = state.shape[0]
    T = theta.expand(n, -1) if theta.dim() == 1 else theta
    with torch.no_grad():
        ref = solve_mpc(T, state, action, pb, be, warm_start=warm, small_batch=False)
        got = solve_mpc(T, state, action, pb, be, warm_start=warm, small_batch=True)
        direct = solve_small(T, state, action, pb, be, warm)
    if expect_small is not None:
        assert (direct is not None) == expect_small, "the small path declined" if expect_small else "not declined"
    agree = got.status == ref.status
    if degenerate:
        for i in (~agree).nonzero().flatten().tolist():
            statuses = {int(got.status[i]), int(ref.status[i])}
            assert statuses == {int(SolveStatus.OK), int(SolveStatus.INACCURATE)}, statuses
            certified = got if int(got.status[i]) == int(SolveStatus.OK) else ref
            cs, qi = certified.solution, ref.qp.select(torch.tensor([i]))
            assert float(kkt.kkt_residual(qi, cs.u[i:i + 1], cs.sigma[i:i + 1], cs.lam[i:i + 1])) <= _kkt_bound(qi)
    else:
        assert bool(agree.all()), f"statuses differ: {got.status.tolist()} vs {ref.status.tolist()}"
    assert torch.equal(got.reason[agree], ref.reason[agree])
    tol = _tolerance(ref.qp)
    for name in ("value", "action", "states", "inputs", "slacks"):
        _close(getattr(got, name)[agree], getattr(ref, name)[agree], name, tol)
    ok = ref.ok & agree
    _close(got.solution.u[ok], ref.solution.u[ok], "u", tol)
    unique = ok & ~weakly_active(ref) & ~weakly_active(got)
    _close(got.solution.lam[unique], ref.solution.lam[unique], "duals", tol)
    for i in (ok & ~unique).nonzero().flatten().tolist():     # each path's duals are optimal duals
        qi, gs = ref.qp.select(torch.tensor([i])), got.solution
        assert float(kkt.kkt_residual(qi, gs.u[i:i + 1], gs.sigma[i:i + 1], gs.lam[i:i + 1])) <= _kkt_bound(qi)
    if bool(ref.ok.all()) and bool(agree.all()):
        sol = ref.solution
        slack = (ref.qp.h() - ref.qp.G_times(sol.u, sol.sigma)).abs()
        tiny = (torch.minimum(sol.lam.abs(), got.solution.lam.abs()) < 1e-9) & (slack < 1e-9)   # weakly active
        assert torch.equal(got.active | tiny, ref.active | tiny), "active sets differ"
        for name in ("H", "q", "T", "hu", "hl", "const", "c", "Tfull"):
            _close(getattr(got.qp, name), getattr(ref.qp, name), f"qp.{name}")
    return ref, direct


CASES = [("paper-nominal", PROBLEM, lambda: scenario_theta("nominal")),
         ("paper-poor", PROBLEM, lambda: scenario_theta("poor")),
         ("paper-perturbed", PROBLEM, lambda: perturbed_theta(3)),
         ("pointmass", POINTMASS, lambda: ParametricMPC(POINTMASS, **pm.SCENARIOS["nominal"]).theta().detach()),
         ("cart", CART, lambda: ParametricMPC(CART, A=[[1.0, 0.1], [0.0, 1.0]], B=[[0.0], [0.1]]).theta().detach())]


def _states(pb, n, seed):
    g = torch.Generator().manual_seed(seed)
    if pb.nx == 2:
        return random_states(n, seed)
    return torch.rand(n, pb.nx, generator=g, dtype=torch.float64) * 1.4 - 0.2


@pytest.mark.parametrize("name,pb,theta", CASES, ids=[c[0] for c in CASES])
@pytest.mark.parametrize("n", [1, 4, 16])
@pytest.mark.parametrize("with_action", [False, True])
def test_random_states_give_the_batched_results(name, pb, theta, n, with_action):
    th = theta()
    s = _states(pb, n, 10 + n)
    a = None
    if with_action:
        g = torch.Generator().manual_seed(n)
        a = torch.rand(n, pb.nu, generator=g, dtype=torch.float64) * 2 - 1
    ref, direct = compare(pb, th, s, a, expect_small=True)
    assert bool(ref.ok.all())


@pytest.mark.parametrize("backend", ["active", "daqp"])
def test_degenerate_states(backend):
    """States exactly on a bound, outside it (infeasible without the slack), so far out that every
    input saturates, and Q at the policy's own action (the state held on its bound becomes a
    constant row on it: the duals split by canonical_duals)."""
    th = scenario_theta("nominal")
    s = torch.tensor([[0.0, 0.0], [0.0, -0.5], [-0.2, 0.3], [1.0, 1.0], [4.0, -4.0], [-3.0, 3.0],
                      [0.0, 1.1], [1.7, 1.1]], dtype=torch.float64)
    for i in range(s.shape[0]):          # the numpy path must take each of them (a decline fails the test)
        compare(PROBLEM, th, s[i:i + 1], backend=backend, expect_small=True)
    compare(PROBLEM, th, s, backend=backend, expect_small=True)
    with torch.no_grad():
        pi = solve_mpc(th.expand(8, -1), s, None, PROBLEM, backend, small_batch=False)
    compare(PROBLEM, th, s, pi.action.clamp(-1, 1), backend=backend, expect_small=True)
    for i in range(s.shape[0]):
        compare(PROBLEM, th, s[i:i + 1], pi.action[i:i + 1].clamp(-1, 1), backend=backend, expect_small=True)
    compare(PROBLEM, th, s, torch.full((8, 1), 1.0, dtype=torch.float64), backend=backend,   # saturated a
            expect_small=True)


def test_warm_starts_any_guess_gives_the_same_solution():
    th = scenario_theta("poor")
    s = random_states(6, 5)
    m = PROBLEM.rows(False).m
    g = torch.Generator().manual_seed(0)
    for guess in (torch.zeros(6, m, dtype=torch.bool), torch.ones(6, m, dtype=torch.bool),
                  torch.rand(6, m, generator=g) > 0.5):
        compare(PROBLEM, th, s, warm=guess, expect_small=True)
        for i in range(6):
            compare(PROBLEM, th, s[i:i + 1], warm=guess[i:i + 1], expect_small=True)
    with pytest.raises(ValueError, match="warm_start must be a bool tensor of shape"):
        with torch.no_grad():
            solve_mpc(th[None], s[:1], None, PROBLEM, "active", warm_start=torch.zeros(1, 3, dtype=torch.bool),
                      small_batch=True)


def test_a_closed_loop_trajectory_warm_started_matches_step_by_step():
    """The controller in the loop: one state at a time, warm-started from the previous solve (the
    cached factorisations of the active sets met before are reused along the way)."""
    from torch_rlmpc.cases.paper import PaperPlant
    mpc = ParametricMPC("poor")
    th = mpc.theta().detach()
    env = PaperPlant()
    x, _ = env.reset(seed=3)
    ws_s = ws_t = None
    for _ in range(60):
        s = torch.tensor(x[None], dtype=torch.float64)
        with torch.no_grad():
            ref = solve_mpc(th[None], s, None, PROBLEM, "active", warm_start=ws_t, small_batch=False)
            got = solve_mpc(th[None], s, None, PROBLEM, "active", warm_start=ws_s, small_batch=True)
        assert torch.equal(got.status, ref.status)
        _close(got.value, ref.value, "value")
        _close(got.action, ref.action, "action")
        ws_s, ws_t = got.active, ref.active
        x, *_ = env.step(got.action[0].numpy())


def test_unsolvable_batches_go_to_the_torch_path():
    """A non-PSD S, an indefinite Hessian, an ill-conditioned one (unstable A over N = 20): the small
    path declines, and the caller gets the torch path's statuses and reasons."""
    th = scenario_theta("nominal").clone()
    P = PROBLEM.unflatten(th.clone())
    P["S"] = -torch.eye(2, dtype=torch.float64)
    bad = PROBLEM.flatten(P)
    s = random_states(3, 1)
    ref, direct = compare(PROBLEM, bad, s, expect_small=False)
    assert bool((ref.status == SolveStatus.FAILED).all())
    mixed = torch.stack([th, bad, th])
    ref, direct = compare(PROBLEM, mixed, s, expect_small=False)
    assert ref.status.tolist() == [0, 2, 0]
    # an unstable model over N = 20 (condensed Hessian of condition number 5.6e10, below the 1e12
    # gate): the maths has an answer, so whether a sample is certified depends on the machine's
    # rounding near accept_tol; the contract is that both paths give the same statuses (compare),
    # and that every OK sample is an exact KKT point with its hard bounds
    pb, th_u = _theta("unstable", 0.0, 0)
    ref, _ = compare(pb, th_u, torch.tensor([[0.5, 0.2], [2.0, -1.0]], dtype=torch.float64))
    sol = ref.solution
    for i in ref.ok.nonzero().flatten().tolist():
        qi = ref.qp.select(torch.tensor([i]))
        assert float(kkt.kkt_residual(qi, sol.u[i:i + 1], sol.sigma[i:i + 1], sol.lam[i:i + 1])) <= 1e-6
        assert float(ref.inputs[i].abs().max()) <= 1.0 + 2e-6
    # and a Hessian past the gate (A = 10 I over N = 10) is never certified by either path
    pb10 = dataclasses.replace(PROBLEM, horizon=10)
    th10 = ParametricMPC(pb10, A=10 * np.eye(2), B=[[0.0312], [0.25]], S=np.eye(2)).theta().detach()
    ref10, direct10 = compare(pb10, th10, torch.tensor([[0.5, 0.2], [-0.3, 0.1]], dtype=torch.float64))
    assert direct10 is None and not bool(ref10.ok.any())


def test_dispatch_rule():
    """No autograd and a small CPU batch on a backend that declares small_batch: the small path;
    autograd, a larger batch, or an ipm/qpth backend: the torch path (same results either way)."""
    mpc = ParametricMPC()
    s = random_states(3, 2)
    Small = type(solve_small(mpc.theta().detach()[None], s[:1], None, PROBLEM, mpc.backend))
    with torch.no_grad():
        assert isinstance(mpc(s), Small)
        assert isinstance(ParametricMPC(backend="daqp")(s), Small)
        assert not isinstance(ParametricMPC(backend="ipm")(s), Small)
        assert not isinstance(mpc(random_states(small.SMALL_BATCH_MAX + 1, 0)), Small)
        big = ParametricMPC(POINTMASS, **pm.SCENARIOS["nominal"])          # 40 free inputs per QP
        n_max = small.SMALL_WORK_MAX // (POINTMASS.horizon * POINTMASS.nu)
        assert isinstance(big(torch.full((n_max, 4), 0.5, dtype=torch.float64)), Small)
        assert not isinstance(big(torch.full((n_max + 1, 4), 0.5, dtype=torch.float64)), Small)
    res = mpc(s)                                        # parameters require grad: polished torch path
    assert not isinstance(res, Small) and res.value.requires_grad
    res.value.sum().backward()
    assert torch.isfinite(mpc.A.grad).all()


def test_a_backend_without_a_host_entry_is_solved_by_its_torch_entry():
    """The small path calls a backend only through its host entry (``solve_host``): a registered
    backend that declares ``small_batch`` without one, or a subclass of a built-in that brings its
    own ``_solve`` (the inherited host entry is not its algorithm), is solved by its ``_solve``."""
    from torch_rlmpc import register_backend, unregister_backend
    from torch_rlmpc.solvers.registry import ActiveSetBackend, DAQPBackend
    calls = []

    @dataclasses.dataclass
    class Own(DAQPBackend):
        name = "own-small"
        small_batch = True

        def _solve(self, qp, warm_start=None):
            calls.append(qp.n)
            return super()._solve(qp, warm_start)

    @dataclasses.dataclass
    class Settings(ActiveSetBackend):           # settings only: the host entry stays
        name = "settings-small"
        max_iter: int = 5

    register_backend(Own)
    register_backend(Settings)
    try:
        assert Own.solve_host is None and not small.has_host_entry(Own())
        assert small.has_host_entry(Settings()) and small.has_host_entry(get_backend("daqp"))
        s = random_states(3, 4)
        th = scenario_theta("nominal").expand(3, -1)
        with torch.no_grad():
            mine = solve_mpc(th, s, None, PROBLEM, "own-small")
            ref = solve_mpc(th, s, None, PROBLEM, "daqp", small_batch=False)
            assert calls == [3] and bool(mine.ok.all())
            _close(mine.value, ref.value, "values")
            assert small.solve_host(th, s, None, PROBLEM, Settings()) is not None
    finally:
        unregister_backend("own-small")
        unregister_backend("settings-small")


@pytest.mark.parametrize("with_action", [False, True])
@pytest.mark.parametrize("name,pb,theta", CASES, ids=[c[0] for c in CASES])
def test_jacobian_matches_the_lagrangian_route(name, pb, theta, with_action):
    """J_Q by the costates of the uncondensed problem equals autograd through the condensed
    Lagrangian (and, per sample, the batched route)."""
    th = theta()
    n = 10
    s = _states(pb, n, 7)
    a = None
    if with_action:
        g = torch.Generator().manual_seed(1)
        a = torch.rand(n, pb.nu, generator=g, dtype=torch.float64) * 2 - 1
    T = th.expand(n, -1)
    v0, J0, r0 = value_jacobian(T, s, a, pb, "active", small_batch=False)
    v1, J1, r1 = value_jacobian(T, s, a, pb, "active", small_batch=True)
    assert torch.equal(r0.status, r1.status)
    _close(v1, v0, "values")
    _close(J1, J0, "J_Q")
    assert value_jacobian_small(T, s, a, pb, get_backend("active")) is not None


def test_jacobian_of_the_kink_and_per_sample_thetas():
    th = torch.stack([scenario_theta("nominal"), perturbed_theta(1), scenario_theta("poor")])
    s = torch.tensor([[0.0, 0.5], [0.4, -0.2], [-0.1, 0.9]], dtype=torch.float64)
    with torch.no_grad():
        pi = solve_mpc(th, s, None, PROBLEM, "active", small_batch=False)
    for a in (pi.action, None):
        v0, J0, _ = value_jacobian(th, s, a, PROBLEM, "active", small_batch=False)
        v1, J1, _ = value_jacobian(th, s, a, PROBLEM, "active", small_batch=True)
        direct = value_jacobian_small(th, s, a, PROBLEM, get_backend("active"))
        assert direct is not None, "the numpy path declined: the test would compare torch with torch"
        assert torch.equal(direct[1], J1), "value_jacobian(small_batch=True) did not return the numpy path's J_Q"
        _close(J1, J0, "J_Q")


def test_float32_gives_the_batched_float32_results():
    mpc = ParametricMPC(dtype=torch.float32)
    th = mpc.theta().detach()
    s = random_states(5, 4).float()
    with torch.no_grad():
        ref = solve_mpc(th.expand(5, -1), s, None, PROBLEM, "active", small_batch=False)
        got = solve_mpc(th.expand(5, -1), s, None, PROBLEM, "active", small_batch=True)
    assert got.value.dtype == torch.float32 and got.action.dtype == torch.float32
    assert torch.equal(got.value, ref.value) or float((got.value - ref.value).abs().max()) <= 1e-5
    assert float((got.action - ref.action).abs().max()) <= 1e-6
    v, J, _ = value_jacobian(th.expand(5, -1), s, None, PROBLEM, "active", small_batch=True)
    assert J.dtype == torch.float32


def test_results_pickle_and_read_lazily():
    with torch.no_grad():
        res = ParametricMPC()(random_states(2, 0))
    import pickle
    back = pickle.loads(pickle.dumps(res))
    assert torch.equal(back.states, res.states) and back.qp.H.shape == res.qp.H.shape
    assert [f.name for f in dataclasses.fields(res)][:3] == ["value", "action", "states"]
    assert res.failures() == ""
    assert torch.equal(back.value, res.value)


def test_the_value_made_when_first_read_is_the_value_of_the_solution():
    """The host path's value is made when first read (a controller reads only the action): it is the
    torch path's value, bit for bit the value made at once from the same arrays, in the result's
    dtype, whatever the caller did to the inputs and slacks tensors (which view the solution) first."""
    from torch_rlmpc.qp import small
    from torch_rlmpc.qp.condensed import objective_of
    s = random_states(4, 3)
    mpc = ParametricMPC("poor")
    th = mpc.theta().detach().unsqueeze(0).expand(4, -1)
    with torch.no_grad():
        qp, sol = small.solve_host(th, s, None, mpc.problem, mpc.backend)
        now = objective_of(qp.H, qp.q, qp.k.w, qp.k.rho, qp.const, sol.u, sol.sigma)
        res = mpc(s)
        assert "value" not in res.__dict__           # not made yet
        res.inputs.zero_()
        res.slacks.zero_()
        assert np.array_equal(res.value.numpy(), now) and "value" in res.__dict__
        ref = solve_mpc(th, s, None, mpc.problem, "active", small_batch=False)
        assert float((res.value - ref.value).abs().max()) <= 1e-9
        res32 = ParametricMPC("poor", dtype=torch.float32)(s.float())
        assert res32.value.dtype == torch.float32               # (its inputs rounded to float32: 1e-6 relative)
        assert float(((res32.value.double() - ref.value) / ref.value.abs().clamp(min=1.0)).abs().max()) <= 1e-5


_coord = st.one_of(st.floats(-1.6, 1.6, allow_nan=False), st.sampled_from([0.0, 1.0, -1.0]),
                   st.integers(-12, 12).map(lambda k: 0.25 * k), st.floats(-4.0, 4.0, allow_nan=False))


@example(kind="paper", noise=0.2, seed=2965, states=[(0.0, 0.0)], mode="q_pi", action=-1.0, backend="active",
         warm=False)     # a weakly active row: the two paths return different optimal duals
@example(kind="paper", noise=0.0, seed=0, states=[(0.0, 1.5)], mode="q_pi", action=-1.0, backend="active",
         warm=False)     # a kink: J_Q differs by 117 between the paths, both between the one-sided derivatives
@example(kind="paper", noise=0.0, seed=0, states=[(-1.0, 1.75)], mode="q_pi", action=-1.0, backend="active",
         warm=False)
@example(kind="paper", noise=0.0, seed=0, states=[(-1.0, 1.0)], mode="q_pi", action=-1.0, backend="daqp",
         warm=False)     # the torch path's daqp backend flags INACCURATE what the small path certifies
@example(kind="unstable", noise=0.0, seed=0, states=[(0.0, 0.25)], mode="q", action=-1.0, backend="active",
         warm=False)     # cond(H) 5.6e10: the paths agree to what that allows, not to 1e-9
@example(kind="unstable", noise=0.0, seed=0, states=[(0.8580870199439086, 1.0)], mode="q", action=-1.0,
         backend="active", warm=False)     # cond(H) 1.4e10, duals 2e10: the canonical split's KKT residual 1.2e-6
@settings(max_examples=examples(80), deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)
@given(kind=st.sampled_from(["paper", "dup", "unstable"]), noise=st.sampled_from([0.0, 0.05, 0.2]),
       seed=st.integers(0, 10_000), states=st.lists(st.tuples(_coord, _coord), min_size=1, max_size=5),
       mode=st.sampled_from(["v", "q", "q_pi"]), action=st.sampled_from([-1.0, 1.0, 0.3]),
       backend=st.sampled_from(["active", "daqp"]), warm=st.booleans())
def test_property_small_path_equals_batched_path(kind, noise, seed, states, mode, action, backend, warm):
    """States on bounds, saturating states, plans landing exactly on a bound, duplicated rows
    (dependent active sets: the small path must decline or agree) and an unstable model (ill-
    conditioned QPs): statuses, reasons, values, actions, duals and J_Q of the two paths agree."""
    pb, th = _theta(kind, noise, seed)
    s = torch.tensor(states, dtype=torch.float64)
    if kind == "dup":
        s[:, 1] = s[:, 0]
    n = s.shape[0]
    a = None
    if mode == "q":
        a = torch.full((n, 1), action, dtype=torch.float64)
    elif mode == "q_pi":
        with torch.no_grad():
            pi = solve_mpc(th.expand(n, -1), s, None, pb, backend, small_batch=False)
        a = torch.where(pi.ok.unsqueeze(-1), pi.action, torch.zeros_like(pi.action)).clamp(-1.0, 1.0)
    ws = None
    if warm:
        with torch.no_grad():
            ws = solve_mpc(th.expand(n, -1), s.flip(0), a if a is None else a.flip(0), pb, backend,
                           small_batch=False).active
    ref, direct = compare(pb, th, s, a, backend=backend, warm=ws, degenerate=mode == "q_pi")
    # Q(s, pi(s)) puts states on their bounds by construction: degenerate active sets (dependent
    # rows, weakly active ones), which the small path may decline (the torch path then solves them)
    degenerate = bool(weakly_active(ref).any()) or mode == "q_pi"
    if kind == "paper" and bool(ref.ok.all()) and direct is None and not degenerate:
        pytest.fail("the small path declined a batch of well-posed paper QPs that the torch path solved")
    if bool(ref.ok.all()):
        _, J0, _ = value_jacobian(th.expand(n, -1), s, a, pb, backend, small_batch=False)
        _, J1, _ = value_jacobian(th.expand(n, -1), s, a, pb, backend, small_batch=True)
        try:
            _close(J1, J0, "J_Q", _tolerance(ref.qp))
        except AssertionError:
            # where the value has a kink in theta, J_Q is one subgradient and the paths may pick
            # different ones: each must lie between the one-sided derivatives
            _assert_between_one_sided(pb, th, s, a, backend, J0, J1)


def _assert_between_one_sided(pb, th, s, a, backend, *Js, h=1e-6):
    n, p = s.shape[0], th.shape[0]
    E = h * torch.eye(p, dtype=torch.float64)
    with torch.no_grad():
        def V(T):
            k = T.shape[0]
            return solve_mpc(T.repeat_interleave(n, 0), s.repeat(k, 1), None if a is None else a.repeat(k, 1), pb,
                             backend, small_batch=False).value.view(k, n).T          # (n, k)
        v0 = V(th[None])
        fwd, bwd = (V(th + E) - v0) / h, (v0 - V(th - E)) / h
    lo, hi = torch.minimum(fwd, bwd), torch.maximum(fwd, bwd)
    slack = 1e-4 * (1 + torch.maximum(lo.abs(), hi.abs()))
    for J in Js:
        inside = (J >= lo - slack) & (J <= hi + slack)
        assert bool(inside.all()), f"J_Q outside the one-sided derivatives: {J[~inside]} not in [{lo[~inside]}, {hi[~inside]}]"


@pytest.mark.parametrize("name,pb,theta", CASES, ids=[c[0] for c in CASES])
def test_model_jacobian_written_out_equals_autograd(name, pb, theta):
    """J_f written out (affine in A, B, b) against vmap(jacrev(predict)); per-sample thetas."""
    from torch_rlmpc.jacobians import model_jacobian, model_jacobian_autograd
    g = torch.Generator().manual_seed(2)
    n = 9
    th = theta().expand(n, -1) + 0.1 * torch.randn(n, pb.num_params, generator=g, dtype=torch.float64)
    x = torch.randn(n, pb.nx, generator=g, dtype=torch.float64)
    u = torch.randn(n, pb.nu, generator=g, dtype=torch.float64)
    f, J = model_jacobian(th, x, u, pb)
    assert torch.equal(J, model_jacobian_autograd(th, x, u, pb))
    from torch_rlmpc.qp.condensed import predict
    assert torch.equal(f, predict(th, x, u, pb))


def test_host_lapack_gufuncs_are_numpy_linalg_bit_for_bit():
    """The host path's ``lu_solve`` / ``cholesky`` (numpy's LAPACK gufuncs called directly) give
    :func:`numpy.linalg.solve` / :func:`numpy.linalg.cholesky`'s floats exactly, broadcast a shared
    right-hand side the same way, and raise LinAlgError where they do (singular, not PD)."""
    from torch_rlmpc.qp.small_qp import cholesky, lu_solve
    rng = np.random.default_rng(3)
    M = rng.standard_normal((5, 6, 6))
    A = M @ M.swapaxes(-1, -2) + 0.1 * np.eye(6)
    B = rng.standard_normal((5, 6, 3))
    assert np.array_equal(lu_solve(A, B), np.linalg.solve(A, B))
    assert np.array_equal(lu_solve(M, B), np.linalg.solve(M, B))
    p = rng.standard_normal(6)
    assert np.array_equal(lu_solve(A, p[None, :, None]), np.linalg.solve(A, np.broadcast_to(p, (5, 6))[..., None]))
    assert np.array_equal(cholesky(A), np.linalg.cholesky(A))
    with pytest.raises(np.linalg.LinAlgError):
        lu_solve(np.zeros((2, 3, 3)), B[:2, :3])
    with pytest.raises(np.linalg.LinAlgError):
        cholesky(-A)


def test_check_data_with_its_theta_part_checked_keeps_the_per_qp_checks():
    """check_data(theta_checked=True) leaves S to check_theta (which declines a non-PSD S) and still
    declines a QP whose Hessian is not positive definite."""
    from torch_rlmpc.qp.small_qp import Decline, build, check_data, check_theta
    th = scenario_theta("nominal").clone()
    S = PROBLEM.param_slices["S"]
    bad_s = th.clone()
    bad_s[S] = -bad_s[S]
    s = random_states(2, 3).numpy()
    qp = build(bad_s[None].numpy(), s, None, PROBLEM)
    with pytest.raises(Decline):
        check_theta(qp)
    with pytest.raises(Decline):
        check_data(qp)
    check_data(build(th[None].numpy(), s, None, PROBLEM), theta_checked=True)
    qp = build(th[None].numpy(), s, None, PROBLEM)
    qp.H = -qp.H
    with pytest.raises(Decline):
        check_data(qp, theta_checked=True)


def test_a_results_active_set_is_its_own():
    """The host path keeps normalised warm-start masks per theta; a result's ``solution.mask`` is a
    copy, so a caller who edits it in place changes neither another result nor a later solve."""
    from torch_rlmpc import ParametricMPC
    mpc = ParametricMPC()
    s = torch.tensor([[0.2, 0.1]], dtype=torch.float64)
    with torch.no_grad():
        first = mpc(s)
        a = mpc(s, warm_start=first.solution.mask)
        b = mpc(s, warm_start=first.solution.mask)
        kept = b.solution.mask.clone()
        a.solution.mask.logical_not_()
        c = mpc(s, warm_start=first.solution.mask)
    assert torch.equal(b.solution.mask, kept) and torch.equal(c.solution.mask, kept)
    assert torch.equal(c.value, b.value) and int(c.status[0]) == 0


@settings(max_examples=examples(40), deadline=None, derandomize=True)
@given(case=st.sampled_from([c[0] for c in CASES]), fixed=st.booleans(), n=st.sampled_from([1, 2, 10, 32]),
       seed=st.integers(0, 2 ** 16), scale=st.sampled_from([1e-3, 1.0, 1e3]))
def test_a_shared_thetas_qps_are_built_from_its_affine_maps_as_numpy_builds_them(case, fixed, n, seed, scale):
    """The compiled build of a shared theta's QPs (:func:`~torch_rlmpc.qp.small_qp.affine_data`) gives
    the floats of the maps' numpy formulas bit for bit (its products are BLAS's, as numpy's ``@``), and
    the QPs of the whole batch build (:func:`~torch_rlmpc.qp.small_qp.build`, every state's own
    condensing) to rounding; one QP's ``dh`` is :func:`~torch_rlmpc.qp.small_qp.one_rhs`'s."""
    from torch_rlmpc.qp import small_qp
    _, pb, theta = next(c for c in CASES if c[0] == case)
    th = theta().numpy()[None].copy()
    p = small_qp.shared_param(th, pb, fixed)
    assume(not p.declined)
    rng = np.random.default_rng(seed)
    s = rng.standard_normal((n, pb.nx)) * scale
    a = rng.uniform(np.asarray(pb.u_lower), np.asarray(pb.u_upper), size=(n, pb.nu)) if fixed else None
    qp = small_qp.build_shared(p, s, a)
    q0, e = p.qp0, (s if a is None else np.concatenate([s, a], -1))
    formula = {"q": q0.q + e @ p.Qe, "hu": q0.hu + e @ p.Hue, "hl": q0.hl + e @ p.Hle,
               "c": (p.c0 + e @ p.Ce).reshape(qp.c.shape),
               "const": q0.const + e @ p.kl + np.add.reduce((e @ p.Kq) * e, -1)}
    whole = small_qp.build(th, s, a, pb)
    for name, value in formula.items():
        assert np.array_equal(getattr(qp, name), value), name
        ref = getattr(whole, name)
        assert np.allclose(getattr(qp, name), ref, rtol=1e-10, atol=1e-10 * (1.0 + np.abs(ref).max())), name
    if n == 1:
        assert np.array_equal(qp.dh, small_qp.one_rhs(dataclasses.replace(qp, dh=None)))
    else:
        assert qp.dh is None
