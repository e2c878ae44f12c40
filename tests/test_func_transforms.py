"""Both MPC kinds inside ``torch.func``: ``grad``, ``jacrev``, ``vjp``, ``functional_call`` and ``vmap``.

- Under the grad-type transforms V(s), Q(s, a), pi(s) (and ``jacobian``) run at batch 1, 3 (the
  small-batch numpy sizes) and 40 (the batched torch path): the solve's numpy and C parts (DAQP's
  active sets of the stragglers, the small path) read the values of functorch's tracking tensors,
  which have no storage (on main: "Cannot access data pointer of Tensor that doesn't have storage";
  the nonlinear ``jacobian``: "You are attempting to call Tensor.requires_grad_() ... inside"). The
  values equal the ordinary call's with autograd on, the gradients ordinary autograd's (to 1e-10).
- Under ``vmap`` the solves of both kinds raise one clear error naming the call (the nonlinear one
  raised torch's "data-dependent control flow"); ``predict`` of both kinds is vmap-able.
"""
import numpy as np
import pytest
import torch
from torch import nn
from torch.func import functional_call, grad, jacrev, vjp, vmap

from torch_rlmpc import LinearMPCProblem, ParametricMPC
from torch_rlmpc.qp import reduced
from torch_rlmpc.mpc import VMAP_MESSAGE

BATCHES = (1, 3, 40)          # 1 and 3: the small-batch path's sizes (<= 32) untransformed; 40: the torch path
TOL = dict(rtol=0, atol=1e-10)
DT = 0.1


class Pendulum(nn.Module):
    """``phi+ = phi + dt w``, ``w+ = w + dt (-a sin phi - c w + k u)`` (tests/test_sqp.py's model)."""

    def __init__(self):
        super().__init__()
        self.p = nn.Parameter(torch.tensor([5.0, 0.5, 2.0], dtype=torch.float64))

    def forward(self, x, u):
        a, c, k = self.p[0], self.p[1], self.p[2]
        phi, w = x[:, 0], x[:, 1]
        return torch.stack([phi + DT * w, w + DT * (-a * torch.sin(phi) - c * w + k * u[:, 0])], -1)


def pendulum_problem():
    return LinearMPCProblem(nx=2, nu=1, horizon=10, gamma=0.95, state_cost=np.diag([1.0, 0.1]), input_cost=[[0.1]],
                            x_lower=[-0.8, -3.0], x_upper=[0.5, 3.0], slack_weight=[100.0, 100.0],
                            u_lower=[-2.0], u_upper=[2.0])


def make(kind):
    if kind == "linear":
        return ParametricMPC("nominal", x_lb=[0.01, 0.0], x_ub=[0.0, -0.02], f=[0.1, -0.2, 0.05])
    return ParametricMPC(pendulum_problem(), model=Pendulum(), V0=[0.3], f=[0.1, 0.0, 0.05],
                         S=[[2.0, 0.1], [0.1, 0.5]], x_lb=[0.0, 0.1], x_ub=[0.02, 0.0])


def states(kind, n):
    g = torch.Generator().manual_seed(n)
    if kind == "linear":          # the paper's box, bounds active on part of it
        return (torch.rand(n, 2, generator=g, dtype=torch.float64) - 0.5) * 2
    return (torch.rand(n, 2, generator=g, dtype=torch.float64) * torch.tensor([0.6, 2.0], dtype=torch.float64)
            + torch.tensor([0.0, 0.5], dtype=torch.float64))      # swinging towards the angle bound


def actions(n):
    return torch.linspace(-0.9, 0.9, n, dtype=torch.float64)[:, None]


CALLS = {
    "V": lambda m, s, a: m.value(s),
    "Q": lambda m, s, a: m.q_value(s, a),
    "pi": lambda m, s, a: m.policy(s),
}


def autograd_of(out, inputs, cotangent):
    """Ordinary autograd's vector-Jacobian product; an input the output does not reach gets zeros
    (as torch.func does): the nonlinear pi(s) carries no gradient."""
    if not out.requires_grad:
        return [torch.zeros_like(x) for x in inputs]
    return list(torch.autograd.grad(out, inputs, cotangent, retain_graph=True, allow_unused=True,
                                    materialize_grads=True))


def each_kind_call_and_batch(test):
    """Both MPC kinds x every public call x every batch size."""
    for mark in (pytest.mark.parametrize("kind", ["linear", "nonlinear"]),       # as a decorator stack
                 pytest.mark.parametrize("call", list(CALLS)), pytest.mark.parametrize("n", BATCHES)):
        test = mark(test)
    return test


@each_kind_call_and_batch
def test_grad_jacrev_vjp_in_the_state_equal_autograd(kind, call, n):
    m, f = make(kind), CALLS[call]
    s, a = states(kind, n), actions(n)
    x = s.clone().requires_grad_()
    out = f(m, x, a)
    v = torch.linspace(0.5, 1.5, out.numel(), dtype=torch.float64).reshape(out.shape)
    (g_sum,) = autograd_of(out, [x], torch.ones_like(out))
    (g_v,) = autograd_of(out, [x], v)

    val, fn = vjp(lambda s_: f(m, s_, a), s)
    torch.testing.assert_close(val, out.detach(), rtol=0, atol=0)       # the same solve as autograd's
    torch.testing.assert_close(fn(v)[0], g_v, **TOL)
    torch.testing.assert_close(grad(lambda s_: f(m, s_, a).sum())(s), g_sum, **TOL)
    J = jacrev(lambda s_: f(m, s_, a).reshape(n, -1)[:, 0])(s)          # (n, n, nx): samples independent
    torch.testing.assert_close(J, torch.eye(n, dtype=torch.float64)[:, :, None] * g_sum[:, None, :], **TOL)


@each_kind_call_and_batch
def test_grad_through_functional_call_in_the_parameters_equals_autograd(kind, call, n):
    m, f = make(kind), CALLS[call]
    s, a = states(kind, n), actions(n)
    names = [k for k, _ in m.named_parameters()]
    params = {k: p.detach().clone() for k, p in m.named_parameters()}

    def loss(p):
        out = f(_Bound(m, p), s, a)
        return out.sum(), out

    g, val = grad(loss, has_aux=True)(params)
    out = f(m, s, a)
    expected = autograd_of(out.sum(), [p for _, p in m.named_parameters()], None)
    torch.testing.assert_close(val, out.detach(), rtol=0, atol=0)
    for name, e in zip(names, expected):
        torch.testing.assert_close(g[name], e, **TOL, msg=lambda msg: f"{name}: {msg}")


class _Bound:
    """The module's methods with ``params`` swapped in by ``functional_call``."""

    def __init__(self, module, params):
        self.module, self.params = module, params

    def value(self, s):
        return functional_call(self.module, self.params, (s,)).value

    def q_value(self, s, a):
        return functional_call(self.module, self.params, (s, a)).value

    def policy(self, s):
        return functional_call(self.module, self.params, (s,)).action


@pytest.mark.parametrize("n", BATCHES)
@pytest.mark.parametrize("kind", ["linear", "nonlinear"])
def test_jacobian_under_grad_transforms_is_the_ordinary_one(kind, n):
    """J carries no derivative (as with ordinary autograd): the transforms give J itself and zeros."""
    m = make(kind)
    s, a = states(kind, n), actions(n)
    _, J0, _ = m.jacobian(s, a)
    J, fn = vjp(lambda s_: m.jacobian(s_, a)[1], s)
    torch.testing.assert_close(J, J0, rtol=0, atol=0)
    torch.testing.assert_close(fn(torch.ones_like(J))[0], torch.zeros_like(s), rtol=0, atol=0)
    torch.testing.assert_close(grad(lambda s_: m.jacobian(s_)[0].sum())(s), torch.zeros_like(s), rtol=0, atol=0)


def test_a_problem_first_used_under_grad_caches_ordinary_tensors():
    """Its field tensors and the condition probes are made outside the transform's level (a cached
    wrapper of one level is dead once the transform returns)."""
    reduced.PROBES.clear()
    reduced._PROBES_NP.clear()
    pb = pendulum_problem()
    m = ParametricMPC(pb, A=[[1.0, 0.1], [0.0, 1.0]], B=[[0.0], [0.1]])
    s = states("nonlinear", 3)
    g = grad(lambda s_: m.value(s_).sum())(s)
    x = s.clone().requires_grad_()
    (e,) = torch.autograd.grad(m.value(x).sum(), x)
    torch.testing.assert_close(g, e, **TOL)
    f = torch._C._functorch
    cached = [v for v in pb._cache.values() if isinstance(v, torch.Tensor)] + list(reduced.PROBES.values())
    assert cached and not any(f.is_functorch_wrapped_tensor(t) for t in cached)


# ---- vmap --------------------------------------------------------------------------------------------
def _vmap_calls(kind):
    m = make(kind)
    s, a = states(kind, 3), actions(3)
    th = m.theta().detach().expand(3, -1)
    params = {k: p.detach().expand(3, *p.shape) for k, p in m.named_parameters()}
    return m, {
        "forward": lambda: vmap(lambda x: m(x[None]).value[0])(s),
        "value": lambda: vmap(lambda x: m.value(x[None])[0])(s),
        "q_value": lambda: vmap(lambda x, u: m.q_value(x[None], u[None])[0])(s, a),
        "policy": lambda: vmap(lambda x: m.policy(x[None])[0])(s),
        "jacobian": lambda: vmap(lambda x, u: m.jacobian(x[None], u[None])[1][0])(s, a),
        "value_theta": lambda: vmap(lambda t: m.value(s[:1], theta=t)[0])(th),
        "forward_params": lambda: vmap(lambda p: functional_call(m, p, (s[:1],)).value[0])(params),
        "value_grad": lambda: vmap(grad(lambda x: m.value(x[None])[0]))(s),
    }


TAIL = VMAP_MESSAGE.split(" cannot run under", 1)[1]
"""The refusal's text after the call's name: one message (one helper) for every solve of both kinds."""
NAMED = {"forward": "forward", "value": "value", "q_value": "q_value", "policy": "policy", "jacobian": "jacobian",
         "value_theta": "value", "forward_params": "forward", "value_grad": "value"}


@pytest.mark.parametrize("call", list(NAMED))
@pytest.mark.parametrize("kind", ["linear", "nonlinear"])
def test_a_solve_under_vmap_is_one_clear_error_naming_the_call(kind, call):
    m, calls = _vmap_calls(kind)
    name = f"{type(m).__name__}.{NAMED[call]}"
    with pytest.raises(RuntimeError) as info:
        calls[call]()
    msg = str(info.value)
    assert msg == f"{name} cannot run under{TAIL}", msg                  # one message, one line, for both kinds
    assert "\n" not in msg and "(B, nx) batch" in msg and "theta (B, p)" in msg


@pytest.mark.parametrize("kind", ["linear", "nonlinear"])
def test_predict_is_vmap_able_for_both_kinds(kind):
    m = make(kind)
    s, a = states(kind, 3), actions(3)
    out = vmap(lambda x, u: m.predict(x[None], u[None])[0])(s, a)
    torch.testing.assert_close(out, m.predict(s, a), rtol=0, atol=1e-15)
    thetas = m.theta().detach() + 0.01 * torch.arange(3, dtype=torch.float64)[:, None]
    out = vmap(lambda t: m.predict(s[:1], a[:1], theta=t)[0])(thetas)
    torch.testing.assert_close(out, torch.cat([m.predict(s[:1], a[:1], theta=t) for t in thetas]), rtol=0, atol=1e-15)
    bad = s.clone()
    bad[1, 0] = float("nan")
    with pytest.raises(ValueError, match="x contains NaN or inf"):          # outside vmap: still checked
        m.predict(bad, a)
