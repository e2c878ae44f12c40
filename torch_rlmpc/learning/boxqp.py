"""The bounded parameter step: a strategy's step projected onto the parameter bounds in the
Gauss-Newton metric, a batched box-constrained QP.

Given a strategy's unconstrained step ``d0`` and a positive definite metric ``M``, the bounded step
is the solution of ::

    min_d  1/2 (d - d0)' M (d - d0)    s.t.  lower - theta <= d <= upper - theta.

With the RL metric ``M = (J_Q' J_Q + lambda_Q I) / alpha`` and ``d0 = alpha dQ`` this is exactly the
box-constrained Newton step ``min 1/2 d' H d - alpha g' d`` of RL-MPC libraries with parameter bounds
(mpcrl); the trainer uses the sum of the RL and the SYSID metrics (:func:`step_metric`), so that an
entry stopped at its bound moves the others the way the Gauss-Newton model of both losses says
(a clamp would leave them where the unbounded step put them). For ``M = I`` it is the clamp.

The QP is solved by the primal-dual active-set rule (Hintermueller, Ito and Kunisch, SIAM J. Optim.
13(3), 2002) on the bounds, a few exact batched solves of the free block. That rule can cycle when M
is far from an M-matrix; a run whose active set has not settled after ``max_iter`` solves is finished
by the primal active-set method (Nocedal and Wright, Numerical Optimization, algorithm 16.3: feasible
iterates, one bound added or dropped per iteration, finite termination for a positive definite M),
one run at a time; only if that too does not finish does the run get the clamp of ``d0`` (counted by
the caller).
"""
from __future__ import annotations

from typing import Tuple

import torch
from torch import Tensor


def step_metric(J_Q: Tensor, J_f: Tensor, alpha: float, beta: float, lambda_q: float, lambda_f: float) -> Tensor:
    """``(J_Q' J_Q + lambda_Q I) / alpha + (J_f' J_f + lambda_f I) / beta`` (a term with a zero step
    length left out; the identity when both are zero): ``J_Q (R, B, p)``, ``J_f (R, M, p) -> (R, p, p)``."""
    p = J_Q.shape[-1]
    eye = torch.eye(p, dtype=J_Q.dtype, device=J_Q.device)
    M = torch.zeros(J_Q.shape[0], p, p, dtype=J_Q.dtype, device=J_Q.device)
    for J, lam, step in ((J_Q, lambda_q, alpha), (J_f, lambda_f, beta)):
        if step > 0:
            M = M + (J.transpose(-1, -2) @ J + lam * eye) / step
    return M if (alpha > 0 or beta > 0) else M + eye


def box_qp(d0: Tensor, M: Tensor, lo: Tensor, hi: Tensor, max_iter: int = 20, c: float = 1.0) -> Tuple[Tensor, Tensor]:
    """Solve ``min 1/2 (d - d0)' M (d - d0)`` s.t. ``lo <= d <= hi`` for R problems at once.

    Args:
        d0: ``(R, p)`` unconstrained steps; M: ``(R, p, p)`` symmetric positive definite metrics;
        lo, hi: ``(R, p)`` bounds with ``lo <= hi`` (``-inf`` / ``inf`` where unbounded).
        max_iter: active-set solves before a run falls back to the clamp; c: the rule's constant.
    Returns:
        ``(d (R, p), solved (R,) bool)``: the minimiser where ``solved`` (KKT conditions hold on a
        settled active set), else the clamp of ``d0`` to the box. ``d`` always lies in the box.
    """
    clamp = torch.maximum(torch.minimum(d0, hi), lo)
    need = (clamp != d0).any(-1)
    d, solved = clamp.clone(), torch.ones(d0.shape[0], dtype=torch.bool, device=d0.device)
    if not bool(need.any()):
        return d, solved
    idx = torch.nonzero(need).squeeze(-1)
    z0, H, l, u = d0[idx], M[idx], lo[idx], hi[idx]
    g = (H @ z0.unsqueeze(-1)).squeeze(-1)               # the objective is 1/2 d'Hd - g'd (+ const)
    at_lo, at_hi = z0 < l, (z0 > u) & ~(z0 < l)
    done = torch.zeros(idx.shape[0], dtype=torch.bool, device=d0.device)
    z = clamp[idx].clone()
    eye = torch.eye(H.shape[-1], dtype=H.dtype, device=H.device)
    for _ in range(max_iter):
        act = at_lo | at_hi
        fixed = torch.where(at_lo, l, torch.where(at_hi, u, torch.zeros_like(l)))
        free = ~act
        both = free.unsqueeze(-1) & free.unsqueeze(-2)
        K = torch.where(both, H, torch.zeros_like(H)) + eye * act.unsqueeze(-1).to(H.dtype)
        rhs = torch.where(free, g - (H @ fixed.unsqueeze(-1)).squeeze(-1), fixed)
        sol, info = torch.linalg.solve_ex(K, rhs.unsqueeze(-1))
        sol = sol.squeeze(-1)
        grad = (H @ sol.unsqueeze(-1)).squeeze(-1) - g
        lam_lo = torch.where(at_lo, grad, torch.zeros_like(grad))      # >= 0 at a lower bound
        lam_hi = torch.where(at_hi, -grad, torch.zeros_like(grad))     # >= 0 at an upper bound
        new_lo = lam_lo + c * (l - sol) > 0
        new_hi = (lam_hi + c * (sol - u) > 0) & ~new_lo
        settled = (new_lo == at_lo).all(-1) & (new_hi == at_hi).all(-1) & (info == 0)
        fresh = settled & ~done
        z = torch.where(fresh.unsqueeze(-1), sol, z)
        done |= settled
        if bool(done.all()):
            break
        at_lo = torch.where(done.unsqueeze(-1), at_lo, new_lo)
        at_hi = torch.where(done.unsqueeze(-1), at_hi, new_hi)
    for k in torch.nonzero(~done).flatten().tolist():    # cycled: the primal active set, this run alone
        zk, ok = primal_active_set(z0[k], H[k], l[k], u[k])
        if ok:
            z[k], done[k] = zk, True
    d[idx] = torch.maximum(torch.minimum(z, u), l)       # rounding only: a settled point is in the box
    solved[idx] = done
    return d, solved


def primal_active_set(d0: Tensor, M: Tensor, lo: Tensor, hi: Tensor, max_iter: int = 200) -> Tuple[Tensor, bool]:
    """``min 1/2 (d - d0)' M (d - d0)`` s.t. ``lo <= d <= hi`` for one problem (``(p,)``, ``(p, p)``) by
    the primal active-set method from the clamp of ``d0``; returns ``(d (p,), converged)``."""
    x = torch.maximum(torch.minimum(d0, hi), lo).clone()
    at_lo, at_hi = x == lo, (x == hi) & (x != lo)
    scale = 1.0 + float(torch.linalg.norm(M @ d0))
    for _ in range(max_iter):
        free = ~(at_lo | at_hi)
        grad = M @ (x - d0)
        step = torch.zeros_like(x)
        if bool(free.any()):
            f = torch.nonzero(free).flatten()
            step[f] = torch.linalg.solve(M[f][:, f], -grad[f])
        if float(torch.linalg.norm(step)) <= 1e-13 * (1.0 + float(torch.linalg.norm(x))):
            lam = torch.where(at_lo, grad, torch.where(at_hi, -grad, torch.full_like(grad, float("inf"))))
            j = int(torch.argmin(lam))
            if float(lam[j]) >= -1e-12 * scale:
                return x, True                          # KKT: every active bound's multiplier >= 0
            at_lo[j], at_hi[j] = False, False           # drop the most negative one
            continue
        with torch.no_grad():
            to_lo = torch.where(free & (step < 0) & torch.isfinite(lo), (lo - x) / step, torch.full_like(x, float("inf")))
            to_hi = torch.where(free & (step > 0) & torch.isfinite(hi), (hi - x) / step, torch.full_like(x, float("inf")))
        a_lo, j_lo = torch.min(to_lo, 0)
        a_hi, j_hi = torch.min(to_hi, 0)
        alpha = min(1.0, float(a_lo), float(a_hi))
        x = x + alpha * step
        if alpha < 1.0:                                 # a blocking bound joins the active set
            if float(a_lo) <= float(a_hi):
                x[j_lo], at_lo[j_lo] = lo[j_lo], True
            else:
                x[j_hi], at_hi[j_hi] = hi[j_hi], True
    return x, False
