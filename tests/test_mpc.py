"""ParametricMPC against oracles: exact QP solutions, the Bellman identities, finite differences."""
import dataclasses

import numpy as np
import pytest
import torch

from .helpers import PROBLEM, exact_values, perturbed_theta, random_actions, random_states, scenario_theta
from torch_rlmpc import BACKENDS, PARAM_NAMES, ActiveSetBackend, IPMBackend, ParametricMPC, SolveStatus
from torch_rlmpc.solvers.registry import BUILTIN_BACKENDS
from torch_rlmpc.mpc import project_psd
from torch_rlmpc.functional import solve_mpc
from torch_rlmpc.cases import paper

P = PROBLEM.num_params


@pytest.fixture(scope="module")
def mpc():
    return ParametricMPC()


@pytest.mark.parametrize("backend", list(BACKENDS))
@pytest.mark.parametrize("with_action", [False, True])
def test_values_and_actions_match_exact_solver(backend, with_action):
    n = 64
    mpc = ParametricMPC(backend=backend)
    th = perturbed_theta(3)
    s = random_states(n, seed=1)
    a = random_actions(n, seed=1) if with_action else None
    with torch.no_grad():
        res = mpc(s, a, theta=th)
    ref_v, ref_z = exact_values(res.qp)
    v = res.value.numpy()
    assert (res.status == SolveStatus.OK).all()
    assert np.max(np.abs(v - ref_v) / (1 + np.abs(ref_v))) < 1e-8
    if with_action:
        assert torch.equal(res.action, a)
    else:
        assert np.max(np.abs(res.action[:, 0].numpy() - ref_z[:, 0])) < 1e-6
    # some samples violate the bounds: their slacks are active
    assert (res.slacks[:, 0].abs().sum(-1) > 1e-6).any() and (res.slacks[:, 0].abs().sum(-1) < 1e-9).any()


def test_trajectory_is_the_models_rollout(mpc):
    s = random_states(8, seed=2)
    with torch.no_grad():
        res = mpc(s)
    x = res.states
    for i in range(mpc.problem.horizon):
        assert torch.allclose(x[:, i + 1], mpc.predict(x[:, i], res.inputs[:, i]).detach(), atol=1e-12)
    assert torch.allclose(x[:, 0], s)
    assert res.inputs.abs().max() <= 1 + 1e-9


def test_V_is_min_over_actions_of_Q(mpc):
    n, k = 6, 801
    s = random_states(n, seed=4)
    grid = torch.linspace(-1, 1, k, dtype=torch.float64)
    with torch.no_grad():
        res = mpc(s)
        Q = mpc.q_value(s.repeat_interleave(k, 0), grid.repeat(n).unsqueeze(1)).view(n, k)
        Q_pi = mpc.q_value(s, res.action.clamp(-1, 1))
    V = res.value
    assert (Q >= V.unsqueeze(1) - 1e-8 * (1 + V.abs().unsqueeze(1))).all()  # V <= Q(s, a) for every a
    # the grid's minimum approaches V (Q is convex and smooth in a; spacing 2.5e-3)
    assert ((Q.min(1).values - V) / (1 + V.abs())).max() < 1e-3
    assert torch.allclose(Q_pi, V, rtol=1e-8, atol=1e-8)              # Q(s, pi(s)) = V(s)


def finite_difference(fn, th, h=1e-6):
    cols = []
    for k in range(th.numel()):
        e = torch.zeros_like(th)
        e[k] = h
        cols.append((fn(th + e) - fn(th - e)) / (2 * h))
    return torch.stack(cols, dim=-1)


@pytest.mark.parametrize("with_action", [False, True])
def test_value_gradient_in_every_parameter_matches_fd(with_action):
    n = 12
    mpc = ParametricMPC()
    mpc.set_theta(perturbed_theta(5))
    s = random_states(n, seed=5)
    a = random_actions(n, seed=5) if with_action else None
    res = mpc(s, a)
    res.value.sum().backward()
    grad = torch.cat([getattr(mpc, k).grad.reshape(-1) for k in PARAM_NAMES])
    th0 = mpc.theta().detach()
    fd = finite_difference(lambda t: solve_mpc(t.expand(n, -1), s, a, mpc.problem).value.sum(), th0)
    assert torch.linalg.norm(grad - fd) / torch.linalg.norm(fd) < 1e-6
    # both regimes are covered: some samples have active state constraints, some none
    active = (res.slacks.detach().abs() > 1e-6).flatten(1).any(1)
    assert active.any() and (~active).any()


@pytest.mark.parametrize("backend,method,differentiate", [
    ("active", "lagrangian", "polish"), ("active", "autograd", "polish"),
    ("ipm", "lagrangian", "polish"), ("ipm", "autograd", "polish"),
    ("qpth", "lagrangian", "polish"), ("qpth", "autograd", "native"), ("daqp", "lagrangian", "polish"),
    *[(b, "lagrangian", "polish") for b in BACKENDS if b not in BUILTIN_BACKENDS]])     # a user's own
@pytest.mark.parametrize("with_action", [False, True])
def test_jacobian_routes_agree_with_fd(backend, method, differentiate, with_action):
    n = 10
    mpc = ParametricMPC(backend=backend, differentiate=differentiate)
    th = perturbed_theta(7)
    s = random_states(n, seed=7)
    a = random_actions(n, seed=7) if with_action else None
    v, J, res = mpc.jacobian(s, a, method=method, theta=th)
    assert J.shape == (n, P)
    fd = finite_difference(lambda t: solve_mpc(t.expand(n, -1), s, a, mpc.problem).value, th)
    assert torch.linalg.norm(J - fd) / torch.linalg.norm(fd) < 1e-6
    assert (torch.linalg.norm(J - fd, dim=1) / (1 + torch.linalg.norm(fd, dim=1))).max() < 1e-5


def test_action_gradient_matches_fd():
    """The policy layer: d pi(s) / d theta through the differentiable solution."""
    n = 12
    mpc = ParametricMPC()
    th = perturbed_theta(9).requires_grad_(True)
    s = random_states(n, seed=11, violate=False) * 0.5
    res = mpc(s, theta=th)
    u0 = res.action[:, 0]
    interior = (u0.abs() < 0.99).detach()
    assert interior.any()
    weights = torch.linspace(1, 2, n, dtype=torch.float64) * interior

    (g,) = torch.autograd.grad((u0 * weights).sum(), th)

    def polished_action(t):  # a differentiable solve is polished on its active set: exact to rounding
        t = t.expand(n, -1).clone().requires_grad_(True)
        return (solve_mpc(t, s, None, mpc.problem).action[:, 0] * weights).sum().detach()
    fd = finite_difference(polished_action, th.detach())
    assert g.abs().max() > 1e-3
    assert torch.linalg.norm(g - fd) / torch.linalg.norm(fd) < 1e-5


def test_policy_layer_can_be_fitted_with_an_optimiser():
    """Imitation: Adam on the MPC's parameters brings pi(s) towards a teacher MPC's actions."""
    torch.manual_seed(0)
    teacher = ParametricMPC()
    teacher.set_theta(perturbed_theta(30))
    s = random_states(32, seed=12, violate=False) * 0.6
    with torch.no_grad():
        target = teacher(s).action
    student = ParametricMPC()
    opt = torch.optim.Adam(student.parameters(), lr=0.01)
    losses = []
    for _ in range(20):
        loss = ((student(s).action - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        student.project_()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.3 * losses[0]


def test_batched_parameter_sets_equal_a_loop():
    n = 5
    ths = torch.stack([perturbed_theta(20 + r) for r in range(n)])
    s = random_states(n, seed=13)
    a = random_actions(n, seed=13)
    mpc = ParametricMPC()
    with torch.no_grad():
        batched = mpc(s, a, theta=ths)
        for r in range(n):
            single = mpc(s[r:r + 1], a[r:r + 1], theta=ths[r])
            assert torch.allclose(batched.value[r], single.value[0], rtol=1e-10, atol=1e-10)
            assert torch.allclose(batched.states[r], single.states[0], atol=1e-8)
    _, Jb, _ = mpc.jacobian(s, a, theta=ths)
    for r in range(n):
        _, Js, _ = mpc.jacobian(s[r:r + 1], a[r:r + 1], theta=ths[r])
        assert torch.allclose(Jb[r], Js[0], rtol=1e-7, atol=1e-7)


def test_predict_is_the_affine_model_and_differentiable():
    mpc = ParametricMPC()
    x = random_states(4, seed=14)
    u = random_actions(4, seed=14)
    f = mpc.predict(x, u)
    ref = x @ mpc.A.detach().T + u @ mpc.B.detach().T + mpc.b.detach()
    assert torch.allclose(f.detach(), ref)
    f.sum().backward()
    assert mpc.A.grad.abs().max() > 0
    assert mpc.S.grad is None or float(mpc.S.grad.abs().max()) == 0.0


def test_initial_guesses_and_dare():
    init = paper.initial_model("poor")
    assert set(init) == {"A", "B"}
    np.testing.assert_array_equal(init["A"], [[1.0, 1.0], [0.0, 1.0]])
    poor = ParametricMPC("poor")
    A, B = init["A"], init["B"]
    S = poor.S.detach().numpy()
    R = 0.5
    # the DARE: S = A'SA - A'SB (R + B'SB)^-1 B'SA + I
    rhs = A.T @ S @ A - A.T @ S @ B @ np.linalg.inv(R + B.T @ S @ B) @ B.T @ S @ A + np.eye(2)
    assert np.allclose(S, rhs, atol=1e-10)
    # a scenario name is the paper's problem with that scenario's initial model
    explicit = ParametricMPC(paper.PROBLEM, **paper.initial_model("poor"))
    assert explicit.problem == poor.problem == PROBLEM
    assert torch.equal(explicit.theta(), poor.theta())
    nominal = ParametricMPC()
    assert torch.equal(nominal.theta(), ParametricMPC("nominal").theta())
    assert torch.allclose(nominal.B.detach(), torch.tensor([[0.0312], [0.25]], dtype=torch.float64))
    for name in ("V0", "f", "b", "x_lb", "x_ub"):
        assert float(getattr(nominal, name).detach().abs().max()) == 0.0
    assert nominal.V0.shape == (1,) and nominal.f.shape == (3,) and nominal.B.shape == (2, 1)
    assert nominal.A.dtype == torch.float64
    assert PROBLEM.num_params == 20


@pytest.mark.parametrize("A,B", [(3 * np.eye(2), [[0.0813], [0.2]]),     # both modes 3, one input
                                 (np.eye(2), [[1.0], [0.0]]),               # an uncontrollable integrator
                                 ([[1.2, 0.0], [0.0, 0.5]], [[0.0], [1.0]])])   # the unstable mode unreachable
def test_dare_of_a_pair_that_is_not_stabilisable_is_refused(A, B):
    """No stabilising S exists: building with the default S is refused, naming the way out."""
    with pytest.raises(ValueError, match="no stabilising solution.*pass S= explicitly"):
        ParametricMPC(PROBLEM, A=A, B=B)
    ParametricMPC(PROBLEM, A=A, B=B, S=np.eye(2))             # an explicit S is the user's choice


def test_dare_answer_is_checked_not_trusted(monkeypatch):
    """Where a LAPACK build returns a number for a DARE without a stabilising solution (as one did
    for A = 3 I), the module refuses all the same: the closed loop and the residual are checked."""
    from torch_rlmpc import mpc as mpc_module
    A, B = 3 * np.eye(2), np.array([[0.0813], [0.2]])
    fake = np.array([[2.0, -1.0], [-1.0, 0.3]])                 # indefinite, not a solution
    monkeypatch.setattr(mpc_module.scipy.linalg, "solve_discrete_are", lambda *a, **k: fake)
    with pytest.raises(ValueError, match="not stabilisable"):
        mpc_module.dare_terminal_cost(A, B, np.eye(2), 0.5 * np.eye(1))
    good = np.array([[0.9, 0.35], [0.0, 1.1]]), np.array([[0.0813], [0.2]])
    monkeypatch.undo()
    S = mpc_module.dare_terminal_cost(*good, np.eye(2), 0.5 * np.eye(1))
    monkeypatch.setattr(mpc_module.scipy.linalg, "solve_discrete_are", lambda *a, **k: S * 1.001)
    with pytest.raises(ValueError, match="Riccati residual"):                # close, but not a solution
        mpc_module.dare_terminal_cost(*good, np.eye(2), 0.5 * np.eye(1))


def test_other_horizon_is_a_problem_of_its_own():
    """``dataclasses.replace`` gives the same MPC with another horizon: every size follows it."""
    pb15 = dataclasses.replace(PROBLEM, horizon=15)
    assert pb15 != PROBLEM and pb15.num_params == PROBLEM.num_params
    mpc = ParametricMPC(pb15, **paper.initial_model("nominal"))
    s = random_states(6, seed=17)
    with torch.no_grad():
        res = mpc(s)
        res_q = mpc(s, res.action)
    assert res.states.shape == (6, 16, 2) and res.inputs.shape == (6, 15, 1) and res.slacks.shape == (6, 15, 2)
    assert res.qp.m == pb15.rows(False).m == 3 * 30 + 2 * 15 and res_q.qp.m == 3 * 30 + 2 * 14
    ref_v, _ = exact_values(res.qp)
    assert (res.status == SolveStatus.OK).all()
    assert np.max(np.abs(res.value.numpy() - ref_v) / (1 + np.abs(ref_v))) < 1e-8
    assert torch.allclose(res_q.value, res.value, rtol=1e-8, atol=1e-8)   # Q(s, pi(s)) = V(s)
    # a longer horizon of the same discounted cost gives a different (larger) value
    with torch.no_grad():
        v10 = ParametricMPC()(s).value
    assert not torch.allclose(v10, res.value)


def test_state_dict_carries_the_problem():
    pb15 = dataclasses.replace(PROBLEM, horizon=15)
    src = ParametricMPC(pb15, backend=IPMBackend(max_iter=40), **paper.initial_model("poor"))
    with torch.no_grad():
        src.b.add_(0.1)
    dst = ParametricMPC(pb15)
    dst.load_state_dict(src.state_dict())
    assert torch.equal(dst.theta(), src.theta())
    assert dst.backend == src.backend and dst.backend.max_iter == 40
    with pytest.raises(ValueError, match="another problem"):
        ParametricMPC().load_state_dict(src.state_dict())


def test_psd_projection():
    g = torch.Generator().manual_seed(0)
    S = torch.randn(50, 2, 2, generator=g, dtype=torch.float64) * 10
    Pr = project_psd(S)
    assert torch.allclose(Pr, Pr.transpose(-1, -2))
    assert torch.linalg.eigvalsh(Pr).min() >= -1e-12
    psd = project_psd(Pr)
    assert torch.allclose(psd, Pr, atol=1e-12)   # idempotent


def test_kkt_check_flags_a_truncated_solve():
    mpc = ParametricMPC(backend=IPMBackend(max_iter=3))
    with torch.no_grad():
        res = mpc(random_states(16, seed=15))
    assert (res.status != SolveStatus.OK).any()
    # the active-set backend hands what it does not finish to the (here truncated) interior point,
    # whose unfinished samples are flagged too (host_flips=1: the host entry's one-row-at-a-time
    # phase, which would finish these, off)
    mpc = ParametricMPC(backend=ActiveSetBackend(max_iter=1, use_daqp=False, ipm_max_iter=3, host_flips=1))
    with torch.no_grad():
        res = mpc(random_states(16, seed=15))
    fb = res.solution.fallback
    assert fb.any() and (res.status[fb] != SolveStatus.OK).any()
    assert (res.status[~fb] == SolveStatus.OK).all()


def test_non_psd_hessian_is_reported_failed():
    th = perturbed_theta(1)
    Pm = {k: v.clone() for k, v in PROBLEM.unflatten(th).items()}
    Pm["S"] = -100.0 * torch.eye(2, dtype=torch.float64)
    th_bad = PROBLEM.flatten(Pm)
    with torch.no_grad():
        res = solve_mpc(th_bad.expand(4, -1), random_states(4, seed=16), None, PROBLEM)
    assert (res.status == SolveStatus.FAILED).all()


BAD_INPUTS = [
    ("state width 3", lambda m: m(torch.zeros(2, 3, dtype=torch.float64)), ValueError, "state"),
    ("state 1-D", lambda m: m(torch.zeros(2, dtype=torch.float64)), ValueError, "state"),
    ("state NaN", lambda m: m(torch.tensor([[float("nan"), 0.0]])), ValueError, "NaN"),
    ("state inf", lambda m: m(torch.tensor([[float("inf"), 0.0]])), ValueError, "NaN or inf"),
    ("state int dtype", lambda m: m(torch.zeros(2, 2, dtype=torch.int64)), TypeError, "floating"),
    ("action outside bounds", lambda m: m(torch.zeros(2, 2), torch.full((2, 1), 1.5)), ValueError,
     "hard input bounds"),
    ("action NaN", lambda m: m(torch.zeros(1, 2), torch.tensor([[float("nan")]])), ValueError, "action"),
    ("action width 2", lambda m: m(torch.zeros(2, 2), torch.zeros(2, 2)), ValueError, "action"),
    ("batch mismatch", lambda m: m(torch.zeros(3, 2), torch.zeros(2, 1)), ValueError, "batch size"),
    ("empty batch", lambda m: m(torch.zeros(0, 2)), ValueError, "B >= 1"),
    ("theta wrong length", lambda m: m(torch.zeros(2, 2), theta=torch.zeros(5)), ValueError, "theta"),
    ("theta NaN", lambda m: m(torch.zeros(2, 2), theta=torch.full((P,), float("nan"))), ValueError, "theta"),
    ("unknown backend", lambda m: ParametricMPC(backend="cplex"), ValueError, "valid backends"),
    ("unknown backend setting", lambda m: ParametricMPC(backend={"name": "ipm", "max_iters": 3}), ValueError,
     "max_iters"),
    ("bad backend setting", lambda m: IPMBackend(max_iter=0), ValueError, "max_iter"),
    ("unknown scenario", lambda m: ParametricMPC("awful"), ValueError, "valid scenarios"),
    ("unknown parameter", lambda m: ParametricMPC(PROBLEM, C=[1.0]), ValueError, "unknown parameter"),
    ("parameter shape", lambda m: ParametricMPC(PROBLEM, A=[[1.0, 0.0, 0.0]]), ValueError, "A must have shape"),
    ("native without qpth", lambda m: ParametricMPC(differentiate="native"), ValueError, "qpth"),
    ("horizon 0", lambda m: dataclasses.replace(PROBLEM, horizon=0), ValueError, "horizon"),
    ("gamma > 1", lambda m: dataclasses.replace(PROBLEM, gamma=1.5), ValueError, "gamma"),
    ("ridge 0", lambda m: dataclasses.replace(PROBLEM, slack_ridge=0.0), ValueError, "slack_ridge"),
    ("predict width", lambda m: m.predict(torch.zeros(2, 3), torch.zeros(2, 1)), ValueError, "x must have shape"),
]


@pytest.mark.parametrize("name,call,exc,msg", BAD_INPUTS, ids=[b[0] for b in BAD_INPUTS])
def test_bad_inputs_raise_clear_errors(mpc, name, call, exc, msg):
    before = mpc.theta().detach().clone()
    with pytest.raises(exc) as info:
        call(mpc)
    assert msg in str(info.value)
    assert torch.equal(mpc.theta().detach(), before)   # nothing lost


def test_modules_do_not_share_the_scenario_arrays():
    a = ParametricMPC()
    with torch.no_grad():
        a.A.add_(1.0)
    init = paper.initial_model("nominal")
    init["A"] += 1.0                                 # initial_model hands out copies
    b = ParametricMPC()
    assert torch.equal(b.A.detach(), torch.tensor([[1.0, 0.25], [0.0, 1.0]], dtype=torch.float64))
    np.testing.assert_array_equal(paper.SCENARIOS["nominal"]["A"], [[1.0, 0.25], [0.0, 1.0]])
    assert torch.equal(scenario_theta("nominal"), b.theta().detach())


@pytest.mark.parametrize("with_action", [False, True])
def test_backends_agree_on_values_and_jacobians(with_action):
    n = 48
    th = perturbed_theta(40)
    s = random_states(n, seed=40)
    a = random_actions(n, seed=40) if with_action else None
    out = {}
    for backend in BACKENDS:            # every registered backend
        v, J, res = ParametricMPC(backend=backend).jacobian(s, a, theta=th)
        assert (res.status == SolveStatus.OK).all(), backend
        out[backend] = (v, J)
    for b in BACKENDS:
        ref_v, ref_J = out["active"]
        assert ((out[b][0] - ref_v).abs() / (1 + ref_v.abs())).max() < 1e-8, b
        assert ((out[b][1] - ref_J).abs().max(1).values / (1 + ref_J.abs().max(1).values)).max() < 1e-8, b
