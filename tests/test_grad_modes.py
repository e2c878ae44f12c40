"""The MPC modules inside other torch code: a first call under ``torch.inference_mode()`` leaves the
module trainable (the problem's cached field tensors stay normal tensors).
"""
import numpy as np
import pytest
import torch

from torch_rlmpc import LinearMPCProblem, ParametricMPC


def _data(B):
    g = torch.Generator().manual_seed(B)
    s = torch.rand(B, 2, generator=g, dtype=torch.float64) * torch.tensor([0.8, 1.0], dtype=torch.float64)
    a = torch.rand(B, 1, generator=g, dtype=torch.float64) - 0.5
    return s, a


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
