"""A batched, warm-startable primal-dual active-set solver for the structured MPC QP.

Backend ``"active"``. Each iteration solves the QP *exactly* on a guessed active set (one small
Cholesky-based KKT solve per sample, in torch), then checks the full KKT conditions of the original
QP; a sample whose check passes is finished, with the exact solution (to rounding). Otherwise its
active set is updated by the primal-dual active-set rule (Hintermueller, Ito and Kunisch, SIAM J.
Optim. 13(3), 2002)::

    active_i  <=>  lam_i + c (G z - h)_i > 0

and it is solved again. Samples that have not passed after ``SolverSettings.active_max_iter``
iterations (the rule can cycle on ill-conditioned problems) or whose Hessian is not positive
definite get DAQP's active set (its C solver, one QP at a time), then the same exact solve and
check; what still fails goes to the interior point (:func:`torch_rlmpc.solvers.solve_ipm`). So the
backend is as robust as ``"ipm"`` and never returns an unverified point.

Why it is fast here: in the learning loop the active set barely changes from one solve to the next
(the policy at s_t vs s_{t-1}; Q(s_t, a_t) vs the policy solve that chose a_t), so a warm start from
the previous active set usually passes the check after one solve, instead of ~20 interior point
iterations. Cold, it starts from the unconstrained solution and typically needs a few iterations.

Reduced problem. Per slack coordinate j (state coordinate k at time i) the active rows decide one of
three modes: *free* (no state bound active, sigma_j = 0), *equality* (the bound holds with equality,
sigma_j = 0) or *penalty* (the bound is violated in the plan, sigma_j = +-T_j u - h_j > 0 and its dual
is w_j + rho sigma_j). Eliminating sigma leaves a QP in u only with the equality rows (state bounds in
equality mode, active input bounds), solved through its Schur complement::

    Hp u + qp + C^T mu = 0,   C_E u = d_E,   mu_not_E = 0

with ``Hp`` the (nu x nu) Hessian plus the penalty rows' ridge terms. Rows whose T is zero (x_0, and
x_1 for Q) are constants: their mode follows from the data and is imposed directly.
"""
from __future__ import annotations

from typing import Optional, Tuple

import torch
from torch import Tensor

from .qp import MPCQP


def _split(qp: MPCQP, v: Tensor) -> Tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    m2, nu = qp.m2, qp.nu
    return (v[:, :m2], v[:, m2:2 * m2], v[:, 2 * m2:3 * m2], v[:, 3 * m2:3 * m2 + nu], v[:, 3 * m2 + nu:])


def active_mask(qp: MPCQP, u: Tensor, sigma: Tensor, lam: Tensor) -> Tensor:
    """The active set of a primal-dual point: rows whose dual exceeds their slack, ``(n, m)`` bool."""
    slack = qp.h() - qp.G_times(u, sigma)
    return lam > slack


def _normalise(qp: MPCQP, mask: Tensor, score: Optional[Tensor] = None) -> Tensor:
    """Make a mask consistent: at most one of up/lo per state row and of bu/bl per input, constant
    rows decided by the data, and the nonnegativity row active unless the row is in penalty mode."""
    up, lo, nn, bu, bl = _split(qp, mask)
    if score is not None:
        su, sl, _, sbu, sbl = _split(qp, score)
        both = up & lo
        up, lo = up & ~(both & (sl > su)), lo & ~(both & (sl <= su))
        bboth = bu & bl
        bu, bl = bu & ~(bboth & (sbl > sbu)), bl & ~(bboth & (sbl <= sbu))
    else:
        lo = lo & ~up
        bl = bl & ~bu
    const = qp.constant_rows()
    cup, clo = qp.hu < 0, qp.hl < 0
    up = torch.where(const, cup, up)
    lo = torch.where(const, clo & ~cup, lo)
    nn = torch.where(const, ~(cup | clo), nn)
    # a free row (neither bound active) has sigma = 0: its nonnegativity row is active
    nn = nn | ~(up | lo)
    return torch.cat([up, lo, nn, bu, bl], dim=-1)


def solve_on_active_set(qp: MPCQP, mask: Tensor) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    """Exact solution of the QP with the rows in ``mask`` held active (no check of the other rows).

    Args:
        qp: n structured QPs.
        mask: ``(n, m)`` bool, a normalised active set (see the module docstring).
    Returns:
        ``(u (n, nu), sigma (n, m2), lam (n, m), ok (n,))``; ``ok`` is False where the reduced system
        is singular (a degenerate active set), and those samples' outputs are meaningless.
    """
    up, lo, nn, bu, bl = _split(qp, mask)
    dt = qp.H.dtype
    side = up | lo
    sgn = 1.0 - 2.0 * lo.to(dt)                                        # +1 upper, -1 lower
    pen = (side & ~nn).to(dt)
    eqs = (side & nn).to(dt)
    bnd = (bu | bl).to(dt)
    bsgn = 1.0 - 2.0 * bl.to(dt)
    r = sgn.unsqueeze(-1) * qp.T                                       # (n, m2, nu)
    hr = torch.where(lo, qp.hl, qp.hu)                                 # (n, m2)
    rho, w = qp.rho, qp.w
    Hp = qp.H + rho * (qp.T.transpose(-1, -2) @ (pen.unsqueeze(-1) * qp.T))
    qv = qp.q + ((pen * (w - rho * hr)).unsqueeze(-2) @ r).squeeze(-2)
    nu = qp.nu
    eye = torch.eye(nu, dtype=dt, device=qp.H.device)
    C = torch.cat([r, bsgn.unsqueeze(-1) * eye], dim=1)                # (n, m2 + nu, nu)
    d = torch.cat([hr, torch.full_like(bsgn, qp.u_bound)], dim=-1)     # (n, m2 + nu)
    E = torch.cat([eqs, bnd], dim=-1)                                  # (n, m2 + nu)
    L, info = torch.linalg.cholesky_ex(Hp)
    # compact the equality rows: the first kmax columns of a stable sort hold each sample's active
    # rows (padding rows are masked out), so the Schur complement is (kmax x kmax), not (m2 + nu)^2
    counts = E.sum(-1)
    kmax = int(counts.max()) if E.shape[0] > 0 else 0
    z0 = torch.linalg.solve_triangular(L, -qv.unsqueeze(-1), upper=False)      # L^-1 (-qv)
    if kmax == 0:
        u = torch.linalg.solve_triangular(L.transpose(-1, -2), z0, upper=True).squeeze(-1)
        mu = torch.zeros_like(E)
        ok_s = torch.ones_like(info, dtype=torch.bool)
    else:
        order = torch.sort(E, dim=-1, descending=True, stable=True).indices[:, :kmax]      # (n, kmax)
        valid = (torch.arange(kmax, device=E.device).unsqueeze(0) < counts.unsqueeze(-1)).to(dt)
        Cc = torch.gather(C, 1, order.unsqueeze(-1).expand(-1, -1, nu)) * valid.unsqueeze(-1)
        dc = torch.gather(d, 1, order) * valid
        Z = torch.linalg.solve_triangular(L, Cc.transpose(-1, -2), upper=False)        # (n, nu, kmax)
        S = Z.transpose(-1, -2) @ Z + torch.diag_embed(1.0 - valid)
        rhs = valid * ((Z.transpose(-1, -2) @ z0).squeeze(-1) - dc)
        Ls, info_s = torch.linalg.cholesky_ex(S)
        bad = info_s != 0
        if bool(bad.any()):
            # dependent or inconsistent equality rows (too many bounds held at once): a regularised
            # solve gives a point whose huge multipliers send the offending rows to penalty mode at
            # the next update; such a point never passes the KKT check unless it is a solution
            scale = S.diagonal(dim1=-2, dim2=-1).abs().amax(-1).clamp(min=1.0)
            reg = (1e-10 * scale * bad.to(dt)).view(-1, 1, 1) * torch.diag_embed(valid)
            Ls, info_s = torch.linalg.cholesky_ex(S + reg)
        muc = torch.cholesky_solve(rhs.unsqueeze(-1), Ls)                             # (n, kmax, 1)
        u = torch.linalg.solve_triangular(L.transpose(-1, -2), z0 - Z @ muc, upper=True).squeeze(-1)
        mu = torch.zeros_like(E).scatter(1, order, muc.squeeze(-1) * valid)
        ok_s = info_s == 0
    m2 = qp.m2
    mu_s, mu_b = mu[:, :m2], mu[:, m2:]
    sigma = pen * ((r @ u.unsqueeze(-1)).squeeze(-1) - hr)
    lam_side = eqs * mu_s + pen * (w + rho * sigma)
    lam_up = lam_side * up.to(dt)
    lam_lo = lam_side * lo.to(dt)
    lam_nn = (1.0 - pen) * (w - eqs * mu_s)
    lam = torch.cat([lam_up, lam_lo, lam_nn, mu_b * bu.to(dt), mu_b * bl.to(dt)], dim=-1)
    ok = (info == 0) & ok_s
    return u, sigma, lam, ok


def pdas_mask(qp: MPCQP, u: Tensor, sigma: Tensor, lam: Tensor, c: float) -> Tensor:
    """The next active set of the primal-dual active-set rule, normalised: ``(n, m)`` bool."""
    score = lam + c * (qp.G_times(u, sigma) - qp.h())
    return _normalise(qp, score > 0, score)


def v_mask_to_q_mask(mask: Tensor, horizon: int) -> Tensor:
    """Map active sets of V(s) problems (``(n, 8N)``) to the Q(s, a) problems (``(n, 8N - 2)``).

    Q(s, a) fixes u_0, so its two bound rows disappear; the state rows keep their places.
    """
    N = int(horizon)
    m2 = 2 * N
    if mask.dim() != 2 or mask.shape[-1] != 8 * N:
        raise ValueError(f"mask must have shape (n, {8 * N}) (active sets of V(s) with N = {N}), got {tuple(mask.shape)}")
    return torch.cat([mask[:, :3 * m2], mask[:, 3 * m2 + 1:3 * m2 + N], mask[:, 3 * m2 + N + 1:]], dim=-1)


def refine(qp: MPCQP, u: Tensor, sigma: Tensor, lam: Tensor, residual: Tensor):
    """Re-solve exactly on the active set of a primal-dual point; keep it where the KKT residual drops.

    Returns ``(u, sigma, lam, residual)`` (new tensors, same shapes). Used on the interior point's
    solutions, whose accuracy is otherwise limited by the problem's conditioning.
    """
    from .solvers import kkt_residual
    with torch.no_grad():
        mask = _normalise(qp, active_mask(qp, u, sigma, lam))
        uu, ss, ll, ok = solve_on_active_set(qp, mask)
        res = kkt_residual(qp, uu, ss, ll)
        better = ok & (res < residual)
        b = better.unsqueeze(-1)
        return (torch.where(b, uu, u), torch.where(b, ss, sigma), torch.where(b, ll, lam),
                torch.where(better, res, residual))


def _daqp_masks(qp: MPCQP) -> Tuple[Tensor, Tensor]:
    """Active sets found by DAQP, one QP at a time: ``(mask (n, m) bool, found (n,) bool)``."""
    import daqp
    import numpy as np
    Hd, qd, Gd, hd = (t.detach().cpu().numpy() for t in qp.dense())
    n, m = hd.shape
    lower = np.full(m, -1e30)
    lam = np.zeros((n, m))
    z = np.zeros((n, qp.nz))
    found = np.zeros(n, dtype=bool)
    for i in range(n):
        x, _, exitflag, info = daqp.solve(Hd[i], qd[i], Gd[i], hd[i], lower)
        if exitflag >= 1 and x is not None:
            z[i], lam[i], found[i] = x, np.maximum(np.asarray(info["lam"]), 0.0), True
    dev, dt = qp.H.device, qp.H.dtype
    zt = torch.as_tensor(z, dtype=dt, device=dev)
    uu, ss = qp.split(zt)
    mask = active_mask(qp, uu, ss, torch.as_tensor(lam, dtype=dt, device=dev))
    return mask, torch.as_tensor(found, device=dev)


def solve_active(qp: MPCQP, settings, warm_start: Optional[Tensor] = None):
    """Batched primal-dual active-set solve with an interior point fallback (no autograd).

    Args:
        qp: n structured QPs.
        settings: :class:`torch_rlmpc.solvers.SolverSettings` (``active_max_iter``, ``active_c``,
            ``tol`` as the acceptance threshold of the KKT check, the ipm settings for the fallback).
        warm_start: optional ``(n, m)`` bool guess of the active set (e.g. the ``active`` mask of a
            previous solution); None starts from the unconstrained solution.
    Returns:
        :class:`torch_rlmpc.solvers.QPSolution` whose ``fallback (n,)`` marks the samples that were
        solved by the interior point.
    """
    from .solvers import QPSolution, SolveStatus, _status, kkt_residual, solve_ipm
    with torch.no_grad():
        n, m, nu, m2 = qp.n, qp.m, qp.nu, qp.m2
        dt, dev = qp.H.dtype, qp.H.device
        if warm_start is None:
            mask = torch.zeros(n, m, dtype=torch.bool, device=dev)
        else:
            if not isinstance(warm_start, Tensor) or tuple(warm_start.shape) != (n, m):
                shape = tuple(warm_start.shape) if isinstance(warm_start, Tensor) else type(warm_start).__name__
                raise ValueError(f"warm_start must be a bool tensor of shape ({n}, {m}) (one active set per QP), got {shape}")
            mask = warm_start.to(device=dev, dtype=torch.bool)
        mask = _normalise(qp, mask)
        u = torch.zeros(n, nu, dtype=dt, device=dev)
        sigma = torch.zeros(n, m2, dtype=dt, device=dev)
        lam = torch.zeros(n, m, dtype=dt, device=dev)
        residual = torch.full((n,), float("inf"), dtype=dt, device=dev)
        solved = torch.zeros(n, dtype=torch.bool, device=dev)
        idx = torch.arange(n, device=dev)
        sub = qp
        iters = 0
        for it in range(int(settings.active_max_iter)):
            iters = it + 1
            uu, ss, ll, ok = solve_on_active_set(sub, mask)
            res = kkt_residual(sub, uu, ss, ll)
            passed = ok & (res <= settings.tol)
            if bool(passed.any()):
                j = idx[passed]
                u[j], sigma[j], lam[j], residual[j] = uu[passed], ss[passed], ll[passed], res[passed]
                solved[j] = True
            go_on = ok & ~passed
            if not bool(go_on.any()):
                break
            if not bool(go_on.all()):
                sub, uu, ss, ll, idx = sub.select(go_on), uu[go_on], ss[go_on], ll[go_on], idx[go_on]
            mask = pdas_mask(sub, uu, ss, ll, float(settings.active_c))
        rest = ~solved
        if bool(rest.any()) and settings.active_daqp:
            # stragglers (the active-set rule cycles on some ill-conditioned problems): DAQP's dual
            # active set, one QP at a time in C, then the exact solve on the set it found and the check
            j = rest.nonzero().squeeze(-1)
            sub = qp.select(j)
            guess, found = _daqp_masks(sub)
            if bool(found.any()):
                uu, ss, ll, ok = solve_on_active_set(sub, _normalise(sub, guess))
                res = kkt_residual(sub, uu, ss, ll)
                passed = found & ok & (res <= settings.tol)
                k = j[passed]
                u[k], sigma[k], lam[k], residual[k] = uu[passed], ss[passed], ll[passed], res[passed]
                solved[k] = True
        fallback = ~solved
        if bool(fallback.any()):
            j = fallback.nonzero().squeeze(-1)
            sol_f = solve_ipm(qp.select(j), settings)
            u[j], sigma[j], lam[j], residual[j] = sol_f.u, sol_f.sigma, sol_f.lam, sol_f.residual
            failed = torch.zeros(n, dtype=torch.bool, device=dev)
            failed[j] = sol_f.status == int(SolveStatus.FAILED)
            status = _status(residual, settings.accept_tol, failed)
        else:
            status = _status(residual, settings.accept_tol)
        return QPSolution(u=u, sigma=sigma, lam=lam, status=status, residual=residual, iterations=iters,
                          fallback=fallback)
