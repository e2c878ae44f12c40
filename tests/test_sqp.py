"""The nonlinear MPC (torch_rlmpc.sqp, NonlinearMPC) against oracles.

- CasADi + IPOPT on the same program written from the maths (experiments/ipopt_oracle.py): values within
  1e-6, first inputs within 1e-5, on random states of a pendulum whose angle bound is active and of a
  linear model given as a module;
- the linear MPC itself for a linear model given as a module: values, actions and J_Q within 1e-9;
- central finite differences of V for J_Q (every entry of theta: costs, bound offsets, the model's);
- the statuses: OK only at a converged point, INACCURATE with SQPReason.MAX_ITER at the limit or
  SQPReason.STALLED on a residual floor above tol; converged samples leave the batch.
"""
import re

import numpy as np
import pytest
import torch
from torch import nn

from torch_rlmpc import LinearModel, LinearMPCProblem, MPCSolveError, NonlinearMPC, ParametricMPC, SolveStatus
from torch_rlmpc.cases import paper
from torch_rlmpc.sqp.status import SQPReason

from .helpers import random_actions, random_states

ca = pytest.importorskip("casadi")
from experiments.ipopt_oracle import solve_ipopt  # noqa: E402  (needs casadi)

DT = 0.1
TRUE = (5.0, 0.5, 2.0)           # the pendulum's (g/l, damping, input gain)


class Pendulum(nn.Module):
    """``phi+ = phi + dt w``, ``w+ = w + dt (-a sin phi - c w + k u)`` with learnable ``p = (a, c, k)``."""

    def __init__(self, p=TRUE):
        super().__init__()
        self.p = nn.Parameter(torch.tensor(p, dtype=torch.float64))

    def forward(self, x, u):
        a, c, k = self.p[0], self.p[1], self.p[2]
        phi, w = x[:, 0], x[:, 1]
        return torch.stack([phi + DT * w, w + DT * (-a * torch.sin(phi) - c * w + k * u[:, 0])], -1)


def pendulum_casadi(p=TRUE):
    a, c, k = p
    return lambda x, u: ca.vertcat(x[0] + DT * x[1], x[1] + DT * (-a * ca.sin(x[0]) - c * x[1] + k * u[0]))


PENDULUM = LinearMPCProblem(nx=2, nu=1, horizon=10, gamma=0.95, state_cost=np.diag([1.0, 0.1]), input_cost=[[0.1]],
                            x_lower=[-0.8, -3.0], x_upper=[0.5, 3.0], slack_weight=[100.0, 100.0],
                            u_lower=[-2.0], u_upper=[2.0])
"""Swinging towards the angle bound phi <= 0.5 from the states below: it is active on most of them."""

COST = dict(V0=[0.3], f=[0.1, 0.0, 0.05], S=[[2.0, 0.1], [0.1, 0.5]], x_lb=[0.0, 0.1], x_ub=[0.02, 0.0])


def pendulum_states(n, seed):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(n, 2, generator=g, dtype=torch.float64) * torch.tensor([0.6, 2.0], dtype=torch.float64)
            + torch.tensor([0.0, 0.5], dtype=torch.float64))


def pendulum_mpc(**kw):
    return ParametricMPC(PENDULUM, model=Pendulum(), **COST, **kw)


def linear_pair():
    """The paper's nominal linear MPC and the same MPC with its model given as a module."""
    lin = ParametricMPC("nominal", x_lb=[0.01, 0.0], x_ub=[0.0, -0.02], f=[0.1, -0.2, 0.05])
    P = paper.PROBLEM.unflatten(lin.theta().detach())
    nl = ParametricMPC(paper.PROBLEM, model=LinearModel(P["A"], P["B"], P["b"]),
                       **{k: P[k] for k in ("V0", "f", "S", "x_lb", "x_ub")})
    return lin, nl


def _numpy_cost(mpc):
    return {k: getattr(mpc, k).detach().numpy() for k in ("V0", "f", "S", "x_lb", "x_ub")}


# ---- the linear model given as a module -----------------------------------------------------------
def test_dispatch_and_theta_layout():
    lin, nl = linear_pair()
    assert isinstance(nl, NonlinearMPC) and type(lin) is ParametricMPC
    assert torch.equal(nl.theta(), lin.theta())          # the model's parameters in the place of A, B, b
    assert nl.layout.labels() == [re.sub(r"^([ABb])\[", r"model.\1[", lab) for lab in paper.PROBLEM.param_labels()]


def test_linear_model_equals_the_linear_mpc():
    lin, nl = linear_pair()
    s, a = random_states(16, 3), random_actions(16, 3)
    rv, rn = lin(s), nl(s)
    assert bool(rn.ok.all())
    assert (rn.value - rv.value).abs().max() <= 1e-9
    assert (rn.inputs - rv.inputs).abs().max() <= 1e-9
    assert (rn.states - rv.states).abs().max() <= 1e-9
    assert int(rn.iterations.max()) == 2                    # one QP, one more to confirm it
    for action in (None, a):
        v1, J1, _ = lin.jacobian(s, action)
        v2, J2, r2 = nl.jacobian(s, action)
        assert bool(r2.ok.all())
        assert (v1 - v2).abs().max() <= 1e-9 and (J1 - J2).abs().max() <= 1e-9


def test_default_terminal_cost_is_the_linear_mpcs():
    P = paper.PROBLEM.unflatten(ParametricMPC("nominal").theta().detach())
    nl = ParametricMPC(paper.PROBLEM, model=LinearModel(P["A"], P["B"], P["b"]))
    assert (nl.S.detach() - P["S"]).abs().max() <= 1e-12


def test_linear_model_against_ipopt():
    lin, nl = linear_pair()
    A, B, b = (t.detach().numpy() for t in (nl.model.A, nl.model.B, nl.model.b))
    s = random_states(4, 5)
    with torch.no_grad():
        res = nl(s)
    for i in range(4):
        v, U, _ = solve_ipopt(paper.PROBLEM.to_dict(), _numpy_cost(nl), lambda x, u: ca.mtimes(A, x) + ca.mtimes(B, u) + b,
                              s[i].numpy())
        assert abs(v - float(res.value[i].detach())) <= 1e-6
        assert np.abs(U[0] - res.action[i].numpy()).max() <= 1e-5


# ---- the pendulum ------------------------------------------------------------------------------
def test_pendulum_against_ipopt_with_an_active_state_bound():
    mpc = pendulum_mpc()
    s = pendulum_states(6, 0)
    res = mpc(s)
    assert bool(res.ok.all()) and int(res.iterations.max()) <= 12
    active = 0
    for i in range(6):
        v, U, X = solve_ipopt(PENDULUM.to_dict(), _numpy_cost(mpc), pendulum_casadi(), s[i].numpy())
        assert abs(v - float(res.value[i].detach())) <= 1e-6
        assert np.abs(U[0] - res.action[i].numpy()).max() <= 1e-5
        assert np.abs(X - res.states[i].numpy()).max() <= 1e-5
        active += bool(X[:, 0].max() > 0.5 + 0.02 - 1e-9)     # the angle bound (with its offset x_ub) binds
    assert active >= 3


def test_pendulum_q_value_against_ipopt():
    mpc = pendulum_mpc()
    s = pendulum_states(4, 1)
    a = torch.tensor([[-2.0], [-0.5], [0.7], [2.0]], dtype=torch.float64)
    res = mpc(s, a)
    assert bool(res.ok.all())
    for i in range(4):
        v, U, _ = solve_ipopt(PENDULUM.to_dict(), _numpy_cost(mpc), pendulum_casadi(), s[i].numpy(), a[i].numpy())
        assert abs(v - float(res.value[i].detach())) <= 1e-6
        assert np.abs(U[1] - res.inputs[i, 1].numpy()).max() <= 1e-5


def test_pendulum_jq_against_central_differences():
    mpc = pendulum_mpc(tol=1e-12)
    s = pendulum_states(3, 2)
    v, J, res = mpc.jacobian(s)
    assert bool(res.ok.all())
    th = mpc.theta().detach()
    h = 1e-5
    fd = torch.zeros_like(J)
    with torch.no_grad():
        for j in range(th.shape[0]):
            e = torch.zeros_like(th)
            e[j] = h
            fd[:, j] = (mpc.value(s, theta=th + e) - mpc.value(s, theta=th - e)) / (2 * h)
    err = (J - fd).abs() / (1.0 + J.abs())
    assert float(err.max()) <= 1e-5, (err.max(), mpc.layout.labels()[int(err.max(0).values.argmax())])
    assert J[:, mpc.layout.model_slice].abs().max() > 1e-3          # the model's parameters matter


def test_backward_reaches_the_model_and_the_cost():
    mpc = pendulum_mpc()
    s = pendulum_states(3, 4).requires_grad_(True)
    res = mpc(s)
    res.value.sum().backward()
    _, J, _ = mpc.jacobian(s.detach())
    grad = torch.cat([mpc.V0.grad, mpc.f.grad, mpc.S.grad.reshape(-1), mpc.model.p.grad, mpc.x_lb.grad, mpc.x_ub.grad])
    assert (grad - J.sum(0)).abs().max() <= 1e-9
    assert (s.grad - res.costates[:, 0]).abs().max() <= 1e-12            # dV/ds = nu_0
    hs = 1e-6
    e = torch.tensor([[hs, 0.0]], dtype=torch.float64)
    with torch.no_grad():
        fd = (mpc.value(s.detach() + e) - mpc.value(s.detach() - e)) / (2 * hs)
    assert (fd - s.grad[:, 0]).abs().max() <= 1e-5


# ---- statuses, warm start, the model's own functions ------------------------------------------------
def test_not_converged_is_flagged_and_raised():
    mpc = pendulum_mpc(max_iter=2)
    res = mpc(pendulum_states(3, 0))
    assert bool((res.status == int(SolveStatus.INACCURATE)).all())
    assert bool((res.reason == int(SQPReason.MAX_ITER)).all())
    assert "did not converge" in res.failures()
    with pytest.raises(MPCSolveError, match="did not converge"):
        pendulum_mpc(max_iter=2, on_failure="raise")(pendulum_states(3, 0))


def test_a_residual_floor_above_tol_stops_as_stalled():
    mpc = pendulum_mpc(tol=1e-17, max_iter=50)          # below any float64 residual: never OK
    res = mpc(pendulum_states(3, 0))
    assert bool((res.status == int(SolveStatus.INACCURATE)).all())
    assert bool((res.reason == int(SQPReason.STALLED)).all()) and int(res.iterations.max()) < 50
    assert "stalled" in res.failures()


def test_each_sample_leaves_the_batch_when_it_converges():
    """Compact indexing: a batch gives each sample's own solve (values, inputs, iterations, duals),
    and no sample's QP is solved after it converged (QP solves = its SQP iterations)."""
    import torch_rlmpc.sqp.loop as loop
    mpc = pendulum_mpc()
    s = torch.cat([pendulum_states(5, 3), torch.zeros(1, 2, dtype=torch.float64)])
    solved = []
    real, real_host = loop.solve_subproblem, loop.solve_linearised

    def counting(layout, qp, *args):
        solved.append(qp.n)
        return real(layout, qp, *args)

    def counting_host(layout, A, *args):       # (a small batch's QPs are built on the host: counted there)
        solved.append(A.shape[0])
        got = real_host(layout, A, *args)
        if got is not None:
            return got
        solved.pop()                           # (declined: the torch build's solve counts it)
        return None
    loop.solve_subproblem, loop.solve_linearised = counting, counting_host
    try:
        batch = mpc(s)
        alone = [mpc(s[i:i + 1]) for i in range(s.shape[0])]
    finally:
        loop.solve_subproblem, loop.solve_linearised = real, real_host
    its = batch.iterations
    assert bool(batch.ok.all()) and int(its.min()) < int(its.max())
    assert sum(solved[:int(its.max())]) == int(its.sum())
    for i, one in enumerate(alone):
        assert abs(int(one.iterations[0]) - int(its[i])) <= 1       # the last one at tol can round either way
        assert abs(float(one.value[0].detach() - batch.value[i].detach())) <= 1e-12
        np.testing.assert_allclose(one.inputs[0].numpy(), batch.inputs[i].numpy(), atol=1e-10)
        np.testing.assert_allclose(one.costates[0].numpy(), batch.costates[i].numpy(), atol=1e-9)
    np.testing.assert_array_equal(batch.active.numpy(), torch.cat([o.active for o in alone]).numpy())


def test_warm_start_from_the_shifted_solution():
    mpc = pendulum_mpc()
    s = pendulum_states(4, 6)
    first = mpc(s)
    cold = mpc(first.states[:, 1])
    warm = mpc(first.states[:, 1], inputs=first.shifted())
    assert bool(warm.ok.all()) and (warm.value - cold.value).abs().max() <= 1e-9
    assert int(warm.iterations.sum()) < int(cold.iterations.sum())


def test_predict_and_model_jacobian():
    mpc = pendulum_mpc()
    x, u = pendulum_states(5, 7), random_actions(5, 7)
    assert torch.equal(mpc.predict(x, u), mpc.model(x, u))
    th = mpc.theta().detach()
    assert (mpc.predict(x, u, theta=th) - mpc.model(x, u)).abs().max() <= 1e-15
    f, J = mpc.model_jacobian(x, u)
    sl = mpc.layout.model_slice
    assert J[:, :, :sl.start].abs().max() == 0 and J[:, :, sl.stop:].abs().max() == 0
    phi, w = x[:, 0], x[:, 1]
    expect = torch.stack([-DT * torch.sin(phi), -DT * w, DT * u[:, 0]], -1)     # d w+ / d(a, c, k)
    assert (J[:, 1, sl] - expect).abs().max() <= 1e-15 and J[:, 0, sl].abs().max() == 0


def test_set_theta_round_trip():
    mpc = pendulum_mpc()
    th = mpc.theta().detach().clone()
    th[mpc.layout.model_slice] = torch.tensor([4.0, 0.4, 1.5], dtype=torch.float64)
    mpc.set_theta(th)
    assert torch.equal(mpc.model.p.detach(), torch.tensor([4.0, 0.4, 1.5], dtype=torch.float64))
    assert (mpc.theta().detach() - th).abs().max() <= 1e-12


class Exploding(Pendulum):
    """The pendulum, NaN wherever the angle exceeds 5 (a model that breaks down off its range)."""

    def forward(self, x, u):
        y = super().forward(x, u)
        return torch.where(x[:, :1] > 5.0, torch.full_like(y, float("nan")), y)


def test_a_model_returning_nan_fails_its_sample_only():
    mpc = ParametricMPC(PENDULUM, model=Exploding(), **COST)
    s = pendulum_states(3, 0)
    s[1, 0] = 6.0
    res = mpc(s.requires_grad_(True))
    assert res.status.tolist() == [0, int(SolveStatus.FAILED), 0]
    assert int(res.reason[1]) == int(SQPReason.MODEL_NOT_FINITE)
    assert bool(torch.isnan(res.value[1])) and bool(torch.isfinite(res.value[[0, 2]]).all())
    res.value[[0, 2]].sum().backward()
    assert bool(torch.isfinite(s.grad).all()) and bool((s.grad[1] == 0).all())
    _, J, _ = mpc.jacobian(s.detach())
    assert bool(torch.isnan(J[1]).all()) and bool(torch.isfinite(J[[0, 2]]).all())


def test_the_subproblems_take_any_registered_backend():
    s = pendulum_states(3, 8)
    with torch.no_grad():
        ref = pendulum_mpc()(s)
        ipm = pendulum_mpc(backend="ipm")(s)
    assert bool(ipm.ok.all())
    assert (ipm.value - ref.value).abs().max() <= 1e-8 and (ipm.inputs - ref.inputs).abs().max() <= 1e-6


def test_the_docs_example_runs():
    """docs/nonlinear.md's example, as written."""
    import os
    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "docs", "nonlinear.md")
    code = re.findall(r"```python\n(.*?)```", open(path, encoding="utf-8").read(), re.S)[0]
    ns = {}
    exec(compile(code, "docs/nonlinear.md", "exec"), ns)
    assert bool(ns["res"].ok.all()) and ns["J"].shape == (1, 15)


def test_the_module_is_called_as_it_is_only_for_its_own_parameters(monkeypatch):
    """ModelFunction skips functional_call where the flat parameters are the module's own, bit for bit:
    the same floats as functional_call (values, Jacobians, simulations); not for other values, a
    derivative asked of them, recording autograd, or a submodule replaced since."""
    from torch_rlmpc.sqp.models import ModelFunction
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Linear(8, 2)).double()
    model = type("Net", (nn.Module,), {"forward": lambda self, x, u: self.net(torch.cat([x, u], -1))})()
    model.net = net
    fn = ModelFunction(model, 2, 1)
    flat = fn.flat().detach().clone()
    x, u = torch.randn(2, 4, 2, dtype=torch.float64), torch.randn(2, 4, 1, dtype=torch.float64)
    params = flat.unsqueeze(0).expand(2, -1)
    with torch.no_grad():
        assert fn._own(flat) and not fn._own(flat + 1e-12)
        assert not fn._own(flat.clone().requires_grad_(True))
        direct = (fn(params, x, u), *fn.jacobians(params, x, u), fn.simulate(params, x[:, 0], u))
        monkeypatch.setattr(ModelFunction, "_own", lambda self, flat, graph=False: False)
        called = (fn(params, x, u), *fn.jacobians(params, x, u), fn.simulate(params, x[:, 0], u))
        monkeypatch.undo()
    assert all(torch.equal(a, b) for a, b in zip(direct, called))
    assert not fn._own(flat) and fn._own(flat, graph=True)          # autograd on: only for a caller's own inputs
    with torch.no_grad():
        net[0] = nn.Linear(3, 8).double()
        assert not fn._own(flat) and fn._own(fn.flat().detach())



def test_a_small_batch_built_on_the_host_equals_the_torch_build():
    """A solve whose batch is small from its start runs its loop on numpy arrays and builds and checks
    its QPs there (host.solve_linearised); the torch loop of the same solve (the host route turned off)
    gives the same statuses and iterations, and values, inputs, duals and costates to rounding; so does
    the numpy loop on QPs built in torch (every host build declined)."""
    import torch_rlmpc.sqp.loop as loop
    mpc = pendulum_mpc()
    s = pendulum_states(6, 5)
    a = torch.linspace(-0.8, 0.8, 6, dtype=torch.float64)[:, None]
    calls = []
    real_host = loop.solve_linearised

    def counting_host(*args):
        calls.append(1)
        return real_host(*args)
    loop.solve_linearised = counting_host
    try:
        host = [mpc(s), mpc(s[2:3]), mpc(s, a), mpc(s[4:5], a[4:5])]
    finally:
        loop.solve_linearised = real_host
    assert len(calls) >= 4
    real = loop.host_solve
    loop.host_solve = lambda *args: False
    try:
        torch_built = [mpc(s), mpc(s[2:3]), mpc(s, a), mpc(s[4:5], a[4:5])]
    finally:
        loop.host_solve = real
    loop.solve_linearised = lambda *args: None          # every host build declined: built in torch, read back
    try:
        declined = [mpc(s), mpc(s[2:3]), mpc(s, a), mpc(s[4:5], a[4:5])]
    finally:
        loop.solve_linearised = real_host
    for d, t in zip(declined, torch_built):                 # the numpy loop on torch-built QPs
        assert torch.equal(d.status, t.status) and torch.equal(d.iterations, t.iterations)
        np.testing.assert_allclose(d.value.detach().numpy(), t.value.detach().numpy(), rtol=0, atol=1e-10)
        np.testing.assert_allclose(d.inputs.numpy(), t.inputs.numpy(), rtol=0, atol=1e-9)
    for h, t in zip(host, torch_built):
        assert bool(h.ok.all()) and torch.equal(h.status, t.status)
        assert (h.iterations - t.iterations).abs().max() <= 1          # the last one at tol can round either way
        np.testing.assert_allclose(h.value.detach().numpy(), t.value.detach().numpy(), rtol=0, atol=1e-10)
        np.testing.assert_allclose(h.inputs.numpy(), t.inputs.numpy(), rtol=0, atol=1e-9)
        np.testing.assert_allclose(h.duals.numpy(), t.duals.numpy(), rtol=0, atol=1e-9)
        np.testing.assert_allclose(h.costates.numpy(), t.costates.numpy(), rtol=0, atol=1e-9)
