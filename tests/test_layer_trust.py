"""Issue 11: a layer whose status and gradients can be trusted (no silent wrong answer under autograd).

The five cases of the issue as regression tests, each checked against central finite differences of
the MPC's values or against the exact uncondensed cvxpy oracle (tests/oracle_cvxpy.py), never
against stored numbers; then a property test (hypothesis) over random states and parameters with
degenerate constructions (states exactly on their bounds, saturated inputs, plans that land exactly
on a bound, duplicated rows): a sample is either flagged, or its KKT conditions hold, its status is
the same with and without autograd, and its autograd gradient matches central finite differences
(and, at a kink of the value, lies between the one-sided ones).
"""
import dataclasses
import warnings

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from .helpers import PROBLEM, TIER, examples, random_actions, random_states
from .oracle_cvxpy import MPCSpec, solve_oracle
from torch_rlmpc import BACKENDS as REGISTERED_BACKENDS
from torch_rlmpc import FailureReason, LinearMPCProblem, MPCSolveError, MPCSolveWarning, ParametricMPC, QpthBackend, SolveStatus, get_backend
from torch_rlmpc.qp.condensed import build_qp
from torch_rlmpc.qp import kkt
from torch_rlmpc.cases import paper
from torch_rlmpc.solve import solve_mpc
from torch_rlmpc.jacobians import value_jacobian

BACKENDS = tuple(REGISTERED_BACKENDS)
"""Every registered backend (a user's own included: tests/extension_example.py)."""
P = PROBLEM.num_params
LABELS = PROBLEM.param_labels()
ACCEPT = get_backend("active").accept_tol
"""The scaled KKT tolerance of an OK status (1e-6): hard input bounds hold to ACCEPT (1 + |bound|)."""
FD_H = 1e-5
VALUE_NOISE = 1e-15
"""A floor for the relative rounding of the values; the rounding itself is measured on each sample
(dV/dV0 = 1 exactly, so the error of that finite difference is pure rounding of the sum)."""
SOLVE_ROUNDING = 1.0
"""The values' rounding in a solve, in units of ``eps cond(H) (1 + |V|)``: the forward error of a
linear solve with the condensed Hessian (the largest seen: 0.4 of it, |V| = 7276, cond(H) = 339). A change of V0 does not change the QP, so the V0
measurement above cannot see this part; the two paths of a batch (torch, numpy) and two LAPACK
builds round differently within it."""


def _solve_rounding(pb, theta, states, actions, V0):
    """``(n, 1)``: the rounding of the values a QP's conditioning allows, divided by the step ``FD_H``."""
    n = states.shape[0]
    qp = build_qp(theta.expand(n, -1), states, actions, pb)
    ev = torch.linalg.eigvalsh(qp.H)
    cond = (ev[:, -1] / ev[:, 0].clamp(min=1e-300)).unsqueeze(-1)
    return SOLVE_ROUNDING * torch.finfo(torch.float64).eps * cond * (1 + V0.abs()) / FD_H


def _spec(pb):
    return MPCSpec(**{k: (np.array(v) if isinstance(v, tuple) else v) for k, v in pb.to_dict().items()})


def _fd_check(pb, theta, states, actions, backend, extra=()):
    """Per sample: status with and without autograd, KKT, and the autograd gradient of the value
    (per-sample parameter copies) against finite differences of the values in every coordinate.

    Central differences at h and 2h (Richardson, O(h^4); their difference bounds its error, with the
    values' rounding) give the derivative where the value is smooth; the jump ``2 (fwd_h - bwd_h) - (fwd_2h - bwd_2h)`` (O(h^3) where smooth) detects a kink
    at theta, where the gradient must lie between the one-sided differences.
    """
    n, p = states.shape[0], theta.shape[0]
    T = theta.expand(n, p)
    with torch.no_grad():
        r0 = solve_mpc(T, states, actions, pb, backend)
    _, J, rg = value_jacobian(T, states, actions, pb, backend, method="autograd")
    grads = [J] + list(extra)                       # every gradient (n, p) is checked the same way
    E = FD_H * torch.eye(p, dtype=torch.float64)
    all_th = torch.cat([theta + E, theta - E, theta + 2 * E, theta - 2 * E]).repeat_interleave(n, 0)
    with torch.no_grad():
        rf = solve_mpc(all_th, states.repeat(4 * p, 1), None if actions is None else actions.repeat(4 * p, 1),
                       pb, backend)
    Vp, Vm, Vp2, Vm2 = rf.value.view(4, p, n).permute(0, 2, 1)          # (n, p) each
    V0 = r0.value.unsqueeze(-1)
    h = FD_H
    c1, c2 = (Vp - Vm) / (2 * h), (Vp2 - Vm2) / (4 * h)
    cen = (4 * c1 - c2) / 3                        # Richardson; |c1 - c2| ~ 3x the error of c1: a bound of cen's
    fwd, bwd, fwd2, bwd2 = (Vp - V0) / h, (V0 - Vm) / h, (Vp2 - V0) / (2 * h), (V0 - Vm2) / (2 * h)
    # the values' rounding, measured: V is V0 + (the rest), so dV/dV0 = 1 exactly and the error of its
    # finite differences is pure rounding (~cond * eps * |V| / h on an ill-conditioned QP)
    k0 = pb.param_slices["V0"].start
    noise = torch.maximum(VALUE_NOISE * (1 + V0.abs()) / h,
                          3 * torch.maximum((c1[:, k0:k0 + 1] - 1).abs(), (c2[:, k0:k0 + 1] - 1).abs()))
    noise = torch.maximum(noise, _solve_rounding(pb, theta, states, actions, V0))
    out = []
    for i in range(n):
        rec = {"status": int(r0.status[i]), "reason": int(r0.reason[i]), "same": int(rg.status[i]) == int(r0.status[i]),
               "fd_ok": bool((rf.status.view(4, p, n)[:, :, i] == 0).all())}
        if rec["status"] == SolveStatus.OK:
            sol, qp = r0.solution, r0.qp.select(torch.tensor([i]))
            rec["kkt"] = float(kkt.kkt_residual(qp, sol.u[i:i + 1], sol.sigma[i:i + 1], sol.lam[i:i + 1]))
            rec["bound"] = float((r0.inputs[i].abs() - 1.0).max())            # the hard input bounds |u| <= 1
            jump = 2 * (fwd[i] - bwd[i]) - (fwd2[i] - bwd2[i])
            kink = jump.abs() > 1e-5 * (1 + cen[i].abs()) + 5 * noise[i]
            tol = 1e-6 + (5 * noise[i] + (c1[i] - c2[i]).abs()) / (1 + cen[i].abs())
            lo, hi = torch.minimum(fwd[i], bwd[i]), torch.maximum(fwd[i], bwd[i])
            slack = (1e-6 * (1 + torch.maximum(lo.abs(), hi.abs())) + 2 * (fwd[i] - fwd2[i]).abs()
                     + 2 * (bwd[i] - bwd2[i]).abs() + 5 * noise[i])
            rec["smooth_err"] = rec["smooth_ratio"] = 0.0
            rec["kinks_inside"] = True
            for G in grads:
                g = G[i]
                err = (g - cen[i]).abs() / (1 + cen[i].abs())
                if bool((~kink).any()):
                    rec["smooth_err"] = max(rec["smooth_err"], float(err[~kink].max()))
                    rec["smooth_ratio"] = max(rec["smooth_ratio"], float((err / tol)[~kink].max()))
                rec["kinks_inside"] &= bool(((g >= lo - slack) & (g <= hi + slack))[kink].all())
            rec["fd_err"] = float(tol[~kink].max()) if bool((~kink).any()) else 0.0
            rec["kinks"] = int(kink.sum())
            rec["kink_labels"] = [k for k in range(p) if bool(kink[k])]
            rec["fd"] = cen[i]
        out.append(rec)
    return out


def _checkable(r):
    """An OK sample whose finite differences are all OK and accurate (estimated error <= 1e-5)."""
    return r["status"] == SolveStatus.OK and r["fd_ok"] and r["fd_err"] <= 1e-5


def _assert_trusted(recs):
    """Flagged, or: the same status with autograd, KKT (hard bounds included), and where the finite
    differences are accurate the gradient within their estimated error where the value is smooth,
    between the one-sided differences at its kinks."""
    for r in recs:
        assert r["same"], r
        if r["status"] == SolveStatus.OK:
            assert r["kkt"] <= 1e-6 and r["bound"] <= ACCEPT * 2, r
            if _checkable(r):
                assert r["smooth_ratio"] <= 1.0 and r["kinks_inside"], r


# ---- case 1: the gradient at a degenerate active set -------------------------------------------------

@pytest.mark.parametrize("state", [[-1.5, -1.5], [-1.2, 0.5]])
def test_case1_degenerate_active_set_gradient_matches_finite_differences(state):
    """s = [-1.5, -1.5]: every input saturates and x_2 lands exactly on -1 (31 active rows for 30
    variables): the gradient of V (backward, jacobian autograd and Lagrangian) is the full
    derivative, equal to central finite differences, not the partial at a fixed plan."""
    mpc = ParametricMPC()
    s = torch.tensor([state], dtype=torch.float64)
    th = mpc.theta().detach().clone()
    if state == [-1.5, -1.5]:                     # the construction is degenerate indeed
        qp = build_qp(th.unsqueeze(0), s, None, PROBLEM)
        raw = get_backend("ipm")._solve(qp)
        sy = kkt.system(qp, kkt.normalise(qp, kkt.active_mask(qp, raw.u, raw.sigma, raw.lam)))
        assert int(sy.E.sum()) > qp.nu and bool((raw.u.abs() > 1 - 1e-9).all())
    t = th.clone().requires_grad_(True)
    res = mpc(s, theta=t)
    res.value.sum().backward()
    assert bool(res.ok.all()), res.failures()
    _, J_auto, _ = mpc.jacobian(s, method="autograd")
    _, J_lag, _ = mpc.jacobian(s)
    assert torch.allclose(t.grad, J_auto[0], rtol=1e-12, atol=1e-12)
    # central differences where the value is smooth, between the one-sided ones at its kinks (the
    # state that lands on its bound is one: the value has one-sided derivatives in x_2's parameters)
    (rec,) = _fd_check(PROBLEM, th, s, None, "active", extra=[t.grad.unsqueeze(0), J_lag])
    _assert_trusted([rec])
    # the entries the issue names are smooth directions: there the full derivative is unique and the
    # partial at the fixed plan (dV/dA[0,0] = 427.7, dV/dx_lb[0] = 0 against 5362.1 and 651.3) is wrong
    for name in ("A[0,0]", "x_lb[0]"):
        k = LABELS.index(name)
        assert k not in rec["kink_labels"]
        for J in (t.grad, J_auto[0], J_lag[0]):
            assert abs(float(J[k]) - float(rec["fd"][k])) < 1e-6 * (1 + abs(float(rec["fd"][k])))
    # and the value is the exact optimum (the independent uncondensed oracle)
    ref = solve_oracle(_spec(PROBLEM), {k: v.numpy() for k, v in PROBLEM.unflatten(th).items()}, s[0].numpy())
    assert abs(float(res.value.detach()) - ref.value) < 1e-8 * (1 + abs(ref.value))


# ---- case 2: a FAILED sample stays FAILED with autograd; no hidden bound violation ------------------------

def _unstable(N, a, S=None):
    pb = dataclasses.replace(paper.PROBLEM, horizon=N)
    init = paper.initial_model("nominal")
    init["A"] = a * np.eye(2)
    if S is not None:
        init["S"] = S
    return pb, init


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("N,a,S", [(30, 3.0, None), (30, 3.0, "eye"), (10, 10.0, "eye"), (10, 3.0, "eye")],
                         ids=["A3I-N30-dare", "A3I-N30", "A10I-N10", "A3I-N10"])
def test_case2_status_is_the_same_with_and_without_autograd(backend, N, a, S):
    """A = 3 I, N = 30 (and A = 10 I, N = 10): the condensed QP has |q| ~ 1e27. Whatever the status,
    it is the same with autograd on; an OK sample satisfies the hard input bounds and the scaled KKT
    check; FAILED samples are NaN; samples that are not OK get exactly zero gradients."""
    pb, init = _unstable(N, a, None if S is None else np.eye(2))
    if S is None:
        # (A = 3 I, one input) is not stabilisable: no stabilising DARE solution exists, and the
        # default S is refused on every machine (LAPACK builds differ in what they return here)
        with pytest.raises(ValueError, match="no stabilising solution"):
            ParametricMPC(pb, backend=backend, **init)
        init["S"] = np.diag([1.0, -1.0])                # an indefinite S given explicitly instead
    mpc = ParametricMPC(pb, backend=backend, **init)
    n = 6
    s = random_states(n, seed=11)
    with torch.no_grad():
        r0 = mpc(s)
    th = mpc.theta().detach().expand(n, -1).clone().requires_grad_(True)
    r1 = mpc(s, theta=th)
    assert torch.equal(r0.status, r1.status) and torch.equal(r0.reason, r1.reason)
    ok = r1.ok
    if S is None:        # an indefinite S: not convex, FAILED before any solver runs
        assert (r1.reason == FailureReason.S_NOT_PSD).all() and (r1.status == SolveStatus.FAILED).all()
    for i in range(n):
        if bool(ok[i]):
            assert float(r1.inputs[i].detach().abs().max()) <= 1 + 2 * ACCEPT          # the hard bound, to accept_tol
            sol = r1.solution
            assert float(kkt.kkt_residual(r1.qp.select(torch.tensor([i])), sol.u[i:i + 1], sol.sigma[i:i + 1],
                                          sol.lam[i:i + 1])) <= 1e-6
        elif int(r1.status[i]) == SolveStatus.FAILED:
            assert bool(torch.isnan(r1.action[i]).all() and torch.isnan(r1.value[i]))
    r1.value.nansum().backward()
    assert bool(torch.isfinite(th.grad).all())
    assert bool((th.grad[~ok] == 0).all())
    if bool(ok.any()):                      # and the OK ones are right (finite differences)
        recs = _fd_check(pb, mpc.theta().detach(), s[ok][:2], None, backend)
        _assert_trusted(recs)


def test_case2_a_huge_cost_cannot_hide_a_violated_input_bound():
    """The relative residual divides by 1 + |q| + |h| + |lam|: with A = 10 I, N = 10 the active-set
    backend's own acceptance passes plans with |u| in the thousands against |u| <= 1. The status uses
    the scaled check, in which an input bound is absolute."""
    pb, init = _unstable(10, 10.0, np.eye(2))
    mpc = ParametricMPC(pb, **init)
    s = random_states(6, seed=0)
    qp = build_qp(mpc.theta().detach().expand(6, -1), s, None, pb)
    raw = get_backend("active")._solve(qp)
    hidden = (raw.residual <= 1e-12) & (raw.u.abs().amax(-1) > 2)
    assert bool(hidden.any())
    scaled = kkt.kkt_residual(qp, raw.u, raw.sigma, raw.lam)
    assert bool((scaled[hidden] >= (raw.u.abs().amax(-1)[hidden] - 1) / 2).all())
    with torch.no_grad():
        res = mpc(s)
    assert not bool(res.ok[hidden].any())


# ---- case 3: failures never poison the batch's gradient; convexity checked first --------------------------

def _mixed_theta(mpc, n):
    """Per-sample parameters: samples 1 and 4 with S = -10 I (not convex), sample 6 with A = 10 I
    (an ill-conditioned QP), the others the module's own."""
    base = mpc.theta()
    delta = torch.zeros(n, P, dtype=torch.float64)
    pv = PROBLEM.unflatten(base.detach())
    for i in (1, 4):
        d = {k: torch.zeros_like(v) for k, v in pv.items()}
        d["S"] = -10 * torch.eye(2, dtype=torch.float64) - pv["S"]
        delta[i] = PROBLEM.flatten(d)
    d = {k: torch.zeros_like(v) for k, v in pv.items()}
    d["A"] = 10 * torch.eye(2, dtype=torch.float64) - pv["A"]
    delta[6] = PROBLEM.flatten(d)
    return base.unsqueeze(0) + delta


@pytest.mark.parametrize("backend,differentiate", [*((b, "polish") for b in BACKENDS), ("qpth", "native"),
                                                   (QpthBackend(max_iter=2), "polish"),
                                                   (QpthBackend(max_iter=4), "native")],
                         ids=[*BACKENDS, "qpth-native", "qpth-2", "qpth-4-native"])
def test_case3_masked_failures_give_exactly_zero_gradients(backend, differentiate):
    """A batch mixing failing and healthy samples, the loss masked by ``res.ok``: the gradients of the
    shared parameters are finite and equal those of the healthy samples alone."""
    mpc = ParametricMPC(backend=backend, differentiate=differentiate)
    n = 8
    s = random_states(n, seed=5)
    res = mpc(s, theta=_mixed_theta(mpc, n))
    assert not bool(res.ok[[1, 4, 6]].any())
    assert (res.reason[[1, 4]] == FailureReason.S_NOT_PSD).all() and (res.status[[1, 4]] == SolveStatus.FAILED).all()
    loss = torch.where(res.ok, res.value, torch.zeros_like(res.value)).sum()
    mpc.zero_grad()
    loss.backward()
    grads = {k: v.grad.clone() for k, v in mpc.named_parameters()}
    assert all(bool(torch.isfinite(g).all()) for g in grads.values())
    keep = res.ok
    mpc.zero_grad()
    if bool(keep.any()):
        mpc(s[keep], theta=mpc.theta().unsqueeze(0).expand(int(keep.sum()), -1)).value.sum().backward()
    # (qpth's own backward runs its iterations over the whole batch: the same to its accuracy only)
    tol = 1e-6 if differentiate == "native" else 1e-9
    for k, v in mpc.named_parameters():
        ref = v.grad if v.grad is not None else torch.zeros_like(v)
        assert torch.allclose(grads[k], ref, rtol=tol, atol=tol), k


@pytest.mark.parametrize("backend", BACKENDS)
def test_case3_non_psd_S_is_failed_before_solving(backend):
    """S = -10 I: FAILED with reason S_NOT_PSD on every backend (qpth returned a saddle point as OK),
    NaN results, and exactly zero gradients."""
    mpc = ParametricMPC(backend=backend, S=-10 * np.eye(2))
    s = random_states(4, seed=2)
    res = mpc(s)
    assert (res.status == SolveStatus.FAILED).all() and (res.reason == FailureReason.S_NOT_PSD).all()
    assert "not positive semidefinite" in res.failures()
    assert bool(torch.isnan(res.value).all() and torch.isnan(res.action).all())
    res.value.sum().backward()          # even unmasked: NaN constants, no path to the parameters
    assert all(v.grad is None or bool((v.grad == 0).all()) for v in mpc.parameters())


@pytest.mark.parametrize("backend", BACKENDS)
def test_case3_indefinite_hessian_is_failed_by_every_backend(backend):
    """A QP handed to a backend directly with an indefinite condensed Hessian: FAILED, HESSIAN_NOT_PD."""
    th = paper.PROBLEM.flatten({k: v for k, v in PROBLEM.unflatten(ParametricMPC().theta().detach()).items()})
    Pm = PROBLEM.unflatten(th.clone())
    Pm["S"] = -100.0 * torch.eye(2, dtype=torch.float64)
    qp = build_qp(PROBLEM.flatten(Pm).expand(3, -1), random_states(3, seed=3), None, PROBLEM)
    assert bool((torch.linalg.eigvalsh(qp.H)[:, 0] < 0).all())
    sol = get_backend(backend).solve(qp)
    assert (sol.status == SolveStatus.FAILED).all() and (sol.reason == FailureReason.HESSIAN_NOT_PD).all()


# ---- case 4: failures are visible ---------------------------------------------------------------------------

def test_case4_failures_are_visible():
    """FAILED samples are NaN (not a valid-looking u = 0), the convenience methods keep the status,
    on_failure warns or raises with a library exception naming the samples and the reason, and the
    Jacobian rows of samples that are not OK are NaN."""
    mpc = ParametricMPC()
    n = 8
    s = random_states(n, seed=5)
    theta = _mixed_theta(mpc, n).detach()
    res = mpc(s, theta=theta)
    bad = ~res.ok
    assert bool(torch.isnan(res.action[res.status == SolveStatus.FAILED]).all())
    assert bool(torch.isfinite(res.action[res.ok]).all())
    u, status = mpc.policy(s, theta=theta, with_status=True)
    assert torch.equal(status, res.status) and bool(torch.isnan(u[1]).all())
    v, status = mpc.value(s, theta=theta, with_status=True)
    assert torch.equal(status, res.status) and torch.equal(torch.isnan(v), res.status == SolveStatus.FAILED)
    a = random_actions(n, seed=5)
    q, status = mpc.q_value(s, a, theta=theta, with_status=True)
    assert bool((status[[1, 4]] == SolveStatus.FAILED).all()) and bool(torch.isnan(q[[1, 4]]).all())
    _, J, r = mpc.jacobian(s, theta=theta)
    assert bool(torch.isnan(J[~r.ok]).all()) and bool(torch.isfinite(J[r.ok]).all())
    mpc.on_failure = "raise"
    with pytest.raises(MPCSolveError) as info:
        mpc.policy(s, theta=theta)
    msg = str(info.value)
    assert "sample 1: FAILED" in msg and "not positive semidefinite" in msg and "sample 6" in msg
    assert info.value.indices == bad.nonzero().flatten().tolist()
    assert FailureReason.S_NOT_PSD in info.value.reasons
    with pytest.raises(MPCSolveError):
        mpc.jacobian(s, theta=theta)
    mpc.policy(s)                                            # healthy: no exception
    warn = ParametricMPC(on_failure="warn")
    with pytest.warns(MPCSolveWarning, match="sample 4: FAILED"):
        warn.q_value(s, a, theta=theta)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ParametricMPC()(s, theta=theta)                      # "flag" (default): silent
    with pytest.raises(ValueError, match="on_failure"):
        ParametricMPC(on_failure="ignore")
    # the option travels with the module's state
    other = ParametricMPC()
    other.load_state_dict(ParametricMPC(on_failure="raise").state_dict())
    assert other.on_failure == "raise"


# ---- case 5: dtypes -------------------------------------------------------------------------------------------

@pytest.mark.parametrize("backend", BACKENDS)
def test_case5_float32_works_on_every_backend(backend):
    """float32 parameters, inputs and results (solved in float64): the errors against float64 are
    those of rounding the inputs to float32 (measured: values ~1e-6 relative, actions ~5e-8,
    gradients ~2e-7 relative, J_Q ~5e-6 relative)."""
    s, a = random_states(32, seed=7), random_actions(32, seed=7)
    m64 = ParametricMPC(backend=backend)
    m32 = ParametricMPC(backend=backend, dtype=torch.float32)
    r64, r32 = m64(s), m32(s.float())
    assert r32.value.dtype == r32.action.dtype == r32.states.dtype == torch.float32
    assert bool(r32.ok.all()) and bool(r64.ok.all())
    r64.value.sum().backward()
    r32.value.sum().backward()
    assert m32.A.grad.dtype == torch.float32
    v_err = ((r32.value.detach().double() - r64.value.detach()).abs() / (1 + r64.value.detach().abs())).max()
    u_err = (r32.action.detach().double() - r64.action.detach()).abs().max()
    g_err = max(float((getattr(m32, k).grad.double() - getattr(m64, k).grad).abs().max()
                      / (1 + getattr(m64, k).grad.abs().max())) for k, _ in m64.named_parameters())
    _, J64, _ = m64.jacobian(s, a)
    _, J32, rj = m32.jacobian(s.float(), a.float())
    assert J32.dtype == torch.float32 and bool(rj.ok.all())
    j_err = ((J32.double() - J64).abs().max(1).values / (1 + J64.abs().max(1).values)).max()
    assert float(v_err) < 1e-5 and float(u_err) < 1e-6 and g_err < 1e-5 and float(j_err) < 1e-4, (v_err, u_err, g_err, j_err)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_case5_half_precision_is_refused(dtype):
    with pytest.raises(TypeError, match="not supported.*float64"):
        ParametricMPC(dtype=dtype)
    mpc = ParametricMPC().to(dtype)
    with pytest.raises(TypeError, match="not supported"):
        mpc(torch.zeros(1, 2, dtype=dtype))


# ---- the property test ----------------------------------------------------------------------------------------

DUP = LinearMPCProblem(nx=2, nu=1, horizon=6, gamma=0.9, state_cost=np.eye(2), input_cost=[[0.5]],
                       x_lower=(-1.0, -1.0), x_upper=(1.0, 1.0), slack_weight=(100.0, 100.0),
                       u_lower=(-1.0,), u_upper=(1.0,))
"""Two identical state coordinates (A = a I, B = [b; b], the same bounds, x_1 = x_2): every state
row is duplicated, so whenever one is active its twin is too (dependent active rows)."""

STATS = {"examples": 0, "samples": 0, "flagged": 0, "ok_checked": 0, "ok_unchecked": 0, "max_grad_err": 0.0,
         "kinks": 0, "reasons": {}}


UNSTABLE = dataclasses.replace(PROBLEM, horizon=20)
"""The paper's MPC over N = 20 with A = 2 I: condensed data up to 2^20, most QPs too ill-conditioned
to certify (flagged), the others exact (their finite differences are much noisier)."""


def _theta(kind, noise, seed):
    if kind == "paper":
        pb, th = PROBLEM, ParametricMPC().theta().detach().clone()
    elif kind == "unstable":
        pb = UNSTABLE
        th = ParametricMPC(UNSTABLE, A=2 * np.eye(2), B=[[0.0312], [0.25]], S=np.eye(2)).theta().detach().clone()
    else:
        pb = DUP
        th = ParametricMPC(DUP, A=1.1 * np.eye(2), B=[[0.3], [0.3]], S=np.eye(2)).theta().detach().clone()
    if noise:
        g = torch.Generator().manual_seed(seed)
        Pm = {k: v.clone() for k, v in pb.unflatten(th).items()}
        for k in Pm:
            d = noise * torch.randn(Pm[k].shape, generator=g, dtype=torch.float64)
            if kind == "dup":           # the same change in both coordinates: they stay identical
                c = noise * float(torch.randn((), generator=g, dtype=torch.float64))
                d = {"A": c * torch.eye(2, dtype=torch.float64), "S": c * torch.ones(2, 2, dtype=torch.float64),
                     "f": torch.tensor([c, c, 0.5 * c], dtype=torch.float64)}.get(k, torch.full_like(Pm[k], c))
            Pm[k] = Pm[k] + d
        S = 0.5 * (Pm["S"] + Pm["S"].T)
        ev = float(torch.linalg.eigvalsh(S).min())
        Pm["S"] = S + max(0.0, 0.05 - ev) * torch.eye(pb.nx, dtype=torch.float64)
        th = pb.flatten(Pm)
    return pb, th


_coord = st.one_of(st.floats(-1.6, 1.6, allow_nan=False), st.sampled_from([0.0, 1.0, -1.0]),
                   st.integers(-12, 12).map(lambda k: 0.25 * k), st.floats(-4.0, 4.0, allow_nan=False))


@example(kind="paper", noise=0.2, seed=6, states=[(-1.0, 1.0)], mode="q", action=-1.0, backend="active")
# (|V| = 7276: its rounding in a solve, eps cond(H) |V| / h, is the finite differences' noise)
@example(kind="unstable", noise=0.05, seed=2135, states=[(0.5, 0.0), (0.0, 0.0), (-1.0, 0.5)], mode="q_pi",
         action=-1.0, backend="active")     # the re-solve of polish once lost an OK status to rounding
@settings(max_examples=examples(60), deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)
@given(kind=st.sampled_from(["paper", "dup", "unstable"]), noise=st.sampled_from([0.0, 0.05, 0.2]), seed=st.integers(0, 10_000),
       states=st.lists(st.tuples(_coord, _coord), min_size=1, max_size=4),
       mode=st.sampled_from(["v", "q", "q_pi"]), action=st.sampled_from([-1.0, 1.0, 0.3]),
       backend=st.sampled_from(["active", "ipm", "daqp"]))
def test_property_ok_means_kkt_and_exact_gradients(kind, noise, seed, states, mode, action, backend):
    """Random states (some exactly on a bound, some far enough out to saturate every input, some on
    the binary grid where plans land exactly on a bound), parameters, duplicated rows, and an
    unstable model over a long horizon (ill-conditioned QPs): every sample is flagged, or its status
    is the same with and without autograd, the KKT conditions hold (hard input bounds included) and
    (where finite differences are accurate enough to tell) its autograd gradient matches central
    finite differences of the values where the value is smooth and lies between the one-sided ones at
    a kink."""
    pb, th = _theta(kind, noise, seed)
    s = torch.tensor(states, dtype=torch.float64)
    if kind == "dup":
        s[:, 1] = s[:, 0]
    a = None
    if mode == "q":
        a = torch.full((s.shape[0], 1), action, dtype=torch.float64)
    elif mode == "q_pi":               # Q(s, pi(s)): states held on a bound become constants on it
        with torch.no_grad():
            pi = solve_mpc(th.expand(s.shape[0], -1), s, None, pb, backend)
        a = torch.where(pi.ok.unsqueeze(-1), pi.action, torch.zeros_like(pi.action)).clamp(-1.0, 1.0)
    recs = _fd_check(pb, th, s, a, backend)
    _assert_trusted(recs)
    STATS["examples"] += 1
    for r in recs:
        STATS["samples"] += 1
        if r["status"] != SolveStatus.OK:
            STATS["flagged"] += 1
            name = FailureReason(r["reason"]).name
            STATS["reasons"][name] = STATS["reasons"].get(name, 0) + 1
        elif _checkable(r):
            STATS["ok_checked"] += 1
            STATS["max_grad_err"] = max(STATS["max_grad_err"], r["smooth_err"])
            STATS["kinks"] += r["kinks"]
        else:
            STATS["ok_unchecked"] += 1


def test_property_summary():
    """The property test's counts (run after it; printed with ``pytest -s``)."""
    if STATS["examples"] == 0:
        pytest.skip("the property test did not run")
    print(f"\nproperty test: {STATS['examples']} examples, {STATS['samples']} samples drawn, {STATS['flagged']} "
          f"flagged {STATS['reasons']}, {STATS['ok_checked']} OK and checked against finite differences "
          f"({STATS['kinks']} kinked coordinates), {STATS['ok_unchecked']} OK whose finite differences are too "
          f"noisy to check (ill-conditioned: KKT and status checked only); largest gradient error among the "
          f"checked OK samples {STATS['max_grad_err']:.2e} (relative to 1 + |dV/dtheta|, where the value is smooth)")
    # at least a third of the certified samples have finite differences accurate enough to check
    # their gradients (the others are too ill-conditioned for 1e-5: their KKT and status are checked)
    ok = STATS["ok_checked"] + STATS["ok_unchecked"]
    # and the draws reach the flagged cases (the quick tier's few draws may not)
    assert STATS["ok_checked"] >= ok // 3 and STATS["ok_checked"] > 0 and (STATS["flagged"] > 0 or TIER["quick"])
