"""The MPC modules inside other torch code: ``torch.inference_mode()``, ``torch.no_grad()``, plain calls.

Every public forward of both kinds (``ParametricMPC`` on the paper's problem, the pendulum's
``NonlinearMPC``) gives under ``torch.inference_mode()`` exactly the values it gives under
``torch.no_grad()``, on a batch of 1 (the small host path) and of 40 (the torch path); a plain call
(autograd on, so the linear layer polishes its solution) agrees to 1e-12 absolute plus 1e-13 relative
(the polish is torch's solve on the set the compiled loop found: values of 100 round to 1e-14 of
them). Where a result needs
autograd inside (the SQP's J_Q, the linear ``method="autograd"``), it is computed on normal clones,
never silently zero; and a first call under inference mode leaves the module trainable (the
problem's cached field tensors stay normal tensors).
"""
import copy
import dataclasses

import numpy as np
import pytest
import torch

from torch_rlmpc import LinearMPCProblem, ParametricMPC
from torch_rlmpc.cases import pendulum

FIELDS = ("value", "action", "states", "inputs", "slacks", "status", "residual", "iterations", "costates", "duals")


def _tensors(out):
    """The tensors of a call's output, by position (results by their public fields)."""
    if isinstance(out, torch.Tensor):
        return [out]
    if isinstance(out, (tuple, list)):
        return [t for o in out for t in _tensors(o)]
    if dataclasses.is_dataclass(out):
        return [getattr(out, f) for f in FIELDS if isinstance(getattr(out, f, None), torch.Tensor)]
    return []


def _run(mode, call):
    ctx = {"plain": torch.enable_grad, "no_grad": torch.no_grad, "inference": torch.inference_mode}[mode]
    with ctx():
        return [t.detach() for t in _tensors(call())]


def _close(got, ref, atol):
    assert len(got) == len(ref)
    for g, r in zip(got, ref):
        assert g.shape == r.shape and g.dtype == r.dtype
        assert torch.equal(g.isnan(), r.isnan())
        if atol == 0.0:
            assert torch.equal(g.nan_to_num(0.0), r.nan_to_num(0.0))
        else:
            torch.testing.assert_close(g.nan_to_num(0.0), r.nan_to_num(0.0), rtol=0.1 * atol, atol=atol)


def _linear():
    return ParametricMPC()


def _nonlinear():
    return ParametricMPC(pendulum.PROBLEM, model=pendulum.initial_model("nominal"))


def _calls(kind, mpc, s, a):
    """name -> zero-argument call: every public forward of the module."""
    B = s.shape[0]
    th = mpc.theta().detach()
    calls = {
        "forward V": lambda: mpc(s),
        "forward Q": lambda: mpc(s, a),
        "value": lambda: mpc.value(s),
        "q_value": lambda: mpc.q_value(s, a),
        "policy": lambda: mpc.policy(s),
        "predict": lambda: mpc.predict(s, a),
        "predict theta": lambda: mpc.predict(s, a, theta=th),
        "forward theta (B, p)": lambda: mpc(s, theta=th.expand(B, -1)),
        "jacobian V": lambda: mpc.jacobian(s),
        "jacobian Q": lambda: mpc.jacobian(s, a),
    }
    if kind == "linear":
        calls["jacobian autograd V"] = lambda: mpc.jacobian(s, method="autograd")
        calls["jacobian autograd Q"] = lambda: mpc.jacobian(s, a, method="autograd")
        calls["forward float32"] = lambda: mpc(s.float(), a.float())
        calls["jacobian float32"] = lambda: mpc.jacobian(s.float(), theta=th.float())
    else:
        calls["model_jacobian"] = lambda: mpc.model_jacobian(s, a)
        calls["model_jacobian theta"] = lambda: mpc.model_jacobian(s, a, theta=th)
    return calls


def _data(B):
    g = torch.Generator().manual_seed(B)
    s = torch.rand(B, 2, generator=g, dtype=torch.float64) * torch.tensor([0.8, 1.0], dtype=torch.float64)
    a = torch.rand(B, 1, generator=g, dtype=torch.float64) - 0.5
    return s, a


@pytest.mark.parametrize("B", [1, 40])
@pytest.mark.parametrize("kind", ["linear", "nonlinear"])
def test_every_forward_under_inference_mode_equals_no_grad(kind, B):
    mpc = _linear() if kind == "linear" else _nonlinear()
    s, a = _data(B)
    for name, call in _calls(kind, mpc, s, a).items():
        ref = _run("no_grad", call)
        for mode, atol in (("inference", 0.0), ("plain", 1e-12)):
            try:
                _close(_run(mode, call), ref, atol)
            except (RuntimeError, AssertionError) as e:     # name the call and the mode in the failure
                raise AssertionError(f"{kind} {name} (B={B}) under {mode} differs from no_grad: {e}") from e


@pytest.mark.parametrize("kind", ["linear", "nonlinear"])
def test_jacobian_under_inference_mode_is_not_zero(kind):
    """The autograd-based Jacobians are real derivatives under inference mode (main returned zeros
    for the linear ``method="autograd"`` and raised for the SQP's J_Q)."""
    mpc = _linear() if kind == "linear" else _nonlinear()
    s, a = _data(5)
    method = {"method": "autograd"} if kind == "linear" else {}
    with torch.inference_mode():
        _, J, res = mpc.jacobian(s, a, **method)
    ok = res.status == 0
    assert bool(ok.any())
    assert bool((J[ok].abs().sum(-1) > 0).all())


def test_inference_tensors_outside_inference_mode():
    """States made under inference mode, used outside it (J_Q needs autograd on them internally)."""
    mpc = _nonlinear()
    s, a = _data(3)
    with torch.inference_mode():
        si, ai = s.clone(), a.clone()
    _close(_run("plain", lambda: mpc.jacobian(si, ai)), _run("plain", lambda: mpc.jacobian(s, a)), 0.0)


def _fresh_linear():
    """A problem of its own (not the shared preset), so that its field cache starts empty."""
    pb = LinearMPCProblem(nx=2, nu=1, horizon=5, gamma=0.95, state_cost=np.eye(2), input_cost=[[0.1]],
                          x_lower=[0.0, -np.inf], x_upper=[np.inf, np.inf], slack_weight=[100.0, 0.0],
                          u_lower=[-1.0], u_upper=[1.0])
    return ParametricMPC(pb, A=[[1.0, 0.1], [0.0, 1.0]], B=[[0.0], [0.1]])


@pytest.mark.parametrize("B", [1, 40])
def test_first_call_under_inference_mode_leaves_the_module_trainable(B):
    mpc = _fresh_linear()
    s, a = _data(B)
    with torch.inference_mode():
        mpc(s), mpc(s, a), mpc.jacobian(s, a)
    cached = [v for v in mpc.problem._cache.values() if isinstance(v, torch.Tensor)]
    assert cached and not any(v.is_inference() for v in cached)
    s = s.clone().requires_grad_(True)
    mpc(s).value.sum().backward()
    assert s.grad is not None and mpc.A.grad is not None
    assert bool(torch.isfinite(s.grad).all())


@pytest.mark.parametrize("kind", ["linear", "nonlinear"])
def test_copies_and_state_dicts_under_inference_mode(kind):
    """A deep copy and a state dict taken and loaded under inference mode give the same values,
    and the loaded module still trains (it is built outside: parameters made under inference mode
    are inference tensors, which torch does not train through views)."""
    make = _linear if kind == "linear" else _nonlinear
    mpc, loaded = make(), make()
    with torch.no_grad():
        mpc.set_theta(mpc.theta() * 1.01)
    s, a = _data(4)
    ref = _run("no_grad", lambda: mpc(s, a))
    with torch.inference_mode():
        twin = copy.deepcopy(mpc)
        loaded.load_state_dict(mpc.state_dict())
    for m in (twin, loaded):
        _close(_run("inference", lambda: m(s, a)), ref, 0.0)
    value = loaded(s, a).value
    value.sum().backward()
    assert any(p.grad is not None for p in loaded.parameters())
