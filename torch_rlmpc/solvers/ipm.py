"""A batched Mehrotra predictor-corrector interior point for the structured MPC QP (no autograd).

Newton systems ``(H_z + G' D G) dz = r`` with ``D = lam / s``: the sigma block of the normal matrix is
diagonal (``rho + d_up + d_lo + d_nn``) and is eliminated in closed form, leaving the ``(n_u x n_u)``
matrix ``H + T' diag(d_up + d_lo - (d_lo - d_up)^2 / delta) T + diag(d_bu + d_bl)``, positive definite
whenever H is: one small Cholesky per iteration instead of a KKT system of all rows. Samples that
converged are frozen, so a sample's iterates do not depend on the rest of the batch. Absent rows
(infinite bounds) keep ``lam = 0`` and a unit slack, so they never enter the Newton systems.
"""
from __future__ import annotations

import torch
from torch import Tensor

from torch_rlmpc.qp.kkt import QPSolution, active_mask, normalise, relative_residual, solve_reduced, status_of
from torch_rlmpc.qp.condensed import MPCQP


def refine_on_active_set(qp: MPCQP, u: Tensor, sigma: Tensor, lam: Tensor, residual: Tensor,
                         with_mask: bool = False):
    """Re-solve exactly on the active set of a primal-dual point; keep it where the KKT residual drops.

    ``u (n, n_u)``, ``sigma (n, m2)``, ``lam (n, m)``; ``residual (n,)`` and the result's residual are
    :func:`~torch_rlmpc.qp.kkt.relative_residual` values.
    Returns ``(u, sigma, lam, residual)`` (new tensors, same shapes), and with ``with_mask`` also
    ``(mask (n, m), exact (n,))``: the active set and where the kept point is its well-posed exact solution.
    """
    with torch.no_grad():
        mask = normalise(qp, active_mask(qp, u, sigma, lam))
        uu, ss, ll, ok, well = solve_reduced(qp, mask)
        res = relative_residual(qp, uu, ss, ll)
        better = ok & (res < residual)
        b = better.unsqueeze(-1)
        out = (torch.where(b, uu, u), torch.where(b, ss, sigma), torch.where(b, ll, lam),
               torch.where(better, res, residual))
        return out + (mask, better & well) if with_mask else out


def _max_step(v: Tensor, dv: Tensor) -> Tensor:
    """Largest alpha in [0, 1] with v + alpha dv >= 0, per sample: ``(n,)``."""
    # where dv >= 0 the denominator is clamped to a tiny number and the ratio is huge (v >= 0);
    # this avoids torch.where on (n, m) tensors, which is ten times slower than arithmetic here
    return (v / (-dv).clamp(min=1e-300)).amin(-1).clamp(max=1.0)


def _row_mask(qp: MPCQP):
    """``mask(v)``: v with the absent rows zeroed (the identity when every row exists)."""
    masked = not qp.all_valid
    vm = qp.valid.to(qp.H.dtype)                                   # (m,) 1 on rows that exist

    def mask(v):
        return v * vm if masked else v
    return mask


def _factor(qp: MPCQP, D: Tensor):
    """The reduced normal matrix's Cholesky factor at ``D = lam / s``: ``(L, info, delta, e)``."""
    L_u, H, T, rho = qp.layout, qp.H, qp.T, qp.rho
    dup, dlo, dnn, dbu, dbl = D[:, L_u.up], D[:, L_u.lo], D[:, L_u.nn], D[:, L_u.bu], D[:, L_u.bl]
    delta = rho + dup + dlo + dnn
    e = dlo - dup
    diag_rows = dup + dlo - e * e / delta
    K = H + T.transpose(-1, -2) @ (diag_rows.unsqueeze(-1) * T) + torch.diag_embed(dbu + dbl)
    L, info = torch.linalg.cholesky_ex(K)
    return L, info, delta, e


def _newton(qp: MPCQP, L: Tensor, delta: Tensor, e: Tensor, r_u: Tensor, r_s: Tensor):
    """``(du, dsigma)`` of the Newton system, the sigma block eliminated in closed form."""
    T = qp.T
    rhs = r_u - ((e * r_s / delta).unsqueeze(-2) @ T).squeeze(-2)
    du = torch.cholesky_solve(rhs.unsqueeze(-1), L).squeeze(-1)
    ds = (r_s - e * (T @ du.unsqueeze(-1)).squeeze(-1)) / delta
    return du, ds


def _start(qp: MPCQP, h: Tensor, mask):
    """The starting iterate ``(u, sigma, s, lam)``: strictly feasible, then centred by one affine step."""
    n, nu = qp.n, qp.nu
    H, q, w, rho, T = qp.H, qp.q, qp.w, qp.rho, qp.T
    masked = not qp.all_valid
    # strictly feasible start: u at the middle of its box, sigma large enough, lam = 1
    u = (0.5 * (qp.lb + qp.ub)).expand(n, nu).clone()
    Tu = (T @ u.unsqueeze(-1)).squeeze(-1)
    hu = qp.hu if not masked else torch.where(qp.has_up, qp.hu, Tu)
    hl = qp.hl if not masked else torch.where(qp.has_lo, qp.hl, -Tu)
    sigma = torch.maximum(torch.maximum(Tu - hu, -Tu - hl), torch.zeros_like(qp.hu)) + 1.0
    s = h - qp.G_times(u, sigma)
    if masked:
        s = torch.where(qp.valid, s, torch.ones_like(s))
    lam = mask(torch.ones_like(s))
    # Mehrotra-style start (Nocedal & Wright, sec. 16.6): one affine step from the feasible
    # point, then s, lam = max(1, |s + ds|), max(1, |lam + dlam|), which centres the iterate on
    # the problem's own dual scale
    gu, gs = qp.GT_times(lam)
    D = lam / s
    L, info, delta, e = _factor(qp, D)
    tu, ts = qp.GT_times(-lam)
    du, dsg = _newton(qp, L, delta, e, -((H @ u.unsqueeze(-1)).squeeze(-1) + q + gu) - tu,
                      -(rho * sigma + w + gs) - ts)
    ds = mask(-qp.G_times(du, dsg))
    dlam = -lam - lam * ds / s
    ok0 = (info == 0)[:, None]
    u = torch.where(ok0, u + du, u)
    sigma = torch.where(ok0, sigma + dsg, sigma)
    s = torch.where(ok0, (s + ds).abs().clamp(min=1.0), s)
    lam = mask(torch.where(ok0, (lam + dlam).abs().clamp(min=1.0), lam))
    return u, sigma, s, lam


def _residuals(qp: MPCQP, h: Tensor, scale_dp: Tensor, m: int, mask, u, sigma, s, lam):
    """The KKT residuals ``(rd_u, rd_s, rp, mu)`` and the relative residual of the convergence test."""
    n, m2, H, q, w, rho = qp.n, qp.m2, qp.H, qp.q, qp.w, qp.rho
    gu, gs = qp.GT_times(lam)
    rd_u = (H @ u.unsqueeze(-1)).squeeze(-1) + q + gu
    rd_s = rho * sigma + w + gs
    rp = mask(qp.G_times(u, sigma) + s - h)
    mu = (s * lam).sum(-1) / m
    scale = scale_dp + lam.abs().amax(-1)
    res = torch.maximum(torch.maximum(rd_u.abs().amax(-1), rd_s.abs().amax(-1) if m2 else rd_s.new_zeros(n)),
                        torch.maximum(rp.abs().amax(-1), mu * m)) / scale
    return rd_u, rd_s, rp, mu, res


def _direction(qp: MPCQP, mask, lift, m: int, L, delta, e, D, rd_u, rd_s, rp, mu, s, lam):
    """The Mehrotra predictor-corrector direction ``(du, dsigma, ds, dlam)``."""
    # predictor (affine scaling): rc = s * lam
    t = D * rp - lam
    tu, ts = qp.GT_times(t)
    du, dsg = _newton(qp, L, delta, e, -rd_u - tu, -rd_s - ts)
    ds = mask(-rp - qp.G_times(du, dsg))
    dlam = -lam - lam * ds / s
    a_aff = torch.minimum(_max_step(s, ds), _max_step(lam + lift, dlam))
    mu_aff = ((s + a_aff[:, None] * ds) * (lam + a_aff[:, None] * dlam)).sum(-1) / m
    sig = (mu_aff / mu).clamp(min=0.0, max=1.0) ** 3
    # corrector
    rc = mask(s * lam + ds * dlam - (sig * mu)[:, None])
    t = D * rp - rc / s
    tu, ts = qp.GT_times(t)
    du, dsg = _newton(qp, L, delta, e, -rd_u - tu, -rd_s - ts)
    ds = mask(-rp - qp.G_times(du, dsg))
    dlam = -(rc + lam * ds) / s
    return du, dsg, ds, dlam


def _step_length(s, ds, lam, dlam, lift, moving: Tensor) -> Tensor:
    """``(n, 1)`` the fraction-to-the-boundary step (0 for samples that do not move)."""
    alpha = 0.99 * torch.minimum(_max_step(s, ds), _max_step(lam + lift, dlam))
    alpha = torch.where(moving, alpha.clamp(max=1.0), torch.zeros_like(alpha))
    return alpha[:, None]


def solve_ipm(qp: MPCQP, tol: float = 1e-12, accept_tol: float = 1e-6, max_iter: int = 60,
              refine: bool = True) -> QPSolution:
    """Solve a batch of structured QPs by the interior point.

    Args:
        qp: n QPs.
        tol: stopping tolerance (relative KKT residual, as in :func:`~torch_rlmpc.qp.kkt.kkt_residual`).
        accept_tol: relative KKT residual above which a solution is flagged INACCURATE.
        max_iter: iterations at most.
        refine: re-solve exactly on the detected active set where that lowers the KKT residual
            (turns ~1e-12 accuracy into rounding).
    """
    with torch.no_grad():
        n, nu, m2 = qp.n, qp.nu, qp.m2
        q, w = qp.q, qp.w
        h = qp.h()
        dt, dev = qp.H.dtype, qp.H.device
        masked = not qp.all_valid
        vm = qp.valid.to(dt)                                       # (m,) 1 on rows that exist
        m = max(int(qp.valid.sum()), 1)
        mask_rows = _row_mask(qp)
        # absent rows keep lam = 0 and dlam = 0: lift them to 1 in the step-length ratio so that
        # they never limit the step (0 / 0 would stop every iteration)
        lift = (1.0 - vm) if masked else 0.0
        u, sigma, s, lam = _start(qp, h, mask_rows)
        scale_dp = (1.0 + torch.maximum(q.abs().amax(-1), w.abs().amax(-1) if m2 else w.new_zeros(n))
                    + mask_rows(h).abs().amax(-1))
        active = torch.ones(n, dtype=torch.bool, device=dev)
        stalled = torch.zeros(n, dtype=torch.bool, device=dev)
        iters = 0
        for it in range(int(max_iter)):
            rd_u, rd_s, rp, mu, res = _residuals(qp, h, scale_dp, m, mask_rows, u, sigma, s, lam)
            done = res <= tol
            active = active & ~done & ~stalled
            if not bool(active.any()):
                break
            iters = it + 1
            D = lam / s
            L, info, delta, e = _factor(qp, D)
            bad = info > 0
            if bool(bad.any()):
                # a sample whose normal matrix cannot be factorised stops here; its final KKT check
                # decides whether it is usable (near convergence D = lam/s overflows harmlessly)
                stalled = stalled | (bad & active)
                eye = torch.eye(nu, dtype=dt, device=dev)
                L = torch.where(bad.view(n, 1, 1), eye.expand(n, nu, nu), L)
            du, dsg, ds, dlam = _direction(qp, mask_rows, lift, m, L, delta, e, D, rd_u, rd_s, rp, mu, s, lam)
            a = _step_length(s, ds, lam, dlam, lift, active & ~stalled)
            u = u + a * du
            sigma = sigma + a * dsg
            s = s + a * ds
            lam = lam + a * dlam
        residual = relative_residual(qp, u, sigma, lam)
        mask = exact = None
        if refine:
            u, sigma, lam, residual, mask, exact = refine_on_active_set(qp, u, sigma, lam, residual, with_mask=True)
        # a factorisation failure far from a solution (e.g. an indefinite Hessian) is a failure
        status = status_of(residual, accept_tol, stalled & (residual > accept_tol))
        return QPSolution(u=u, sigma=sigma, lam=lam, status=status, residual=residual, iterations=iters,
                          mask=mask, exact=exact)
