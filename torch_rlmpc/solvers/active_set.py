"""A batched, warm-startable primal-dual active-set method for the structured MPC QP (no autograd).

Backend ``"active"``. Each iteration solves the QP *exactly* on a guessed active set
(:func:`torch_rlmpc.qp.kkt.solve_on_active_set`), then checks the full KKT conditions of the original
QP; a sample whose check passes is finished, with the exact solution (to rounding). Otherwise its
active set is updated by the primal-dual active-set rule (Hintermueller, Ito and Kunisch, SIAM J.
Optim. 13(3), 2002)::

    active_i  <=>  lam_i + c (G z - h)_i > 0

and it is solved again. Samples that have not passed after ``max_iter`` iterations (the rule can
cycle on ill-conditioned problems) get DAQP's active set (its C solver, one QP at a time), then the
same exact solve and check; what still fails goes to the interior point
(:func:`torch_rlmpc.solvers.ipm.solve_ipm`). So it is as robust as the interior point and never returns an
unverified point.

Why it is fast in the learning loop: the active set barely changes from one solve to the next (the
policy at s_t vs s_{t-1}; Q(s_t, a_t) vs the policy solve that chose a_t), so a warm start from the
previous active set usually passes the check after one solve instead of ~20 interior point
iterations. Cold, it starts from the unconstrained solution and typically needs a few iterations.
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

from torch_rlmpc.solvers.daqp_backend import daqp_active_sets
from torch_rlmpc.solvers.ipm import solve_ipm
from torch_rlmpc.qp.kkt import (QPSolution, SolveStatus, normalise, pdas_mask, relative_parts, relative_residual,
                                solve_reduced, status_of)
from torch_rlmpc.qp.condensed import MPCQP
from torch_rlmpc.validation import check_warm_start


def solve_active(qp: MPCQP, tol: float = 1e-12, accept_tol: float = 1e-6, max_iter: int = 3, c: float = 1.0,
                 use_daqp: bool = True, ipm_max_iter: int = 60, warm_start: Optional[Tensor] = None) -> QPSolution:
    """Batched primal-dual active-set solve with DAQP and interior point fallbacks.

    Args:
        qp: n structured QPs.
        tol: a point is accepted when its relative KKT residual is at most ``tol``.
        accept_tol: residual above which the fallback's solution is flagged INACCURATE.
        max_iter: active-set iterations before a sample goes to the fallbacks.
        c: the constant of the primal-dual active-set rule.
        use_daqp: try DAQP's active set before the interior point.
        ipm_max_iter: iterations of the interior point fallback.
        warm_start: optional ``(n, m)`` bool guess of the active set (e.g. ``MPCResult.active`` of
            a previous solve); None starts from the unconstrained solution.
    Returns:
        :class:`~torch_rlmpc.qp.kkt.QPSolution` whose ``fallback (n,)`` marks the samples solved by the
        interior point.
    """
    with torch.no_grad():
        n, m, nu, m2 = qp.n, qp.m, qp.nu, qp.m2
        dt, dev = qp.H.dtype, qp.H.device
        if warm_start is None:
            mask = torch.zeros(n, m, dtype=torch.bool, device=dev)
        else:
            check_warm_start(qp.n, qp.m, warm_start)
            mask = warm_start.to(device=dev, dtype=torch.bool)
        mask = normalise(qp, mask)
        u = torch.zeros(n, nu, dtype=dt, device=dev)
        sigma = torch.zeros(n, m2, dtype=dt, device=dev)
        lam = torch.zeros(n, m, dtype=dt, device=dev)
        residual = torch.full((n,), float("inf"), dtype=dt, device=dev)
        solved = torch.zeros(n, dtype=torch.bool, device=dev)
        solved_on = torch.zeros(n, m, dtype=torch.bool, device=dev)      # the active set of each solved sample
        exact = torch.zeros(n, dtype=torch.bool, device=dev)             # ... and whether it is well-posed
        bound = torch.full((n,), float("inf"), dtype=dt, device=dev)     # ... and its largest KKT violation
        idx = torch.arange(n, device=dev)
        sub = qp
        iters = 0
        for it in range(int(max_iter)):
            iters = it + 1
            uu, ss, ll, ok, fac = solve_reduced(sub, mask, check=False)
            res, num, slack = relative_parts(sub, uu, ss, ll)
            passed = ok & (res <= tol)
            if bool(passed.any()):
                j = idx[passed]
                u[j], sigma[j], lam[j], residual[j], bound[j] = uu[passed], ss[passed], ll[passed], res[passed], num[passed]
                solved[j], solved_on[j], exact[j] = True, mask[passed], fac.well(passed)[passed]
            go_on = ok & ~passed
            if not bool(go_on.any()):
                break
            if not bool(go_on.all()):
                sub, uu, ss, ll, idx = sub.select(go_on), uu[go_on], ss[go_on], ll[go_on], idx[go_on]
                slack = slack[go_on]
            mask = pdas_mask(sub, uu, ss, ll, float(c), slack)
        rest = ~solved
        if bool(rest.any()) and use_daqp:
            # stragglers (the active-set rule cycles on some ill-conditioned problems): DAQP's dual
            # active set, then the exact solve on the set it found and the check
            j = rest.nonzero().squeeze(-1)
            sub = qp.select(j)
            guess, found = daqp_active_sets(sub)
            if bool(found.any()):
                guess = normalise(sub, guess)
                uu, ss, ll, ok, fac = solve_reduced(sub, guess, check=False)
                res, num = relative_residual(sub, uu, ss, ll, with_bound=True)
                passed = found & ok & (res <= tol)
                k = j[passed]
                u[k], sigma[k], lam[k], residual[k], bound[k] = uu[passed], ss[passed], ll[passed], res[passed], num[passed]
                solved[k], solved_on[k], exact[k] = True, guess[passed], fac.well(passed)[passed]
        fallback = ~solved
        failed = None
        if bool(fallback.any()):
            j = fallback.nonzero().squeeze(-1)
            sol_f = solve_ipm(qp.select(j), tol=tol, accept_tol=accept_tol, max_iter=ipm_max_iter)
            u[j], sigma[j], lam[j], residual[j] = sol_f.u, sol_f.sigma, sol_f.lam, sol_f.residual
            solved_on[j], exact[j], bound[j] = sol_f.mask, sol_f.exact, float("inf")
            failed = torch.zeros(n, dtype=torch.bool, device=dev)
            failed[j] = sol_f.status == int(SolveStatus.FAILED)
        return QPSolution(u=u, sigma=sigma, lam=lam, status=status_of(residual, accept_tol, failed),
                          residual=residual, iterations=iters, fallback=fallback, mask=solved_on, exact=exact,
                          bound=bound)
