"""QP backends behind one interface: primal solution, duals and a per-sample status.

Every backend solves the structured QP of :class:`torch_rlmpc.qp.MPCQP` for the whole batch at once
and returns a :class:`QPSolution`. Backends:

- ``"active"`` (the default): a batched primal-dual active-set method in torch that solves each QP
  exactly on a guessed active set and checks the KKT conditions; warm-started from a previous active
  set it usually finishes in one solve. Problems it does not finish go to DAQP's active set, then to
  the ``"ipm"`` (see :mod:`torch_rlmpc.active_set`).
- ``"ipm"``: a batched Mehrotra predictor-corrector interior point written in torch. Its Newton
  systems exploit the MPC's structure: the slack variables enter the normal matrix through a diagonal
  block, which is eliminated in closed form, so each iteration factorises one ``(nu x nu)`` matrix
  (nu = N inputs) instead of qpth's ``(m + neq)``-sized systems.
- ``"qpth"``: qpth's batched PDIPM on the dense form (the differentiable layer of the OptNet paper).
- ``"daqp"``: DAQP, a compiled dual active-set solver for embedded MPC, looped over the batch (the
  speed reference of the benchmark), re-solved exactly on its active set.

Both return duals. Differentiating the solution (when autograd needs it) goes through
:func:`polish`: one Newton solve of the KKT system restricted to the detected active set, written in
differentiable torch operations. At a nondegenerate solution this reproduces the solution to machine
precision and its derivative is the implicit-function derivative of the QP's solution map. The
``qpth`` backend can instead back-propagate through qpth's own backward (``differentiate="native"``).

Every solution is checked through its KKT residuals (:func:`kkt_residual`); a sample whose residual
exceeds the tolerance, or that has non-finite entries, gets a non-zero status.
"""
from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass
from enum import IntEnum
from typing import Callable, Dict, Optional

import torch
from torch import Tensor

from .qp import MPCQP


class SolveStatus(IntEnum):
    """Per-sample status of a solve."""

    OK = 0
    """KKT residual within tolerance."""
    INACCURATE = 1
    """Finite solution whose KKT residual exceeds the tolerance."""
    FAILED = 2
    """Non-finite solution or a failed factorisation."""


@dataclass
class SolverSettings:
    """Settings shared by the backends."""

    tol: float = 1e-12
    """Interior point stopping tolerance (relative KKT residual, as in :func:`kkt_residual`)."""
    max_iter: int = 60
    """Maximum interior point iterations."""
    accept_tol: float = 1e-6
    """Relative KKT residual above which a solution is flagged INACCURATE."""
    qpth_eps: float = 1e-8
    """qpth's eps (its default 1e-12 is never reached; 1e-8 gives the same accuracy)."""
    qpth_max_iter: int = 25
    """qpth's maxIter."""
    active_max_iter: int = 3
    """Backend ``"active"``: active-set iterations before a sample is handed to the interior point."""
    active_c: float = 1.0
    """Backend ``"active"``: the constant c of the primal-dual active-set rule lam + c (G z - h) > 0."""
    active_daqp: bool = True
    """Backend ``"active"``: try DAQP's active set on the problems the batched iterations did not
    finish, before the interior point."""

    def __post_init__(self):
        for name in ("tol", "accept_tol", "qpth_eps", "active_c"):
            v = getattr(self, name)
            if not (v > 0):
                raise ValueError(f"SolverSettings.{name} must be > 0, got {v!r}")
        for name in ("max_iter", "qpth_max_iter", "active_max_iter"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise ValueError(f"SolverSettings.{name} must be a positive integer, got {v!r}")


@dataclass
class QPSolution:
    """Solution of a batch of structured QPs.

    Attributes:
        u: ``(n, nu)`` free inputs.
        sigma: ``(n, m2)`` slacks.
        lam: ``(n, m)`` inequality duals (row order of :class:`MPCQP`).
        status: ``(n,)`` int64, values of :class:`SolveStatus`.
        residual: ``(n,)`` relative KKT residual.
        iterations: iterations used by the backend.
        fallback: ``(n,)`` bool, samples the ``"active"`` backend handed to the interior point (None
            for the other backends).
    """

    u: Tensor
    sigma: Tensor
    lam: Tensor
    status: Tensor
    residual: Tensor
    iterations: int
    fallback: Optional[Tensor] = None


def kkt_residual(qp: MPCQP, u: Tensor, sigma: Tensor, lam: Tensor) -> Tensor:
    """Relative KKT residual of a candidate primal-dual point: ``(n,)``.

    The maximum of: stationarity ``||H z + q + G^T lam||_inf``, primal infeasibility
    ``||max(G z - h, 0)||_inf``, dual infeasibility ``||max(-lam, 0)||_inf`` and complementarity
    ``|lam^T (h - G z)|``, each divided by ``1 + ||q, w||_inf + ||h||_inf + ||lam||_inf``.
    """
    with torch.no_grad():
        gu, gs = qp.GT_times(lam)
        r_u = torch.einsum("nij,nj->ni", qp.H, u) + qp.q + gu
        r_s = qp.rho * sigma + qp.w + gs
        stat = torch.maximum(r_u.abs().amax(-1), r_s.abs().amax(-1))
        h = qp.h()
        slack = h - qp.G_times(u, sigma)
        prim = (-slack).clamp(min=0).amax(-1)
        dual = (-lam).clamp(min=0).amax(-1)
        comp = (lam * slack).sum(-1).abs()
        scale = (1.0 + torch.maximum(qp.q.abs().amax(-1), qp.w.abs().amax(-1))
                 + h.abs().amax(-1) + lam.abs().amax(-1))
        res = torch.stack([stat, prim, dual, comp], dim=-1).amax(-1) / scale
        finite = torch.isfinite(u).all(-1) & torch.isfinite(sigma).all(-1) & torch.isfinite(lam).all(-1)
        return torch.where(finite, res, torch.full_like(res, float("inf")))


def _status(residual: Tensor, accept_tol: float, failed: Optional[Tensor] = None) -> Tensor:
    st = torch.full(residual.shape, int(SolveStatus.OK), dtype=torch.int64, device=residual.device)
    st = torch.where(residual > accept_tol, torch.full_like(st, int(SolveStatus.INACCURATE)), st)
    bad = ~torch.isfinite(residual)
    if failed is not None:
        bad = bad | failed
    return torch.where(bad, torch.full_like(st, int(SolveStatus.FAILED)), st)


def _max_step(v: Tensor, dv: Tensor) -> Tensor:
    """Largest alpha in [0, 1] with v + alpha dv >= 0, per sample: ``(n,)``."""
    # where dv >= 0 the denominator is clamped to a tiny number and the ratio is huge (v >= 0);
    # this avoids torch.where on (n, m) tensors, which is ten times slower than arithmetic here
    return (v / (-dv).clamp(min=1e-300)).amin(-1).clamp(max=1.0)


def solve_ipm(qp: MPCQP, settings: SolverSettings, refine: bool = True) -> QPSolution:
    """Batched Mehrotra predictor-corrector on the structured QP (no autograd).

    With ``refine`` the result is re-solved exactly on its active set where that lowers the KKT
    residual (:func:`torch_rlmpc.active_set.refine`).

    Newton system ``(Hz + G^T D G) dz = r`` with ``D = lam / s``: the sigma block of the normal matrix
    is diagonal (``rho + d_up + d_lo + d_nn``) and is eliminated, leaving the ``(nu x nu)`` matrix
    ``H + T^T diag(d_up + d_lo - (d_lo - d_up)^2 / delta) T + diag(d_bu + d_bl)``, positive definite
    whenever H is. Samples that converged are frozen, so a sample's iterates do not depend on the
    rest of the batch.
    """
    with torch.no_grad():
        n, nu, m2 = qp.n, qp.nu, qp.m2
        H, q, w, rho, T = qp.H, qp.q, qp.w, qp.rho, qp.T
        h = qp.h()
        dt, dev = H.dtype, H.device
        # strictly feasible start: u = 0, sigma large enough, lam = 1
        u = torch.zeros(n, nu, dtype=dt, device=dev)
        sigma = torch.maximum(torch.maximum(-qp.hu, -qp.hl), torch.zeros_like(qp.hu)) + 1.0
        s = h - qp.G_times(u, sigma)
        lam = torch.ones_like(s)
        m = s.shape[-1]
        # same scaling as kkt_residual, so a converged sample passes the final check
        scale_dp = 1.0 + torch.maximum(q.abs().amax(-1), w.abs().amax(-1)) + h.abs().amax(-1)
        active = torch.ones(n, dtype=torch.bool, device=dev)
        stalled = torch.zeros(n, dtype=torch.bool, device=dev)
        iters = 0

        def split(v):
            return (v[:, :m2], v[:, m2:2 * m2], v[:, 2 * m2:3 * m2], v[:, 3 * m2:3 * m2 + nu], v[:, 3 * m2 + nu:])

        def factor(D):
            dup, dlo, dnn, dbu, dbl = split(D)
            delta = rho + dup + dlo + dnn
            e = dlo - dup
            diag_rows = dup + dlo - e * e / delta
            K = H + T.transpose(-1, -2) @ (diag_rows.unsqueeze(-1) * T) + torch.diag_embed(dbu + dbl)
            L, info = torch.linalg.cholesky_ex(K)
            return L, info, delta, e

        def newton(L, delta, e, r_u, r_s):
            rhs = r_u - ((e * r_s / delta).unsqueeze(-2) @ T).squeeze(-2)
            du = torch.cholesky_solve(rhs.unsqueeze(-1), L).squeeze(-1)
            ds = (r_s - e * (T @ du.unsqueeze(-1)).squeeze(-1)) / delta
            return du, ds

        # Mehrotra-style start (Nocedal & Wright, sec. 16.6): one affine step from the feasible
        # point, then s, lam = max(1, |s + ds|), max(1, |lam + dlam|), which centres the iterate on
        # the problem's own dual scale (duals here reach ~w = 100).
        gu, gs = qp.GT_times(lam)
        D = lam / s
        L, info, delta, e = factor(D)
        tu, ts = qp.GT_times(-lam)
        du, dsg = newton(L, delta, e, -((H @ u.unsqueeze(-1)).squeeze(-1) + q + gu) - tu,
                         -(rho * sigma + w + gs) - ts)
        ds = -qp.G_times(du, dsg)
        dlam = -lam - lam * ds / s
        ok0 = (info == 0)[:, None]
        u = torch.where(ok0, u + du, u)
        sigma = torch.where(ok0, sigma + dsg, sigma)
        s = torch.where(ok0, (s + ds).abs().clamp(min=1.0), s)
        lam = torch.where(ok0, (lam + dlam).abs().clamp(min=1.0), lam)

        for it in range(settings.max_iter):
            gu, gs = qp.GT_times(lam)
            rd_u = (H @ u.unsqueeze(-1)).squeeze(-1) + q + gu
            rd_s = rho * sigma + w + gs
            Gz = qp.G_times(u, sigma)
            rp = Gz + s - h
            mu = (s * lam).sum(-1) / m
            scale = scale_dp + lam.abs().amax(-1)
            res = torch.maximum(torch.maximum(rd_u.abs().amax(-1), rd_s.abs().amax(-1)),
                                torch.maximum(rp.abs().amax(-1), mu * m)) / scale
            done = res <= settings.tol
            active = active & ~done & ~stalled
            if not bool(active.any()):
                break
            iters = it + 1
            D = lam / s
            L, info, delta, e = factor(D)
            bad = info > 0
            if bool(bad.any()):
                # a sample whose normal matrix cannot be factorised stops here; its final KKT check
                # decides whether it is usable (near convergence D = lam/s overflows harmlessly)
                stalled = stalled | (bad & active)
                eye = torch.eye(nu, dtype=dt, device=dev)
                L = torch.where(bad.view(n, 1, 1), eye.expand(n, nu, nu), L)
            # predictor (affine scaling): rc = s * lam
            t = D * rp - lam
            tu, ts = qp.GT_times(t)
            du, dsg = newton(L, delta, e, -rd_u - tu, -rd_s - ts)
            ds = -rp - qp.G_times(du, dsg)
            dlam = -lam - lam * ds / s
            a_aff = torch.minimum(_max_step(s, ds), _max_step(lam, dlam))
            mu_aff = ((s + a_aff[:, None] * ds) * (lam + a_aff[:, None] * dlam)).sum(-1) / m
            sig = (mu_aff / mu).clamp(min=0.0, max=1.0) ** 3
            # corrector
            rc = s * lam + ds * dlam - (sig * mu)[:, None]
            t = D * rp - rc / s
            tu, ts = qp.GT_times(t)
            du, dsg = newton(L, delta, e, -rd_u - tu, -rd_s - ts)
            ds = -rp - qp.G_times(du, dsg)
            dlam = -(rc + lam * ds) / s
            alpha = 0.99 * torch.minimum(_max_step(s, ds), _max_step(lam, dlam))
            alpha = torch.where(active & ~stalled, alpha.clamp(max=1.0), torch.zeros_like(alpha))
            a = alpha[:, None]
            u = u + a * du
            sigma = sigma + a * dsg
            s = s + a * ds
            lam = lam + a * dlam
        residual = kkt_residual(qp, u, sigma, lam)
        if refine:
            # one exact solve on the detected active set turns ~1e-12 KKT accuracy into rounding
            from .active_set import refine as _refine
            u, sigma, lam, residual = _refine(qp, u, sigma, lam, residual)
        # a factorisation failure far from a solution (e.g. an indefinite Hessian) is a failure
        status = _status(residual, settings.accept_tol, stalled & (residual > settings.accept_tol))
        return QPSolution(u=u, sigma=sigma, lam=lam, status=status, residual=residual, iterations=iters)


def _qpth_modules():
    import qpth.solvers.pdipm.batch as pdipm_b  # imports cvxpy: keep it lazy
    from qpth.qp import QPFunction
    return pdipm_b, QPFunction


def solve_qpth(qp: MPCQP, settings: SolverSettings, native_grad: bool = False) -> QPSolution:
    """qpth's batched primal-dual interior point on the dense form, refined by :func:`polish`.

    With ``native_grad=True`` the returned ``u`` and ``sigma`` carry autograd through qpth's own
    backward (every tensor is expanded to the batch, which avoids qpth's batch-mean gradient of
    unbatched inputs). qpth's stdout banners are swallowed; accuracy is judged by the KKT check.
    """
    pdipm_b, QPFunction = _qpth_modules()
    Hd, qd, Gd, hd = qp.dense()
    empty = Hd.new_zeros(0)
    sink = io.StringIO()
    with contextlib.redirect_stdout(sink):
        if native_grad:
            z = QPFunction(eps=settings.qpth_eps, verbose=-1, maxIter=settings.qpth_max_iter,
                           check_Q_spd=False)(Hd, qd, Gd, hd, empty, empty)
            lam = z.grad_fn.lams.detach().clone()
        else:
            with torch.no_grad():
                Q_LU, S_LU, R = pdipm_b.pre_factor_kkt(Hd, Gd, empty)
                z, _, lam, _ = pdipm_b.forward(Hd, qd, Gd, hd, empty, empty, Q_LU, S_LU, R,
                                               settings.qpth_eps, -1, 3, settings.qpth_max_iter)
    u, sigma = qp.split(z)
    lam = lam.clamp(min=0.0)
    residual = kkt_residual(qp, u.detach(), sigma.detach(), lam)
    status = _status(residual, settings.accept_tol)
    sol = QPSolution(u=u, sigma=sigma, lam=lam, status=status, residual=residual,
                     iterations=settings.qpth_max_iter)
    if native_grad:
        return sol
    # qpth's duals are accurate to about 1e-8 relative; refine on the active set so that values and
    # Lagrangian Jacobians agree with the other backends to rounding
    with torch.no_grad():
        return polish(qp, sol, settings)


def canonical_duals(qp: MPCQP, sol: QPSolution, tol: float = 1e-9) -> QPSolution:
    """Fix the one free choice among optimal duals: constant state rows that sit on their bound.

    A state row whose T row is zero (x_0 = s, and x_1 in Q(s, a)) is a constant. When it sits on its
    bound (``|h| <= tol``), its bound row and its slack's nonnegativity row coincide, and any split
    of their total dual (w_j) between the two is optimal. The value is then not differentiable in
    the bound offsets x_lb / x_ub (one-sided derivatives 0 and w_j); this happens by construction in
    Q(s, pi(s)), where the action that held x_1 on its bound makes x_1 a constant. Every backend
    returns the mean of the two one-sided derivatives: the total is split equally, which is where an
    interior point's central path converges. Values and primal solutions are unchanged.

    Returns:
        A :class:`QPSolution` with ``lam (n, m)`` adjusted on those rows (a new tensor).
    """
    m2 = qp.m2
    const = qp.constant_rows()
    on_up = const & (qp.hu.detach().abs() <= tol)
    on_lo = const & (qp.hl.detach().abs() <= tol) & ~on_up
    if not bool((on_up | on_lo).any()):
        return sol
    lam = sol.lam.clone()
    lup, llo, lnn = lam[:, :m2], lam[:, m2:2 * m2], lam[:, 2 * m2:3 * m2]
    half = 0.5 * (lup + llo + lnn)
    lup.copy_(torch.where(on_up, half, lup))
    llo.copy_(torch.where(on_lo, half, llo))
    lnn.copy_(torch.where(on_up | on_lo, half, lnn))
    return QPSolution(u=sol.u, sigma=sol.sigma, lam=lam, status=sol.status, residual=sol.residual,
                      iterations=sol.iterations, fallback=sol.fallback)


def polish(qp: MPCQP, sol: QPSolution, settings: SolverSettings) -> QPSolution:
    """Re-solve the KKT system on the active set in differentiable torch operations.

    Active rows are those whose dual exceeds their slack (``lam_i > s_i``). With ``M`` the 0/1
    diagonal of active rows, it solves::

        [ Hd    Gd^T  ] [z  ]   [ -qd  ]
        [ M Gd  I - M ] [lam] = [ M hd ]

    i.e. stationarity, equality on active rows and zero duals on inactive ones. Gradients flow
    from ``qp``'s tensors (hence theta, state, action) to ``z``: the implicit-function derivative.
    If the polished point has a larger KKT residual than the input (a wrong active set), that
    sample keeps the input point and its status is recomputed from it.
    """
    with torch.no_grad():
        slack = qp.h() - qp.G_times(sol.u, sol.sigma)
        act = sol.lam > slack
        # a constant state row on its bound duplicates its slack's nonnegativity row: keep only the
        # latter (the two duals are split again by canonical_duals), else the system is singular
        m2 = qp.m2
        const = qp.constant_rows() & act[:, 2 * m2:3 * m2]
        act = torch.cat([act[:, :m2] & ~const, act[:, m2:2 * m2] & ~const, act[:, 2 * m2:]], dim=-1)
        mask = act.to(qp.H.dtype)
    Hd, qd, Gd, hd = qp.dense()
    nz = qp.nz
    top = torch.cat([Hd, Gd.transpose(-1, -2)], dim=-1)
    bottom = torch.cat([mask.unsqueeze(-1) * Gd, torch.diag_embed(1.0 - mask)], dim=-1)
    K = torch.cat([top, bottom], dim=1)
    rhs = torch.cat([-qd, mask * hd], dim=-1)
    sol_vec, info = torch.linalg.solve_ex(K, rhs)
    z, lam = sol_vec[:, :nz], sol_vec[:, nz:]
    u, sigma = qp.split(z)
    residual = kkt_residual(qp, u.detach(), sigma.detach(), lam.detach())
    keep = (residual <= torch.maximum(sol.residual, torch.full_like(residual, settings.tol))) & (info == 0)
    keep = keep & torch.isfinite(residual)
    k = keep[:, None]
    u = torch.where(k, u, sol.u)
    sigma = torch.where(k, sigma, sol.sigma)
    lam = torch.where(k, lam, sol.lam).detach().clamp(min=0.0)
    residual = torch.where(keep, residual, sol.residual)
    status = _status(residual, settings.accept_tol)
    return QPSolution(u=u, sigma=sigma, lam=lam, status=status, residual=residual, iterations=sol.iterations,
                      fallback=sol.fallback)


def solve_daqp(qp: MPCQP, settings: SolverSettings) -> QPSolution:
    """DAQP (a dual active-set solver made for embedded MPC), one QP at a time on the dense form.

    The loop over the batch is Python, each solve is DAQP's C code. DAQP's solution is accurate to
    about 1e-8 and its value to about 1e-5, so each QP is then re-solved exactly on DAQP's active set
    (a KKT system of size nz + |active|, in numpy), which gives values and duals to rounding.
    """
    import daqp
    import numpy as np
    Hd, qd, Gd, hd = (t.detach().cpu().numpy() for t in qp.dense())
    n, nz = qd.shape
    m = hd.shape[1]
    lower = np.full(m, -1e30)
    z = np.zeros((n, nz))
    lam = np.zeros((n, m))
    failed = np.zeros(n, dtype=bool)
    for i in range(n):
        x, _, exitflag, info = daqp.solve(Hd[i], qd[i], Gd[i], hd[i], lower)
        if exitflag < 1 or x is None:
            failed[i] = True
            continue
        li = np.maximum(np.asarray(info["lam"]), 0.0)
        act = np.flatnonzero(li > 0)
        GA = Gd[i][act]
        K = np.zeros((nz + act.size, nz + act.size))
        K[:nz, :nz] = Hd[i]
        K[:nz, nz:] = GA.T
        K[nz:, :nz] = GA
        try:
            sol = np.linalg.solve(K, np.concatenate([-qd[i], hd[i][act]]))
            z[i] = sol[:nz]
            li = np.zeros(m)
            li[act] = sol[nz:]
        except np.linalg.LinAlgError:  # degenerate active set: keep DAQP's own point
            z[i] = x
        lam[i] = li
    dev, dt = qp.H.device, qp.H.dtype
    zt = torch.as_tensor(z, dtype=dt, device=dev)
    lt = torch.as_tensor(lam, dtype=dt, device=dev)
    u, sigma = qp.split(zt)
    residual = kkt_residual(qp, u, sigma, lt)
    status = _status(residual, settings.accept_tol, torch.as_tensor(failed, device=dev))
    return QPSolution(u=u, sigma=sigma, lam=lt.clamp(min=0.0), status=status, residual=residual, iterations=0)


def solve_active(qp: MPCQP, settings: SolverSettings, warm_start: Optional[Tensor] = None) -> QPSolution:
    """Batched primal-dual active-set solver, warm-startable, with the ipm as fallback.

    See :mod:`torch_rlmpc.active_set`; every returned point passed the full KKT check.
    """
    from .active_set import solve_active as _solve_active
    return _solve_active(qp, settings, warm_start)


BACKENDS: Dict[str, Callable[..., QPSolution]] = {
    "active": solve_active,
    "ipm": solve_ipm,
    "qpth": solve_qpth,
    "daqp": solve_daqp,
}


def get_backend(name: str) -> Callable[..., QPSolution]:
    """The solve function of backend ``name``; raises ValueError listing the valid names."""
    try:
        return BACKENDS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown QP backend {name!r}; valid backends: {sorted(BACKENDS)}") from None


def solve(qp: MPCQP, backend: str = "active", settings: Optional[SolverSettings] = None,
          differentiable: bool = False, native_grad: bool = False,
          warm_start: Optional[Tensor] = None) -> QPSolution:
    """Solve a batch of structured QPs.

    Args:
        qp: the batch of QPs.
        backend: a name in :data:`BACKENDS`.
        settings: solver settings (defaults if None).
        differentiable: make ``u`` and ``sigma`` differentiable with respect to ``qp``'s tensors
            (through :func:`polish`, or qpth's backward when ``native_grad``).
        native_grad: with backend ``"qpth"``, back-propagate through qpth's own backward.
        warm_start: ``(n, m)`` bool guess of the active set, used by backend ``"active"`` (the other
            backends have no use for it and ignore it).
    """
    settings = settings or SolverSettings()
    fn = get_backend(backend)
    if backend == "qpth" and native_grad and differentiable:
        return canonical_duals(qp, fn(qp, settings, native_grad=True))
    sol = fn(qp, settings, warm_start=warm_start) if backend == "active" else fn(qp, settings)
    sol = canonical_duals(qp, sol)
    if differentiable:
        sol = canonical_duals(qp, polish(qp, sol, settings))
    return sol
