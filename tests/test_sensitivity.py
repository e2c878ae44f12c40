"""J_Q written out (torch_rlmpc/qp/sensitivity.py) against its oracles.

- The identity it rests on, for *any* primal-dual point (not only a KKT point): the costate formula
  equals autograd of the condensed Lagrangian (:meth:`MPCQP.lagrangian` through :func:`build_qp`),
  on tensors and on the small path's numpy arrays, for shared and per-sample thetas, V and Q, problems
  with infinite bounds and unbounded coordinates (a hypothesis property test).
- At the solutions: ``value_jacobian``'s default route (the torch route and the host path) against
  ``method="autograd"`` (a differentiable solve and one backward) and against central finite
  differences of the values, on degenerate cases: state bounds active with slack, input bounds
  active, Q with the action at its bound, per-sample thetas, float32 theta.
"""
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from .helpers import PROBLEM, examples, perturbed_theta
from .test_layer_trust import _assert_trusted, _checkable, _fd_check
from .test_small_batch import CART, POINTMASS, weakly_active
from torch_rlmpc import ParametricMPC
from torch_rlmpc.cases import pointmass as pm
from torch_rlmpc.jacobians import value_jacobian
from torch_rlmpc.qp.condensed import build_qp, inputs_of, trajectory_of
from torch_rlmpc.qp.sensitivity import lagrangian_jacobian
from torch_rlmpc.qp.small_qp import build as build_host, consts

PROBLEMS = {"paper": PROBLEM, "pointmass": POINTMASS, "cart": CART}


def _base_theta(name):
    if name == "paper":
        return perturbed_theta(3)
    if name == "pointmass":
        return ParametricMPC(POINTMASS, **pm.SCENARIOS["nominal"]).theta().detach()
    return ParametricMPC(CART, A=[[1.0, 0.1], [0.0, 1.0]], B=[[0.0], [0.1]]).theta().detach()


def _point(name, n, seed, with_action, per_sample):
    """A random problem batch and a random primal-dual point ``(theta (n or 1, p), s, a, u, sigma, lam)``:
    any point, feasible or not (the identity holds for all)."""
    pb = PROBLEMS[name]
    g = torch.Generator().manual_seed(seed)
    th = _base_theta(name).unsqueeze(0)
    if per_sample:
        th = th + 0.05 * torch.randn(n, th.shape[1], generator=g, dtype=torch.float64)
    s = torch.randn(n, pb.nx, generator=g, dtype=torch.float64)
    a = torch.randn(n, pb.nu, generator=g, dtype=torch.float64) if with_action else None
    lay = pb.rows(with_action)
    n_u = (pb.horizon - with_action) * pb.nu
    u = torch.randn(n, n_u, generator=g, dtype=torch.float64)
    sigma = torch.rand(n, lay.m2, generator=g, dtype=torch.float64)
    lam = torch.rand(n, lay.m, generator=g, dtype=torch.float64) * (torch.rand(n, lay.m, generator=g) < 0.5)
    return pb, th, s, a, u, sigma, lam


def _autograd_of_lagrangian(pb, th, s, a, u, sigma, lam):
    """The oracle: ``d/dtheta`` of the condensed Lagrangian, by autograd through the builder ``(n, p)``."""
    t = th.expand(s.shape[0], -1).clone().requires_grad_(True)
    qp = build_qp(t, s, a, pb)
    (J,) = torch.autograd.grad(qp.lagrangian(u, sigma, lam).sum(), t)
    return J, qp


def _rel(J, ref):
    """Largest difference of a row relative to ``1 + max |ref|`` of that row."""
    return float(((J - ref).abs().amax(-1) / (1 + ref.abs().amax(-1))).max())


@settings(max_examples=examples(40), deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)
@given(name=st.sampled_from(sorted(PROBLEMS)), n=st.integers(1, 5), seed=st.integers(0, 10_000),
       with_action=st.booleans(), per_sample=st.booleans())
def test_property_costates_equal_autograd_of_the_condensed_lagrangian(name, n, seed, with_action, per_sample):
    pb, th, s, a, u, sigma, lam = _point(name, n, seed, with_action, per_sample)
    ref, qp = _autograd_of_lagrangian(pb, th, s, a, u, sigma, lam)
    k = consts(pb, with_action)
    with torch.no_grad():
        J_t = lagrangian_jacobian(th, qp.trajectory(u), qp.inputs(u), lam, k)
    assert J_t.dtype == torch.float64 and J_t.shape == ref.shape
    assert _rel(J_t, ref) <= 1e-12
    # the same function on the small path's numpy QP
    hq = build_host(th.numpy(), s.numpy(), None if a is None else a.numpy(), pb)
    un = u.numpy()
    J_n = lagrangian_jacobian(hq.theta, trajectory_of(hq.c, hq.Tfull, un), inputs_of(un, hq.action, pb.nu),
                              lam.numpy(), hq.k)
    assert isinstance(J_n, np.ndarray)
    assert _rel(torch.from_numpy(J_n), ref) <= 1e-12


def test_a_shared_theta_row_gives_the_per_sample_rows():
    """``theta (1, p)`` broadcast over the batch gives the rows of the expanded ``(n, p)``, bit for bit."""
    pb, th, s, a, u, sigma, lam = _point("paper", 4, 1, True, False)
    qp = build_qp(th.expand(4, -1), s, a, pb)
    x, ins, k = qp.trajectory(u), qp.inputs(u), consts(pb, True)
    assert torch.equal(lagrangian_jacobian(th, x, ins, lam, k),
                       lagrangian_jacobian(th.expand(4, -1).contiguous(), x, ins, lam, k))


# ---- at the solutions: the default route against autograd and finite differences ----------------------

CASES = {
    # x_1 = 1.3 > 1 and x_2 = -1.3 < -1: state rows active with slack from the first step
    "state-bounds-with-slack": (torch.tensor([[1.3, 0.2], [0.5, -1.3], [-0.3, 0.6]]), None),
    # far from the origin: the inputs saturate (input bound rows active)
    "inputs-saturated": (torch.tensor([[0.9, 0.95], [0.05, -0.9], [0.2, 0.8]]), None),
    # Q(s, a) with the imposed action on its bound
    "q-action-at-bound": (torch.tensor([[0.5, 0.3], [0.2, -0.4], [0.9, 0.9]]), torch.tensor([[1.0], [-1.0], [1.0]])),
}


def _features(res):
    """Which degenerate features a batch shows: slacks in use, inputs at a bound."""
    sl = res.slacks.abs().amax((-1, -2)) > 1e-6
    at = (res.inputs.abs() >= 1 - 1e-9).flatten(1).any(-1)
    return bool(sl.any()), bool(at.any())


def _routes(th, s, a, pb=PROBLEM):
    """J_Q by the torch route, the host path and the autograd oracle, with the torch route's result."""
    T = th.expand(s.shape[0], -1) if th.dim() == 1 else th
    v_t, J_t, r_t = value_jacobian(T, s, a, pb, "active", small_batch=False)
    v_h, J_h, r_h = value_jacobian(T, s, a, pb, "active", small_batch=True)
    v_a, J_a, r_a = value_jacobian(T, s, a, pb, "active", method="autograd")
    for r in (r_t, r_h, r_a):
        assert bool(r.ok.all()), r.failures()
    torch.testing.assert_close(v_t, v_a, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(v_h, v_a, rtol=1e-9, atol=1e-9)
    return J_t, J_h, J_a, r_t


@pytest.mark.parametrize("case", sorted(CASES))
def test_j_q_at_degenerate_solutions_matches_autograd_and_finite_differences(case):
    s, a = (None if t is None else t.to(torch.float64) for t in CASES[case])
    th = ParametricMPC().theta().detach().clone()
    J_t, J_h, J_a, res = _routes(th, s, a)
    slack, at_bound = _features(res)
    assert slack or case != "state-bounds-with-slack"
    assert at_bound or case != "inputs-saturated"
    smooth = ~weakly_active(res)
    assert bool(smooth.any())
    for J in (J_t, J_h):                       # the written-out J_Q against the differentiable solve
        assert _rel(J[smooth], J_a[smooth]) <= 1e-9
    assert _rel(J_h, J_t) <= 1e-9              # and the two routes of the one function
    recs = _fd_check(PROBLEM, th, s, a, "active", extra=[J_t, J_h])
    _assert_trusted(recs)
    assert sum(_checkable(r) for r in recs) >= 2


def test_j_q_of_per_sample_thetas_matches_autograd_and_finite_differences():
    g = torch.Generator().manual_seed(5)
    base = perturbed_theta(2)
    th = base + 0.03 * torch.randn(4, base.numel(), generator=g, dtype=torch.float64)
    th[:, PROBLEM.param_slices["S"]] = base[PROBLEM.param_slices["S"]]          # S stays PSD
    s = torch.tensor([[1.2, 0.1], [0.6, 0.9], [0.1, -1.2], [0.4, 0.0]], dtype=torch.float64)
    a = torch.tensor([[1.0], [0.2], [-1.0], [-0.5]], dtype=torch.float64)
    J_t, J_h, J_a, res = _routes(th, s, a)
    smooth = ~weakly_active(res)
    assert _rel(J_t[smooth], J_a[smooth]) <= 1e-9 and _rel(J_h, J_t) <= 1e-9
    for i in range(4):                     # each row's finite differences in its own theta
        (rec,) = _fd_check(PROBLEM, th[i], s[i:i + 1], a[i:i + 1], "active", extra=[J_t[i:i + 1], J_h[i:i + 1]])
        _assert_trusted([rec])


def test_float32_theta_gives_the_float64_j_q_rounded():
    th = ParametricMPC().theta().detach().clone()
    s, a = CASES["state-bounds-with-slack"][0].to(torch.float64), None
    for sb in (False, True):
        v64, J64, _ = value_jacobian(th.expand(3, -1), s, a, PROBLEM, "active", small_batch=sb)
        th32 = th.to(torch.float32)
        v32, J32, _ = value_jacobian(th32.expand(3, -1), s.float(), a, PROBLEM, "active", small_batch=sb)
        _, J32_ag, _ = value_jacobian(th32.expand(3, -1), s.float(), a, PROBLEM, "active", method="autograd")
        assert J32.dtype == torch.float32 and v32.dtype == torch.float32
        # float32 inputs are promoted to float64 for the solve: J_Q is that solve's J_Q, rounded once
        _, J64p, _ = value_jacobian(th32.double().expand(3, -1), s.float().double(), a, PROBLEM, "active",
                                    small_batch=sb)
        assert torch.equal(J32, J64p.to(torch.float32))
        torch.testing.assert_close(J32, J32_ag, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(J32.double(), J64, rtol=1e-4, atol=1e-4)
