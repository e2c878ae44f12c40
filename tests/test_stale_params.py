"""Every change of a parameter's values is seen by the next solve, whatever the torch idiom.

Each case evaluates a module (so that anything cached is warm), changes its parameters one way, and
compares V(s), pi(s), Q(s, a), J_Q and the prediction with a module built afresh (on a fresh copy
of the problem, so that it shares no cache) from the parameters the edited module now holds. The
edit must also change V: a case in which nothing moved could not tell a stale solve from a fresh one.
"""
from __future__ import annotations

import copy

import pytest
import torch

from torch_rlmpc import LinearMPCProblem, ParametricMPC, PARAM_NAMES

TOL = 1e-12
STATES = torch.tensor([[0.2, 0.1], [-0.3, 0.4], [0.5, -0.2]], dtype=torch.float64)
ACTIONS = torch.tensor([[0.3], [-0.5], [0.0]], dtype=torch.float64)
LARGE = torch.linspace(-0.4, 0.4, 2 * 64).reshape(64, 2).to(torch.float64)   # a batch for the torch path


def fresh_like(mpc: ParametricMPC) -> ParametricMPC:
    problem = LinearMPCProblem.from_dict(mpc.problem.to_dict())
    params = {name: getattr(mpc, name).detach().clone() for name in PARAM_NAMES}
    return ParametricMPC(problem, backend=mpc.backend, dtype=mpc.dtype, **params)


def outputs(mpc: ParametricMPC):
    """Everything a user reads off the module, at batch 1, a small batch and a large batch."""
    with torch.no_grad():
        s, a = STATES.to(mpc.dtype), ACTIONS.to(mpc.dtype)
        out = {"V1": mpc(s[:1]).value, "pi1": mpc.policy(s[:1]), "V": mpc(s).value, "pi": mpc.policy(s),
               "Q": mpc.q_value(s, a), "Q1": mpc.q_value(s[:1], a[:1]), "Vbig": mpc(LARGE.to(mpc.dtype)).value,
               "pred": mpc.predict(s, a)}
    out["JQ"] = mpc.jacobian(s, a)[1]
    out["JV1"] = mpc.jacobian(s[:1])[1]
    res = mpc(s[:1])                        # grad mode, parameters requiring grad: the autograd path
    out["Vgrad"] = res.value.detach()
    return out


def assert_like_fresh(mpc: ParametricMPC, before=None):
    got, want = outputs(mpc), outputs(fresh_like(mpc))
    for key in want:
        torch.testing.assert_close(got[key], want[key], rtol=0.0, atol=TOL, msg=f"{key} is stale")
    if before is not None:
        assert (got["V"] - before["V"]).abs().max() > 1e-6, "the edit did not change V: the case cannot tell"


def _edit_data_index(m):
    m.A.data[0, 0] += 0.05


def _edit_data_copy(m):
    m.A.data.copy_(m.A.detach() * 1.02)


def _edit_data_add(m):
    m.f.data.add_(0.1)


def _edit_data_mul(m):
    m.S.data.mul_(1.5)


def _edit_data_fill(m):
    m.b.data.fill_(0.02)


def _edit_data_assign(m):
    m.B.data = m.B.detach() + 0.01


def _edit_no_grad(m):
    with torch.no_grad():
        m.A[1, 1] -= 0.03
        m.V0 += 0.2


def _edit_optimiser(m):
    opt = torch.optim.SGD(m.parameters(), lr=0.002)
    opt.zero_grad()
    m(STATES).value.sum().backward()
    opt.step()


def _edit_load_state_dict(m):
    other = ParametricMPC("poor")
    m.load_state_dict(other.state_dict())


def _edit_set_theta(m):
    th = m.theta().detach().clone()
    th[m.problem.param_slices["A"]] *= 0.98
    m.set_theta(th)


def _edit_vector_to_parameters(m):
    vec = torch.nn.utils.parameters_to_vector(m.parameters()).detach().clone()
    vec[0] += 0.3
    vec[m.problem.param_slices["A"].start] += 0.04
    torch.nn.utils.vector_to_parameters(vec, m.parameters())


IDIOMS = {"data[i] +=": _edit_data_index, "data.copy_": _edit_data_copy, "data.add_": _edit_data_add,
          "data.mul_": _edit_data_mul, "data.fill_": _edit_data_fill, "p.data = t": _edit_data_assign,
          "no_grad in-place": _edit_no_grad, "optimiser step": _edit_optimiser,
          "load_state_dict": _edit_load_state_dict, "set_theta": _edit_set_theta,
          "vector_to_parameters": _edit_vector_to_parameters}


@pytest.mark.parametrize("backend", ["active", "daqp"])
@pytest.mark.parametrize("idiom", list(IDIOMS))
def test_every_edit_is_seen_by_the_next_solve(idiom, backend):
    mpc = ParametricMPC("nominal", backend=backend)
    before = outputs(mpc)
    IDIOMS[idiom](mpc)
    assert_like_fresh(mpc, before)
    IDIOMS[idiom](mpc)                        # a second edit of the same kind, after a solve
    assert_like_fresh(mpc)


def test_to_dtype_is_seen():
    mpc = ParametricMPC("nominal")
    with torch.no_grad():
        mpc.A[0, 1] += 1e-3 + 1e-9            # not representable in float32: the cast changes it
    outputs(mpc)
    mpc.to(torch.float32)
    assert mpc.dtype == torch.float32
    assert_like_fresh(mpc)
    mpc.to(torch.float64)
    assert_like_fresh(mpc)


def test_deepcopy_then_edit_of_the_copy():
    mpc = ParametricMPC("nominal")
    before = outputs(mpc)
    twin = copy.deepcopy(mpc)
    outputs(twin)
    twin.A.data[0, 0] += 0.05
    assert_like_fresh(twin, before)
    assert_like_fresh(mpc)                    # the original is untouched
    for key, val in outputs(mpc).items():
        torch.testing.assert_close(val, before[key], rtol=0.0, atol=TOL)


def test_two_modules_sharing_one_problem():
    one = ParametricMPC("nominal")
    two = ParametricMPC(one.problem, **{n: getattr(ParametricMPC("poor"), n).detach() for n in PARAM_NAMES})
    assert two.problem is one.problem
    for _ in range(2):                        # interleaved, edits in between
        assert_like_fresh(one)
        assert_like_fresh(two)
        one.A.data[0, 0] += 0.01
        two.b.data.add_(0.005)


def test_theta_override_edited_in_place():
    """A ``theta=`` tensor edited in place between calls: the next call sees the new values, and
    a later call with the old values (another tensor) gets the old results back."""
    mpc = fresh_like(ParametricMPC("nominal"))     # a problem of its own: no entries of earlier tests
    s, a = STATES[:1], ACTIONS[:1]
    th = mpc.theta().detach().clone()
    orig = th.clone()
    with torch.no_grad():
        v0 = mpc(s, theta=th).value
    _, J0, _ = mpc.jacobian(s, a, theta=th)
    th[mpc.problem.param_slices["A"].start] += 0.3
    th[0] += 1.0
    with torch.no_grad():
        v1 = mpc(s, theta=th).value
        v_new = fresh_like(mpc)(s, theta=th.clone()).value
    torch.testing.assert_close(v1, v_new, rtol=0.0, atol=TOL)
    assert (v1 - v0).abs().max() > 0.5
    _, J1, _ = mpc.jacobian(s, a, theta=th)
    _, J2, _ = mpc.jacobian(s, a, theta=orig.clone())
    torch.testing.assert_close(J2, J0, rtol=0.0, atol=TOL)
    assert (J1 - J0).abs().max() > 1e-3
