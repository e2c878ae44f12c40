"""The KKT conditions of the structured MPC QP: the check, the active set, and the one exact solve on it.

Everything here is a pure function of an :class:`~torch_rlmpc.qp.condensed.MPCQP` and a primal-dual point:

- :func:`kkt_residual` checks a point on the problem's own scale (it decides statuses);
  :func:`relative_residual` is the solvers' cheaper, scale-free stopping measure.
- :func:`solve_on_active_set` solves the QP *exactly* with a given set of rows held active. It is the
  only KKT solve of the library: the ``"active"`` backend iterates it, the interior point re-solves
  its own point with it (:func:`torch_rlmpc.solvers.ipm.refine_on_active_set`), :func:`certify`
  decides every backend's final status with it, and
  :func:`polish` runs it with autograd on, which makes any backend's solution differentiable (its
  derivative is the implicit-function derivative of the QP's solution).
- :func:`reduce_active_set` makes a degenerate active set (linearly dependent rows) well-posed.
- :func:`canonical_duals` fixes the one free choice among optimal duals (see there).

What a status means (:func:`certify`): a sample is OK only if its point is the exact solution of the
QP on an active set whose reduced KKT system is well-posed (linearly independent equality rows,
well-conditioned), *and* that point passes the scaled KKT check of :func:`kkt_residual` at the
backend's ``accept_tol``. The same rule holds with and without autograd, so a status never depends
on whether gradients were asked for; a differentiable solve differentiates exactly that system, and
only for OK samples (the others get exactly zero gradients: :func:`polish`). A QP that is not convex
(or whose data are not finite) is FAILED before any solver sees it (:func:`hessian_reason`); the
reasons of every status other than OK are :class:`FailureReason` values.

The pieces live one concept per module (:mod:`~torch_rlmpc.qp.status`, :mod:`~torch_rlmpc.qp.residuals`,
:mod:`~torch_rlmpc.qp.masks`, :mod:`~torch_rlmpc.qp.reduced`); this module certifies and polishes with
them and re-exports their public names.
"""
from __future__ import annotations

from dataclasses import replace as _dc_replace
from typing import Optional

import torch
from torch import Tensor

from torch_rlmpc.qp.masks import (active_mask, active_rows, canonical_lam, consistent_parts, normalise, on_bound,
                                  pdas_mask, split_mask)  # noqa: F401
from torch_rlmpc.qp.condensed import MPCQP, data_finite
from torch_rlmpc.qp.reduced import (Factors, System, probe, reduce_active_set, solve_on_active_set, solve_reduced,
                                    system, well_conditioned)
from torch_rlmpc.qp.residuals import amax, kkt_residual, relative_parts, relative_residual  # noqa: F401
from torch_rlmpc.qp.status import (EXCLUDED, REASON_TEXT, FailureReason, MPCSolveError, MPCSolveWarning, QPSolution,
                                   SolveStatus, describe_failures, status_of)
from torch_rlmpc.qp.tolerances import (BOUND_TOL, FAST_ACCEPT, LOOSE_RANK_TOL, RANK_TOL, RESOLVE_TOL,  # noqa: F401
                                        fast_accepts)
from torch_rlmpc.qp.xp import no_grad


def hessian_reason(qp: MPCQP) -> Tensor:
    """``(n,)`` int64 :class:`FailureReason` of the QP data alone: NOT_FINITE where a tensor of the QP is
    not finite, HESSIAN_NOT_PD where the condensed Hessian has no Cholesky factor, ILL_CONDITIONED
    where its estimated condition number exceeds ``1 / RANK_TOL``, else NONE. (The Hessian of every
    reduced system is the condensed Hessian plus positive semidefinite penalty terms: at least as
    well conditioned, up to the tiny slack ridge, so this one check covers them all.)"""
    with no_grad():
        R = FailureReason
        L, info = torch.linalg.cholesky_ex(qp.H)
        bad = ~well_conditioned(L, qp.H) | (info != 0)         # NaN / inf data are not well conditioned
        if not bool(bad.any()):
            return torch.zeros(qp.n, dtype=torch.int64, device=qp.H.device)
        reason = torch.where(bad, torch.full_like(info, int(R.ILL_CONDITIONED)), torch.zeros_like(info))
        reason = torch.where(info != 0, torch.full_like(info, int(R.HESSIAN_NOT_PD)), reason).to(torch.int64)
        return torch.where(data_finite(qp), reason, torch.full_like(reason, int(R.NOT_FINITE)))


def _exact_near(qp: MPCQP, u: Tensor, sigma: Tensor, lam: Tensor, accept_tol: float, max_iter: int = 3):
    """The exact solution on a well-posed active set near a primal-dual point, where one is found.

    Starts from the point's active set (rows whose dual exceeds their slack: an interior point's
    nearly active rows can be misjudged), re-solves exactly and checks; where that does not pass, on
    the set :func:`reduce_active_set` makes of it (numerically dependent rows at
    :data:`LOOSE_RANK_TOL`); what still does not pass moves by the primal-dual active-set rule, up to
    ``max_iter`` times. Returns ``(u, sigma, lam, mask, certified, residual)``.
    """
    n = qp.n
    mask = normalise(qp, active_mask(qp, u, sigma, lam))
    out_u, out_s, out_l = u.clone(), sigma.clone(), lam.clone()
    out_m = mask.clone()
    out_r = torch.full((n,), float("inf"), dtype=u.dtype, device=u.device)
    certified = torch.zeros(n, dtype=torch.bool, device=u.device)
    idx = torch.arange(n, device=u.device)
    sub, lam_p = qp, lam
    for it in range(max_iter):
        uu, ss, ll, _, well = solve_reduced(sub, mask)
        res = kkt_residual(sub, uu, ss, ll)
        bad = ~(well & (res <= accept_tol))
        if bool(bad.any()):
            k = bad.nonzero().squeeze(-1)
            sk = sub.select(k)
            m1 = reduce_active_set(sk, mask[k], lam_p[k], rank_tol=LOOSE_RANK_TOL)
            changed = (m1 != mask[k]).any(-1)
            if bool(changed.any()):
                c = changed.nonzero().squeeze(-1)
                u2, s2, l2, _, w2 = solve_reduced(sk.select(c), m1[c])
                r2 = kkt_residual(sk.select(c), u2, s2, l2)
                better = w2 & (r2 <= accept_tol)
                if bool(better.any()):
                    t = k[c[better]]
                    uu, ss, ll, well, res, mask = uu.clone(), ss.clone(), ll.clone(), well.clone(), res.clone(), mask.clone()
                    uu[t], ss[t], ll[t], well[t], res[t] = u2[better], s2[better], l2[better], True, r2[better]
                    mask[t] = m1[c[better]]
        good = well & (res <= accept_tol)
        if bool(good.any()):
            g = idx[good]
            out_u[g], out_s[g], out_l[g], out_m[g], out_r[g] = uu[good], ss[good], ll[good], mask[good], res[good]
            certified[g] = True
        rest = ~good & torch.isfinite(res)
        if not bool(rest.any()) or it + 1 == max_iter:
            break
        if not bool(rest.all()):
            sub, uu, ss, ll, idx, lam_p = sub.select(rest), uu[rest], ss[rest], ll[rest], idx[rest], lam_p[rest]
        mask = pdas_mask(sub, uu, ss, ll, 1.0)
    return out_u, out_s, out_l, out_m, certified, out_r


def certify(qp: MPCQP, sol: QPSolution, accept_tol: float, reason: Optional[Tensor] = None) -> QPSolution:
    """The final status of a backend's solution (module docstring: what a status means).

    A sample that is not already the well-posed exact solution on a known active set (``sol.exact``)
    and passing the check is re-solved exactly near its point (:func:`_exact_near`: on its point's
    active set, on the set :func:`reduce_active_set` makes of it where that system is singular, and
    a few primal-dual active-set updates where it does not pass). The sample is certified where that
    system is well-posed and its solution passes :func:`kkt_residual` at ``accept_tol``; its
    solution replaces the backend's point only where that one does not pass (a passing point keeps
    its values and duals, so certifying never moves a good solution). Then:
    OK = exact and passing; FAILED = a preset ``reason`` in :data:`EXCLUDED` (non-convex or non-finite
    data; by default :func:`hessian_reason`), no finite point, or a backend failure whose point does
    not pass; INACCURATE otherwise (residual above ``accept_tol``; passing but not reproducible on a
    well-posed active set: DEGENERATE; or an ILL_CONDITIONED Hessian, whatever the point). Sets
    ``status``, ``reason``, ``mask``, ``exact`` and ``residual``.
    """
    with no_grad():
        n, m = qp.n, qp.m
        dev = qp.H.device
        pre = hessian_reason(qp) if reason is None else reason
        u, sigma, lam = sol.u, sol.sigma, sol.lam
        exact = sol.exact if sol.exact is not None else torch.zeros(n, dtype=torch.bool, device=dev)
        if sol.exact is not None and sol.bound is not None:
            # fast path: an exact active-set solution has complementarity to rounding by construction,
            # and its largest absolute violation bounds every other term of the scaled check (whose
            # denominators are at least 1): no need to compute the latter
            fast = exact & (pre == 0) & fast_accepts(sol.bound, accept_tol)
            if bool(fast.all()):
                # every sample OK (fast is a new all-True tensor: the result's own exact)
                zeros = torch.zeros(n, dtype=torch.int64, device=dev)
                return sol.replace(status=zeros, reason=zeros.clone(), exact=fast)
        else:
            fast = torch.zeros(n, dtype=torch.bool, device=dev)
        excluded = (pre == EXCLUDED[0]) | (pre == EXCLUDED[1]) | (pre == EXCLUDED[2])   # no solution to certify
        capped = (pre != 0) & ~excluded                                 # ILL_CONDITIONED: at best INACCURATE
        mask = sol.mask if sol.mask is not None else torch.zeros(n, m, dtype=torch.bool, device=dev)
        if bool(fast.any()):
            # the scaled check only where the fast path does not decide (a sample's residual is its
            # own: the same numbers as checking the whole batch, at the cost of the few slow ones)
            slow = (~fast).nonzero().squeeze(-1)
            residual = sol.residual.clone()
            residual[slow] = kkt_residual(qp.select(slow), u[slow], sigma[slow], lam[slow])
        else:
            residual = kkt_residual(qp, u, sigma, lam)
        finite = torch.isfinite(residual)
        need = ~(exact & (residual <= accept_tol)) & finite & ~excluded
        if bool(need.any()):
            j = need.nonzero().squeeze(-1)
            sub = qp.select(j)
            uu, ss, ll, m0, certified, res = _exact_near(sub, u[j], sigma[j], lam[j], accept_tol)
            # the exact point replaces the backend's only where that one does not pass: a passing
            # point keeps its values and duals (on a degenerate set optimal duals are not unique),
            # and only its differentiation uses the (reduced) set found here
            take = certified & (residual[j] > accept_tol)
            if bool(certified.any()):
                exact, mask = exact.clone(), mask.clone()
                c = j[certified]
                exact[c], mask[c] = True, m0[certified]
            if bool(take.any()):
                t = j[take]
                u, sigma, lam, residual = u.clone(), sigma.clone(), lam.clone(), residual.clone()
                u[t], sigma[t], lam[t], residual[t] = uu[take], ss[take], ll[take], res[take]
        passing = residual <= accept_tol
        ok = exact & passing & (pre == 0) & finite
        was_failed = sol.status == int(SolveStatus.FAILED)
        failed = excluded | ~finite | (was_failed & ~passing)
        R = FailureReason
        rs = torch.full((n,), int(R.DEGENERATE), dtype=torch.int64, device=dev)
        rs = torch.where(~passing, torch.full_like(rs, int(R.KKT_VIOLATED)), rs)
        rs = torch.where(was_failed & ~passing, torch.full_like(rs, int(R.SOLVER_FAILED)), rs)
        rs = torch.where(~finite, torch.full_like(rs, int(R.SOLVER_FAILED)), rs)
        if not bool(finite.all()):
            rs = torch.where(~finite & ~data_finite(qp), torch.full_like(rs, int(R.NOT_FINITE)), rs)
        rs = torch.where(excluded | (capped & ~failed), pre.to(torch.int64), rs)
        rs = torch.where(ok, torch.zeros_like(rs), rs)
        status = torch.where(ok, torch.full_like(rs, int(SolveStatus.OK)),
                             torch.where(failed, torch.full_like(rs, int(SolveStatus.FAILED)),
                                         torch.full_like(rs, int(SolveStatus.INACCURATE))))
        return sol.replace(u=u, sigma=sigma, lam=lam, residual=residual, status=status, reason=rs,
                           mask=mask, exact=exact & ok)


def _gated(qp: MPCQP, keep: Tensor) -> MPCQP:
    """The QP with autograd cut for the samples not in ``keep``: their gradients are exactly zero,
    whatever (NaN, inf) a backward through their part of a solve computes."""
    if bool(keep.all()):
        return qp
    k1, k2 = keep.view(-1, 1), keep.view(-1, 1, 1)

    def g(t, k):
        return torch.where(k, t, t.detach()) if t.requires_grad else t
    return _dc_replace(qp, H=g(qp.H, k2), q=g(qp.q, k1), w=g(qp.w, k1), T=g(qp.T, k2), hu=g(qp.hu, k1),
                       hl=g(qp.hl, k1))


def polish(qp: MPCQP, sol: QPSolution, tol: Optional[float] = None, accept_tol: float = 1e-6) -> QPSolution:
    """The solution re-solved on its certified active set with autograd on: differentiable in ``qp``'s tensors.

    Only OK samples are differentiated: each is re-solved on the well-posed active set that
    :func:`certify` found for it (constant rows sitting on their bound in the half mode of
    :func:`normalise`, so that the derivative there is the mean of the one-sided ones, as
    :func:`canonical_duals` makes it for the Lagrangian route; where that system does not reproduce
    the point, on certify's own one-sided system); this reproduces the point to rounding (where that
    rounding alone crosses ``accept_tol``, certify's point is kept with the re-solve's derivative) and
    its derivative is the implicit-function derivative of the QP's solution map. Every other
    sample keeps its point without a gradient path (its gradients are exactly zero, never NaN), and
    the status is not changed: the same inputs give the same status with and without autograd. A
    solution that was not certified yet (``sol.exact`` None) is certified first. ``tol`` is unused
    (kept for compatibility).
    """
    if sol.exact is None or sol.reason is None or sol.mask is None:
        sol = certify(qp, sol, accept_tol)
    ok = sol.status == int(SolveStatus.OK)
    with torch.no_grad():
        base = torch.where(ok.unsqueeze(-1), sol.mask, torch.zeros_like(sol.mask))
        mask = normalise(qp, base, half_constant=True)
    gated = _gated(qp, ok)
    u, sigma, lam, solved, well = solve_reduced(gated, mask, half=True)
    residual = kkt_residual(qp, u.detach(), sigma.detach(), lam.detach())
    good = ok & solved & well & (residual <= RESOLVE_TOL)
    retry = ok & ~good
    if bool(retry.any()):
        # the half mode's system (a constant row on its bound) can sit on the other side of the
        # conditioning threshold than the one-sided system certify judged: near that edge the two
        # round apart from one LAPACK build to the next. Those samples are differentiated on certify's
        # own system instead (a one-sided derivative there)
        with torch.no_grad():
            one_sided = normalise(qp, base)
        u2, sigma2, lam2, solved2, well2 = solve_reduced(gated, one_sided)
        res2 = kkt_residual(qp, u2.detach(), sigma2.detach(), lam2.detach())
        fix = retry & solved2 & well2 & (res2 <= RESOLVE_TOL)
        f = fix.unsqueeze(-1)
        u, sigma, lam = torch.where(f, u2, u), torch.where(f, sigma2, sigma), torch.where(f, lam2, lam)
        residual = torch.where(fix, res2, residual)
        good = good | fix
    # the re-solved point where it passes accept_tol (it is then at least as exact); where only the
    # rounding of one more solve on an ill-conditioned system pushed it past accept_tol, certify's
    # point with the re-solve's derivative: the status is decided once, with and without autograd
    passes = good & (residual <= accept_tol)
    kept = (good & ~passes).unsqueeze(-1)
    k = good.unsqueeze(-1)
    u = torch.where(kept, sol.u.detach() + (u - u.detach()), torch.where(k, u, sol.u.detach()))
    sigma = torch.where(kept, sol.sigma.detach() + (sigma - sigma.detach()), torch.where(k, sigma, sol.sigma.detach()))
    lam = torch.where(k, lam, sol.lam).detach().clamp(min=0.0)
    residual = torch.where(passes, residual, sol.residual)
    lost = ok & ~good          # no well-posed system reproduces the point: its derivative is not known
    status = torch.where(lost, torch.full_like(sol.status, int(SolveStatus.INACCURATE)), sol.status)
    reason = torch.where(lost, torch.full_like(sol.reason, int(FailureReason.DEGENERATE)), sol.reason)
    return sol.replace(u=u, sigma=sigma, lam=lam, residual=residual, status=status, reason=reason)


def canonical_duals(qp: MPCQP, sol: QPSolution, tol: float = BOUND_TOL) -> QPSolution:
    """Fix the one free choice among optimal duals: constant state rows that sit on their bound.

    A state row whose T row is zero (x_0 = s, and x_1 in Q(s, a)) is a constant. When it sits on its
    bound (``|h| <= tol``), its bound row and its slack's nonnegativity row coincide, and any split
    of their total dual (w_j) between the two is optimal. The value is then not differentiable in
    the bound offsets x_lb / x_ub (one-sided derivatives 0 and w_j); this happens by construction in
    Q(s, pi(s)), where the action that held x_1 on its bound makes x_1 a constant. Every backend
    returns the mean of the two one-sided derivatives: the total is split equally, which is where an
    interior point's central path converges. Values and primal solutions are unchanged.
    """
    lam = canonical_lam(qp, sol.lam, tol)          # differentiable (a native backward flows through it)
    return sol if lam is sol.lam else sol.replace(lam=lam)
