"""The safeguards of the learning step: parameter bounds (the bounded step, a box QP), and the
data-consistency fraction of the model step; each against an independent oracle."""
import math

import numpy as np
import pytest
import torch
from hypothesis import example, given, settings, strategies as st

from .helpers import examples
from torch_rlmpc import ParametricMPC
from torch_rlmpc.cases import paper
from torch_rlmpc.learning.bounds import bound_vectors, check_inside, normalise_bounds
from torch_rlmpc.learning.boxqp import box_qp, step_metric
from torch_rlmpc.learning.config import TrainerConfig
from torch_rlmpc.learning.consistency import consistent_fraction
from torch_rlmpc.learning.pem import PEMWindow, regressors
from torch_rlmpc.learning.trainer import Trainer

cp = pytest.importorskip("cvxpy")

PB = paper.PROBLEM


def _spd(rng, R, p, cond=1e3):
    Q, _ = np.linalg.qr(rng.standard_normal((R, p, p)))
    ev = np.exp(rng.uniform(0, math.log(cond), size=(R, p)))
    return np.einsum("rij,rj,rkj->rik", Q, ev, Q)


def _oracle(d0, M, lo, hi):
    d = cp.Variable(d0.shape[0])
    cons = []
    for i in range(d0.shape[0]):
        if np.isfinite(lo[i]):
            cons.append(d[i] >= lo[i])
        if np.isfinite(hi[i]):
            cons.append(d[i] <= hi[i])
    Ms = 0.5 * (M + M.T)
    # Clarabel's default gaps (1e-8 relative) leave the point 1e-5 off on an objective of 1e3 with
    # cond(M) 800 (seed 233421): solved to 1e-10, the oracle's point is what the test compares
    cp.Problem(cp.Minimize(0.5 * cp.quad_form(d - d0, cp.psd_wrap(Ms))), cons).solve(
        solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    return d.value


@settings(max_examples=examples(40), deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1), p=st.integers(1, 12), R=st.integers(1, 4),
       pdas_iter=st.sampled_from([20, 1]))
@example(seed=2381225, p=7, R=2, pdas_iter=20)      # the primal-dual rule cycles on its second problem
@example(seed=233421, p=8, R=4, pdas_iter=20)       # the oracle's own tolerance, 1.5e-5 in the point
def test_box_qp_matches_an_exact_qp_solver(seed, p, R, pdas_iter):
    # pdas_iter 1: most problems leave the primal-dual rule unsettled and the primal active set finishes them
    rng = np.random.default_rng(seed)
    M = _spd(rng, R, p)
    d0 = rng.standard_normal((R, p)) * 2
    lo = np.where(rng.random((R, p)) < 0.6, -rng.random((R, p)), -np.inf)
    hi = np.where(rng.random((R, p)) < 0.6, rng.random((R, p)), np.inf)
    pinned = rng.random((R, p)) < 0.1          # degenerate: a fixed entry (lo == hi == 0)
    lo[pinned], hi[pinned] = 0.0, 0.0
    d, solved = box_qp(*(torch.as_tensor(a) for a in (d0, M, lo, hi)), max_iter=pdas_iter)
    assert bool(solved.all())
    for r in range(R):
        ref = _oracle(d0[r], M[r], lo[r], hi[r])
        obj = lambda x: 0.5 * (x - d0[r]) @ M[r] @ (x - d0[r])
        assert np.all(d[r].numpy() >= lo[r]) and np.all(d[r].numpy() <= hi[r])
        # the objective is the sharp test (the minimiser may be ill-conditioned); the point too
        assert obj(d[r].numpy()) <= obj(ref) + 1e-7 * max(1.0, obj(ref))
        np.testing.assert_allclose(d[r].numpy(), ref, atol=1e-5 * max(1.0, np.abs(ref).max()))


def test_box_qp_identity_metric_is_the_clamp_and_a_feasible_step_is_kept():
    rng = np.random.default_rng(3)
    d0 = torch.as_tensor(rng.standard_normal((5, 7)))
    lo, hi = -0.3 * torch.ones(5, 7, dtype=torch.float64), 0.4 * torch.ones(5, 7, dtype=torch.float64)
    d, ok = box_qp(d0, torch.eye(7, dtype=torch.float64).expand(5, 7, 7), lo, hi)
    assert bool(ok.all()) and torch.equal(d, d0.clamp(-0.3, 0.4))
    inside = d0.clamp(-0.2, 0.2)
    d, ok = box_qp(inside, torch.as_tensor(_spd(rng, 5, 7)), lo, hi)
    assert torch.equal(d, inside)


def test_box_qp_moves_the_coupled_entries_where_a_clamp_would_not():
    # 1/2 (d - d0)' M (d - d0) with a strong coupling: d_1 stopped at 0 pulls d_2 along (closed form)
    M = torch.tensor([[[2.0, 1.0], [1.0, 1.0]]], dtype=torch.float64)
    d0 = torch.tensor([[-1.0, 0.5]], dtype=torch.float64)
    lo = torch.tensor([[0.0, -math.inf]], dtype=torch.float64)
    hi = torch.full((1, 2), math.inf, dtype=torch.float64)
    d, ok = box_qp(d0, M, lo, hi)
    # d_1 = 0; minimise over d_2: M_22 (d_2 - d0_2) + M_21 (0 - d0_1) = 0 -> d_2 = 0.5 - 1 = -0.5
    assert bool(ok.all())
    torch.testing.assert_close(d, torch.tensor([[0.0, -0.5]], dtype=torch.float64), rtol=0, atol=1e-14)


def test_step_metric_terms():
    g = torch.Generator().manual_seed(0)
    JQ, Jf = torch.randn(2, 4, 3, generator=g, dtype=torch.float64), torch.randn(2, 6, 3, generator=g, dtype=torch.float64)
    I = torch.eye(3, dtype=torch.float64)
    HQ = JQ.transpose(-1, -2) @ JQ + 10 * I
    Hf = Jf.transpose(-1, -2) @ Jf + 0.1 * I
    torch.testing.assert_close(step_metric(JQ, Jf, 0.5, 0.25, 10, 0.1), HQ / 0.5 + Hf / 0.25)
    torch.testing.assert_close(step_metric(JQ, Jf, 0.5, 0.0, 10, 0.1), HQ / 0.5)     # rl-like: no PEM term
    torch.testing.assert_close(step_metric(JQ, Jf, 0.0, 0.0, 10, 0.1), I.expand(2, 3, 3))


# ---- bounds -------------------------------------------------------------------------------------

def test_bounds_by_name_and_entry():
    lo, hi = bound_vectors(normalise_bounds({"B[1,0]": (None, 2.0), "B": (0.0, None), "b": (-1, 1)}), PB)
    lab = PB.param_labels()
    k = {name: lab.index(name) for name in ("B[0,0]", "B[1,0]", "b[0]", "A[0,0]")}
    assert lo[k["B[0,0]"]] == 0.0 and hi[k["B[0,0]"]] == math.inf
    assert lo[k["B[1,0]"]] == -math.inf and hi[k["B[1,0]"]] == 2.0    # the entry's own bound wins
    assert lo[k["b[0]"]] == -1.0 and hi[k["b[0]"]] == 1.0
    assert lo[k["A[0,0]"]] == -math.inf and hi[k["A[0,0]"]] == math.inf
    assert normalise_bounds({"B": (-math.inf, math.inf)}) == {"B": (None, None)}


@pytest.mark.parametrize("bounds, words", [
    ({"Z": (0, 1)}, "no parameter or entry"), ({"B[5,0]": (0, 1)}, "no parameter or entry"),
    ({"S": (0, 1)}, "S cannot be bounded"), ({"B": (1, 0)}, "low <= high"), ({"B": (0, "1")}, "real number"),
    ({"B": (float("nan"), 1)}, "real number"), ({"B": 0.0}, "pair"), ([("B", (0, 1))], "dict"), ({3: (0, 1)}, "keys"),
])
def test_bad_bounds_are_one_clear_error(bounds, words):
    with pytest.raises(ValueError, match=words):
        bound_vectors(normalise_bounds(bounds), PB)


def test_an_initial_theta_outside_the_bounds_is_refused_before_any_reset():
    theta = ParametricMPC(PB, **paper.SCENARIOS["poor"]).theta().detach().unsqueeze(0)
    resets = []

    class Spy(paper.PaperPlant):
        def reset(self, **kw):
            resets.append(1)
            return super().reset(**kw)
    with pytest.raises(ValueError, match=r"B\[1,0\] = 1.*outside its bounds"):
        Trainer(PB, theta, [Spy()], ["rl"], [0], TrainerConfig(steps=5, bounds={"B": (None, 0.5)}))
    assert not resets
    check_inside(theta, *bound_vectors({"B": (0.0, None)}, PB), PB.param_labels())   # B = [0; 1] is inside


def _trainer(strategy, steps, **cfg):
    theta = ParametricMPC(PB, **paper.SCENARIOS["poor"]).theta().detach().unsqueeze(0).repeat(2, 1)
    config = TrainerConfig(steps=steps, guard_cost_factor=math.inf, guard_low=(-math.inf,) * 2,
                           guard_high=(math.inf,) * 2, **cfg)
    return Trainer(PB, theta, [paper.PaperPlant(), paper.PaperPlant()], [strategy] * 2, [0, 1], config,
                   true_model=paper.true_model())


@pytest.mark.parametrize("strategy", ["rl", "nullspace", "sum"])
def test_bounds_hold_at_every_step_of_every_strategy(strategy):
    # big RL steps with a small regulariser push B hard; the bound must hold at every step
    tr = _trainer(strategy, 120, bounds={"B": (0.0, None), "b[1]": (-0.01, 0.01)}, alpha=1.0, lambda_q=1.0,
                  update_every=1, safeguard="none")
    lo, hi = tr.lower, tr.upper
    touched = []

    def check(t):
        assert bool((t.theta >= lo).all()) and bool((t.theta <= hi).all()), t.t
        touched.append(bool(((t.theta == lo) | (t.theta == hi)).any()))
    tr.run(callback=check)
    assert any(touched)                    # a bound was active: the test exercised the bounded step
    assert tr.box_fallbacks.sum() == 0


def test_the_guard_rolls_back_only_to_parameters_inside_the_bounds():
    tr = _trainer("rl", 80, bounds={"B": (0.0, None)}, alpha=1.0, lambda_q=1e-2, update_every=1,
                  max_model_step_norm=math.inf, max_step_norm=math.inf, safeguard="none", guard_window=10)
    tr.guard.low = np.array([-0.05, -0.05])      # a tight box: rollbacks happen
    tr.guard.high = np.array([0.05, 0.05])
    tr.guard.enabled = True
    tr.run(callback=lambda t: None)
    assert tr.guard.rollbacks.sum() > 0
    for th in (tr.guard.theta_best, tr.guard.theta_candidate, tr.theta):
        assert bool((th >= tr.lower).all()) and bool((th <= tr.upper).all())


# ---- data consistency -----------------------------------------------------------------------------

def _window(seed, n=60, memory=30.0):
    rng = np.random.default_rng(seed)
    w = PEMWindow(1, PB, memory)
    S, U, S2 = [], [], []
    A, B, b = paper.true_model()
    for _ in range(n):
        s, u = rng.uniform(-1, 1, 2), rng.uniform(-1, 1, 1)
        s2 = A @ s + B @ u + b + np.array([rng.uniform(-0.05, 0.05), 0.0])
        S.append(s), U.append(u), S2.append(s2)
        w.add(*(torch.as_tensor(v)[None] for v in (s, u, s2)), torch.ones(1, dtype=torch.bool))
    return w, np.array(S), np.array(U), np.array(S2)


def _phi(W, S, U, S2, memory):
    """The forgotten PEM loss written from its definition (the oracle): sum_k w_k ||s'_k - W z_k||^2."""
    n = len(S)
    wts = (1 - 1 / memory) ** np.arange(n - 1, -1, -1)
    Z = np.hstack([S, U, np.ones((n, 1))])
    return float((wts * ((S2 - Z @ W.T) ** 2).sum(1)).sum())


def _W(theta):
    d = PB.unflatten(theta[0])
    return np.hstack([d["A"].numpy(), d["B"].numpy(), d["b"].numpy()[:, None]])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fit_loss_and_excess_match_weighted_least_squares(seed):
    w, S, U, S2 = _window(seed)
    n = len(S)
    wts = (1 - 1 / 30.0) ** np.arange(n - 1, -1, -1)
    Z = np.hstack([S, U, np.ones((n, 1))])
    Wls = np.linalg.lstsq(Z * np.sqrt(wts)[:, None], S2 * np.sqrt(wts)[:, None], rcond=None)[0].T
    phi_star = _phi(Wls, S, U, S2, 30.0)
    assert float(w.fit_loss()[0]) == pytest.approx(phi_star, rel=1e-8)
    theta = ParametricMPC(PB, **paper.SCENARIOS["poor"]).theta().detach()[None]
    J, e = w.compressed(theta)
    assert float((e * e).sum()) == pytest.approx(_phi(_W(theta), S, U, S2, 30.0) - phi_star, rel=1e-8)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_consistent_fraction_is_the_largest_step_within_the_limit(seed):
    w, S, U, S2 = _window(seed)
    rng = np.random.default_rng(seed + 10)
    base = ParametricMPC(PB, A=paper.TRUE_A, B=paper.TRUE_B).theta().detach()[None]
    ms = PB.model_slice
    for scale, tol in ((0.02, 1.0), (0.3, 1.0), (0.3, 0.0), (2.0, 5.0)):
        theta = base.clone()
        theta[0, ms] += torch.as_tensor(rng.standard_normal(ms.stop - ms.start)) * scale
        d = torch.zeros_like(theta)
        d[0, ms] = torch.as_tensor(rng.standard_normal(ms.stop - ms.start)) * 0.2
        J, e = w.compressed(theta)
        s = float(consistent_fraction(J, e, d, w.fit_loss(), tol)[0])
        phi_star = float(w.fit_loss()[0])
        phi = lambda th: _phi(_W(th), S, U, S2, 30.0) - phi_star
        limit = max(phi(theta), tol * phi_star)
        assert 0.0 <= s <= 1.0
        assert phi(theta + s * d) <= limit * (1 + 1e-9) + 1e-12
        if s < 1.0:                                      # the largest: a bit further breaks the limit
            assert phi(theta + min(1.0, s + 1e-3) * d) > limit


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_consistent_fraction_after_a_base_step(seed):
    # the part taken whole (SYSID's) comes first; the fraction is of the rest, against the definition
    w, S, U, S2 = _window(seed)
    rng = np.random.default_rng(seed + 20)
    theta = ParametricMPC(PB, **paper.SCENARIOS["poor"]).theta().detach()[None]
    ms, k = PB.model_slice, PB.model_slice.stop - PB.model_slice.start
    phi_star = float(w.fit_loss()[0])
    phi = lambda th: _phi(_W(th), S, U, S2, 30.0) - phi_star
    J, e = w.compressed(theta)
    towards = (torch.linalg.pinv(J[0]) @ e[0])[None]      # the exact least-squares step: all the way to phi*
    assert phi(theta + towards) == pytest.approx(0.0, abs=1e-9 * phi(theta))
    fits = 0
    for base_scale in (0.0, 0.5, 1.0, -0.5):              # -0.5: the base alone ends above the limit
        base = towards * base_scale
        d = torch.zeros_like(theta)
        d[0, ms] = torch.as_tensor(rng.standard_normal(k)) * 0.5
        s = float(consistent_fraction(J, e, d, w.fit_loss(), 1.0, base=base)[0])
        limit = max(phi(theta), phi_star)
        assert 0.0 <= s <= 1.0
        if phi(theta + base) <= limit:
            fits += 1
            assert phi(theta + base + s * d) <= limit * (1 + 1e-9) + 1e-12
            if s < 1.0:
                assert phi(theta + base + min(1.0, s + 1e-3) * d) > limit
        else:                                             # nothing fits: the most consistent fraction
            grid = np.linspace(0.0, 1.0, 2001)
            best = grid[np.argmin([phi(theta + base + g * d) for g in grid])]
            assert s == pytest.approx(best, abs=1e-3)
    assert fits == 3
    # no base is the same as a zero base
    assert torch.equal(consistent_fraction(J, e, d, w.fit_loss(), 1.0),
                       consistent_fraction(J, e, d, w.fit_loss(), 1.0, base=torch.zeros_like(d)))


def test_only_the_rl_part_of_the_model_step_is_shortened():
    tr = _trainer("sum", 10, max_step_norm=math.inf, max_model_step_norm=math.inf)
    ms = PB.model_slice
    for _ in range(3):
        tr.step()
    theta = tr.theta.cpu()
    J, e = tr.pem.compressed(theta)
    R, p = theta.shape
    rng = np.random.default_rng(5)
    sysid = torch.linalg.pinv(J) @ e.unsqueeze(-1) * 0.3          # (R, p, 1): 0.3 of the way to the fit
    sysid = sysid.squeeze(-1)
    rl = torch.as_tensor(rng.standard_normal((R, p))) * 0.5     # cost and model parts
    step = sysid + rl
    J_Q = torch.zeros(R, 4, p, dtype=torch.float64)
    out, finite, s = tr._safe_step(theta, step.clone(), rl, J_Q, J, e, torch.ones(R, dtype=torch.bool))
    assert bool(finite.all()) and bool((s < 1).all())             # a big random model step is cut
    expect = step.clone()
    expect[:, ms] = sysid[:, ms] + s[:, None] * rl[:, ms]          # SYSID's part whole, RL's shortened
    torch.testing.assert_close(out, expect, rtol=0, atol=1e-14)
    torch.testing.assert_close(s, consistent_fraction(J, e, torch.where(
        torch.arange(p) >= ms.start, rl, 0.0) * (torch.arange(p) < ms.stop), tr.pem.fit_loss(), 1.0, base=sysid))


def test_the_consistent_safeguard_never_raises_the_excess_past_its_limit():
    tr = _trainer("rl", 150, alpha=1.0, lambda_q=1e-2, update_every=1, max_model_step_norm=math.inf)
    seen = []
    prev = {"theta": tr.theta.clone()}

    def check(t):
        if t.t % t.config.update_every == 0 and t.buffer.full:
            _, e_old = t.pem.compressed(prev["theta"])
            _, e_new = t.pem.compressed(t.theta)
            limit = torch.maximum((e_old ** 2).sum(-1), t.config.consistency_tol * t.pem.fit_loss())
            assert bool(((e_new ** 2).sum(-1) <= limit * (1 + 1e-9) + 1e-12).all()), t.t
            seen.append(t.recorder.last("model_fraction")[:, 0])
        prev["theta"] = t.theta.clone()
    h = tr.run(callback=check)
    fr = np.concatenate(seen)
    assert np.nanmin(fr) < 1.0            # it acted
    assert np.all((h.model_fraction[np.isfinite(h.model_fraction)] >= 0) & (h.model_fraction[np.isfinite(h.model_fraction)] <= 1))


def test_safeguard_none_keeps_every_model_step_whole():
    h = _trainer("rl", 60, safeguard="none", update_every=1).run()
    fr = h.model_fraction[np.isfinite(h.model_fraction)]
    assert fr.size and np.all(fr == 1.0)


# ---- the rollback target's own cost ------------------------------------------------------------

@pytest.mark.parametrize("measure", [False, True])
def test_a_rollback_target_gets_a_cost_measured_for_itself(measure):
    from torch_rlmpc.learning.guard import SafetyGuard
    theta = torch.zeros(1, 3, dtype=torch.float64)
    g = SafetyGuard(theta, None, window=10, cost_factor=5.0, shrink=0.5, cost_window=5, measure_target=measure)
    x, alive = torch.zeros(1, 2, dtype=torch.float64), np.ones(1, dtype=bool)
    th = theta.clone()
    for t in range(1, 11):                         # a lucky first window certifies the start at cost 0.1
        th = g.observe(t, x, torch.tensor([0.1], dtype=torch.float64), alive, th + 1.0)
    assert g.best_cost[0] == pytest.approx(0.1)
    for t in range(11, 200):                       # the start's own steady cost is 1.0, learning or not
        th = g.observe(t, x, torch.tensor([1.0], dtype=torch.float64), alive, th if g.frozen[0] else th + 1.0)
    if measure:      # one rollback; its frozen half window measures the target at 1.0: no second one
        assert g.rollbacks[0] == 1 and g.best_cost[0] == pytest.approx(1.0)
        assert g.step_scale[0] == 0.5
    else:            # the old reference (0.1) keeps firing: the step halves at every rollback
        assert g.rollbacks[0] >= 10 and g.step_scale[0] <= 0.5 ** 10
