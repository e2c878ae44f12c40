"""The one exact KKT solve of the library: the QP solved on a given active set (the reduced system).

Reduced problem. Per slack coordinate j (state coordinate k at time i) the active rows decide one of
three modes: *free* (no state bound active, sigma_j = 0), *equality* (the bound holds with equality,
sigma_j = 0) or *penalty* (the bound is violated in the plan, sigma_j = +-T_j u - h_j > 0 and its dual
is w_j + rho sigma_j). Eliminating sigma leaves a QP in u with the equality rows (state bounds in
equality mode, active input bounds), solved through its Schur complement::

    Hp u + qp + C' mu = 0,   C_E u = d_E,   mu_not_E = 0

with ``Hp`` the Hessian plus the penalty rows' ridge terms. Rows whose T is zero (x_0, and x_1 for Q)
are constants: their mode follows from the data and is imposed directly.

Degenerate active sets. When more bounds are held than the inputs can satisfy independently (every
input saturated and a predicted state exactly on its bound, duplicated rows), the equality rows are
linearly dependent: the primal solution is still unique but the multipliers form a polytope, and the
KKT system on that set is singular. :func:`reduce_active_set` moves the multipliers to a vertex of
that polytope (a crossover, as from an interior point to a basic solution): along a null vector of
the dependent rows until a multiplier reaches a bound (an input bound's 0; a state row's 0, which
frees the row, or its weight w_j, which puts it in penalty mode), until the remaining rows are
independent. The reduced system reproduces the solution, is well-posed, and its derivative is that
of one of the solution map's adjacent pieces: a one-sided derivative where the solution map has a
kink (it lies between the one-sided finite differences), the derivative where it has none.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional, Tuple

import torch
from torch import Tensor

from torch_rlmpc.qp.masks import split_mask
from torch_rlmpc.qp.condensed import MPCQP
from torch_rlmpc.qp.residuals import amax
from torch_rlmpc.qp.tolerances import RANK_TOL, SCHUR_REG
from torch_rlmpc.qp.xp import namespace_of
from torch_rlmpc.transforms import outside_transforms


@dataclass
class System:
    """The reduced KKT system of a batch of QPs on their active sets (see the module docstring):
    torch tensors or numpy arrays, as the QP's (:func:`system_parts`)."""

    up: Tensor
    lo: Tensor
    bu: Tensor
    bl: Tensor
    lo_f: Tensor       # (n, m2) lo as floats
    bl_f: Tensor       # (n, n_u) bl as floats
    pen: Tensor        # (n, m2) penalty weight of each slack row (1, or 0.5 in half mode)
    eqs: Tensor        # (n, m2) 1.0 on equality-mode rows
    r: Tensor          # (n, m2, n_u) signed T rows
    hr: Tensor         # (n, m2)
    C: Tensor          # (n, m2 + n_u, n_u) all candidate equality rows
    d: Tensor          # (n, m2 + n_u)
    E: Tensor          # (n, m2 + n_u) 1.0 on the equality rows
    Hp: Tensor         # (n, n_u, n_u) the Hessian with the penalty rows' ridge terms
    qv: Tensor         # (n, n_u) the linear term with the penalty rows' terms
    L: Optional[Tensor] = None      # Cholesky factor of Hp (torch path: :func:`system`)
    info: Optional[Tensor] = None
    z0: Optional[Tensor] = None     # L^-1 (-qv)


def system_parts(qp: MPCQP, mask: Tensor, half: bool = False) -> System:
    """The reduced system of ``mask (n, m)`` before any factorisation, for torch (an :class:`MPCQP`) or
    numpy (the small path's QP: the same field names; the namespace is its arrays'); differentiable on torch."""
    xp = namespace_of(qp.H)
    up, lo, nn, bu, bl = split_mask(qp, mask)
    H = qp.H
    fl = xp.floats
    side = up | lo
    lo_f, bl_f = fl(lo, H), fl(bl, H)
    sgn = 1.0 - 2.0 * lo_f                                             # +1 upper, -1 lower
    eq = side & nn
    if half:
        hc = eq & qp.constant_rows()
        eq = eq & ~hc
        pen = fl(side & ~nn, H) + 0.5 * fl(hc, H)
    else:
        pen = fl(side & ~nn, H)
    eqs = fl(eq, H)
    bsgn = 1.0 - 2.0 * bl_f
    T = qp.T
    r = sgn[..., None] * T                                             # (n, m2, n_u)
    hr = xp.where(lo, qp.hl, qp.hu)                                    # (n, m2)
    rho, w = qp.rho, qp.w
    Hp = H + rho * (T.swapaxes(-1, -2) @ (pen[..., None] * T))
    qv = qp.q + ((pen * (w - rho * hr))[:, None, :] @ r)[:, 0]
    C = xp.cat([r, bsgn[..., None] * xp.eye(qp.nu, H)], 1)            # (n, m2 + n_u, n_u)
    d = xp.cat([hr, xp.where(bl, -qp.lb, qp.ub)], -1)                  # (n, m2 + n_u)
    E = xp.cat([eqs, fl(bu | bl, H)], -1)                              # (n, m2 + n_u)
    return System(up=up, lo=lo, bu=bu, bl=bl, lo_f=lo_f, bl_f=bl_f, pen=pen, eqs=eqs, r=r, hr=hr, C=C, d=d, E=E,
                  Hp=Hp, qv=qv)


def system(qp: MPCQP, mask: Tensor, half: bool = False) -> System:
    """:func:`system_parts` with the Cholesky factor of ``Hp`` (torch)."""
    sy = system_parts(qp, mask, half)
    sy.L, sy.info = torch.linalg.cholesky_ex(sy.Hp)
    sy.z0 = torch.linalg.solve_triangular(sy.L, -sy.qv.unsqueeze(-1), upper=False)      # L^-1 (-qv)
    return sy


def compact(E: Tensor) -> Tuple[Tensor, Tensor, int]:
    """The first kmax columns of a stable sort of ``E (n, m2 + n_u)`` hold each sample's equality rows:
    ``(order (n, kmax), valid (n, kmax), kmax)``."""
    xp = namespace_of(E)
    counts = xp.sum_last(E)
    kmax = int(counts.max()) if E.shape[0] > 0 else 0
    order = xp.stable_desc_order(E)[:, :kmax]                          # (n, kmax)
    valid = xp.floats(xp.arange(kmax, E)[None, :] < counts[:, None], E)
    return order, valid, kmax


def compacted(sy: System, order: Tensor, valid: Tensor) -> Tuple[Tensor, Tensor]:
    """The equality rows and right-hand sides in compact order, padding rows zero: ``(Cc (n, kmax, n_u), dc (n, kmax))``."""
    xp = namespace_of(valid)
    return xp.take_cols(sy.C, order) * valid[..., None], xp.take_cols(sy.d, order) * valid


def schur_ridge(S: Tensor, bad: Tensor, valid: Tensor) -> Tensor:
    """``(n, kmax)`` the diagonal added to a singular Schur complement (``bad`` samples): dependent or
    inconsistent equality rows (too many bounds held at once) get a regularised solve whose huge
    multipliers send the offending rows to penalty mode at the next update; such a point never
    passes the KKT check unless it is a solution."""
    xp = namespace_of(S)
    scale = xp.clamp_min(xp.amax(abs(S.diagonal(0, -2, -1))), 1.0)
    return (SCHUR_REG * scale * xp.floats(bad, S))[:, None] * valid


def assemble(qp: MPCQP, sy: System, u: Tensor, mu: Tensor) -> Tuple[Tensor, Tensor]:
    """The slacks and duals ``(sigma (n, m2), lam (n, m))`` of the solution ``u`` and the equality
    rows' multipliers ``mu (n, m2 + n_u)`` (zero off the equality rows) of a reduced system."""
    sigma = sy.pen * ((sy.r @ u[..., None])[..., 0] - sy.hr)
    return sigma, duals(qp, sy, sigma, mu)


def duals(qp: MPCQP, sy: System, sigma: Tensor, mu: Tensor) -> Tensor:
    """``lam (n, m)`` of a reduced system's slacks and multipliers: an equality row's bound row carries
    its multiplier and its nonnegativity row ``w - mu``; a penalty row's bound row ``w + rho sigma``;
    a free row's nonnegativity row ``w``; a held input bound its multiplier."""
    m2 = qp.m2
    pen, eqs, w = sy.pen, sy.eqs, qp.w
    xp = namespace_of(sigma)
    mu_s, mu_b = xp.split_cols(mu, (m2, qp.nu))
    lam_side = eqs * mu_s + pen * (w + qp.rho * sigma)
    # (the blocks' masks: lo and bl as the floats system_parts made, up and bu as bools promoted to the
    # array's dtype in the product itself, 1.0 / 0.0 as floats() makes them: the same floats, no
    # conversion call per block)
    return xp.cat([lam_side * sy.up, lam_side * sy.lo_f, (1.0 - pen) * (w - eqs * mu_s),
                   mu_b * sy.bu, mu_b * sy.bl_f], -1)


def condition_ok(dia: Tensor, quad: Tensor, pp=1.0) -> Tensor:
    """The condition estimate of :func:`well_conditioned`: ``max |diag(A)| p' A^-1 p <= |p|^2 / RANK_TOL``
    (``dia (n, k)`` the diagonal, ``quad (n,)`` the quadratic form, ``pp`` the probe's squared norm)."""
    return namespace_of(dia).amax(abs(dia)) * quad <= pp / RANK_TOL


PROBE_PHI = 0.6180339887498949
"""The probe's generator: entry i (from 1) is ``frac(i PROBE_PHI + 0.1) - 0.5`` before normalising."""

PROBES: Dict[Tuple[int, torch.dtype, str], Tensor] = {}


def probe(k: int, dtype: torch.dtype, device) -> Tensor:
    """A fixed generic unit vector of length k (no symmetry a null vector could be orthogonal to)."""
    key = (k, dtype, str(device))
    if key not in PROBES:
        with outside_transforms():           # an ordinary tensor even when first asked for under torch.func
            v = torch.frac(torch.arange(1, k + 1, dtype=torch.float64) * PROBE_PHI + 0.1) - 0.5
            PROBES[key] = (v / v.norm().clamp(min=1e-300)).to(dtype=dtype, device=device)
    return PROBES[key]


_PROBES_NP: Dict[int, "object"] = {}


def probe_np(k: int):
    """:func:`probe` as a float64 numpy array (the small path's)."""
    if k not in _PROBES_NP:
        with outside_transforms():
            _PROBES_NP[k] = probe(k, torch.float64, "cpu").numpy().copy()
    return _PROBES_NP[k]


def well_conditioned(Lf: Tensor, A: Tensor, valid: Optional[Tensor] = None) -> Tensor:
    """``(n,)`` bool: SPD A (Cholesky factor Lf) has an estimated condition number of at most ``1 / RANK_TOL``.

    With a fixed generic unit vector p, ``p' A^-1 p = ||Lf^-1 p||^2 <= 1 / lam_min`` and
    ``max diag(A) <= lam_max``: the estimate ``max diag(A) ||Lf^-1 p||^2`` never exceeds the true
    condition number, so a well-conditioned matrix is never flagged; an ill-conditioned one is caught
    unless p is nearly orthogonal to its weakest direction (the probe has no symmetry: not for
    duplicated rows, whose weakest direction is e_i - e_j). One triangular solve. ``valid`` restricts
    A to its valid coordinates (A block-diagonal with identity padding elsewhere); a sample without
    any valid coordinate is well-conditioned. NaN gives False. (No autograd: A and Lf are detached
    where it is on, ``valid`` is data.)
    """
    shape = A.shape
    n, k = shape[0], shape[-1]
    if k == 0 or n == 0:
        return torch.ones(n, dtype=torch.bool, device=A.device)
    if torch.is_grad_enabled():
        A, Lf = A.detach(), Lf.detach()
    dia = A.diagonal(dim1=-2, dim2=-1)
    x = probe(k, A.dtype, A.device)
    if valid is not None:
        x, dia = x * valid, dia * valid
    y = torch.linalg.solve_triangular(Lf, x.unsqueeze(-1).expand(n, k, 1), upper=False)
    quad = (y * y).sum((-2, -1))
    if valid is None:
        return condition_ok(dia, quad)
    # the probe restricted to the valid rows is not a unit vector: its squared norm scales the bound
    return condition_ok(dia, quad, (x * x).sum(-1)) | (valid[:, 0] == 0)


class Factors:
    """The Schur complement factorisation of one :func:`solve_reduced`, to judge its well-posedness on demand."""

    def __init__(self, Ls, S, valid, base):
        self.Ls, self.S, self.valid, self.base = Ls, S, valid, base

    def well(self, sel: Optional[Tensor] = None) -> Tensor:
        """``(n,)`` bool: the factorisations succeeded without regularisation and the Schur complement
        of the equality rows is well conditioned (:func:`well_conditioned`; the Hessian's own
        conditioning is checked once per solve, :func:`hessian_reason`). Computed for the samples in
        ``sel`` (bool) only, False elsewhere; all by default."""
        if self.Ls is None:
            return self.base if sel is None else self.base & sel
        if sel is None:
            return self.base & well_conditioned(self.Ls, self.S, self.valid)
        w = torch.zeros_like(self.base)
        w[sel] = self.well_at(sel)
        return w

    def well_at(self, sel: Tensor) -> Tensor:
        """:meth:`well` of the samples in ``sel (n,)`` bool only: ``(k,)`` bool, k = ``sel.sum()``."""
        if self.Ls is None:
            return self.base[sel]
        return self.base[sel] & well_conditioned(self.Ls[sel], self.S[sel], self.valid[sel])


def solve_reduced(qp: MPCQP, mask: Tensor, half: bool = False, check: bool = True):
    """:func:`solve_on_active_set` plus well-posedness (:meth:`Factors.well`).

    Returns ``(u, sigma, lam, ok, well (n,) bool)``; with ``check=False`` the last item is the
    :class:`Factors`, whose ``well()`` computes it when needed."""
    sy = system(qp, mask, half)
    L, info, z0, E = sy.L, sy.info, sy.z0, sy.E
    # compact the equality rows: the first kmax columns of a stable sort hold each sample's active
    # rows (padding rows are masked out), so the Schur complement is (kmax x kmax), not (m2 + n_u)^2
    order, valid, kmax = compact(E)
    base = factored = info == 0
    Ls = S = None
    if kmax == 0:
        u = torch.linalg.solve_triangular(L.transpose(-1, -2), z0, upper=True).squeeze(-1)
        mu = torch.zeros_like(E)
        ok_s = torch.ones_like(info, dtype=torch.bool)
    else:
        Cc, dc = compacted(sy, order, valid)
        Z = torch.linalg.solve_triangular(L, Cc.transpose(-1, -2), upper=False)        # (n, n_u, kmax)
        S = Z.transpose(-1, -2) @ Z + torch.diag_embed(1.0 - valid)
        rhs = valid * ((Z.transpose(-1, -2) @ z0).squeeze(-1) - dc)
        Ls, info_s = torch.linalg.cholesky_ex(S)
        bad = info_s != 0
        base = base & ~bad
        if bool(bad.any()):
            Ls, info_s = torch.linalg.cholesky_ex(S + torch.diag_embed(schur_ridge(S.detach(), bad, valid)))
        muc = torch.cholesky_solve(rhs.unsqueeze(-1), Ls)                             # (n, kmax, 1)
        u = torch.linalg.solve_triangular(L.transpose(-1, -2), z0 - Z @ muc, upper=True).squeeze(-1)
        mu = torch.zeros_like(E).scatter(1, order, muc.squeeze(-1) * valid)
        ok_s = info_s == 0
    sigma, lam = assemble(qp, sy, u, mu)
    ok = factored & ok_s
    fac = Factors(Ls, S, valid, base & ok)
    return u, sigma, lam, ok, (fac.well() if check else fac)


def solve_on_active_set(qp: MPCQP, mask: Tensor) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    """Exact solution of the QP with the rows in ``mask`` held active (no check of the other rows).

    Differentiable in the QP's tensors when autograd is on (plain torch operations).

    Args:
        qp: n structured QPs.
        mask: ``(n, m)`` bool, a normalised active set (:func:`normalise`).
    Returns:
        ``(u (n, n_u), sigma (n, m2), lam (n, m), ok (n,))``; ``ok`` is False where the reduced system
        is singular (a degenerate active set), and those samples' outputs are meaningless.
    """
    u, sigma, lam, ok, _ = solve_reduced(qp, mask)
    return u, sigma, lam, ok


def reduce_active_set(qp: MPCQP, mask: Tensor, lam: Tensor, rank_tol: float = RANK_TOL) -> Tensor:
    """A well-posed active set with the same solution as a degenerate one: ``(n, m)`` bool.

    Crossover of the multipliers to a vertex of the optimal multiplier set (module docstring). The
    multipliers of the equality rows are bounded: an input bound's by ``mu >= 0``, a state row's (in
    equality mode) by ``0 <= mu <= w_j`` (its nonnegativity row carries ``w_j - mu``). Starting from
    the point's duals ``lam``, while the rows strictly inside their bounds are linearly dependent, the
    multipliers move along a null vector of those rows (which keeps stationarity) to the nearest bound;
    a row at a bound leaves the equality set: an input bound is dropped, a state row becomes free
    (``mu = 0``) or a penalty row (``mu = w_j``). Samples whose equality rows are independent are
    returned unchanged. The caller re-solves on the result and checks it (a wrong guess of ``lam``
    costs a flagged sample, never a wrong answer).

    Args:
        qp: n QPs; mask: ``(n, m)`` normalised active sets; lam: ``(n, m)`` duals of the point.
    """
    with torch.no_grad():
        sy = system(qp, mask)
        n, m2, nu = qp.n, qp.m2, qp.nu
        dt, dev = qp.H.dtype, qp.H.device
        order, valid, kmax = compact(sy.E)
        if kmax == 0:
            return mask
        L = qp.layout
        lam_side = torch.where(sy.lo, lam[:, L.lo], lam[:, L.up])
        lam_b = torch.where(sy.bl, lam[:, L.bl], lam[:, L.bu])
        mu0 = torch.cat([lam_side, lam_b], dim=-1)
        hi0 = torch.cat([qp.w.expand(n, m2), torch.full((n, nu), float("inf"), dtype=dt, device=dev)], dim=-1)
        Cc = torch.gather(sy.C, 1, order.unsqueeze(-1).expand(-1, -1, nu)) * valid.unsqueeze(-1)
        Z = torch.linalg.solve_triangular(sy.L, Cc.transpose(-1, -2), upper=False)
        S = Z.transpose(-1, -2) @ Z
        hi = torch.gather(hi0, 1, order)
        vb = valid > 0
        mu = torch.minimum(torch.gather(mu0, 1, order).clamp(min=0.0), hi)
        mu = torch.where(vb, mu, torch.zeros_like(mu))
        tau = 1e-9 * (1.0 + amax(torch.where(torch.isfinite(hi), hi, mu).abs()))                  # (n,)
        diagS = S.diagonal(dim1=-2, dim2=-1)

        def dependent(F):
            Fd = F.to(dt)
            scale = amax(torch.where(F, diagS, torch.zeros_like(diagS))).clamp(min=torch.finfo(dt).tiny)
            Sf = S * Fd.unsqueeze(-1) * Fd.unsqueeze(-2) + torch.diag_embed((1.0 - Fd) * (2.0 * scale + 1.0).unsqueeze(-1))
            ev, V = torch.linalg.eigh(Sf)
            return F.any(-1) & (ev[:, 0] <= rank_tol * scale), V[:, :, 0] * Fd

        dep, _ = dependent(vb)
        touched = dep.clone()
        if not bool(dep.any()):
            return mask
        inside = vb & (mu > tau.unsqueeze(-1)) & (mu < hi - tau.unsqueeze(-1))
        F = torch.where(touched.unsqueeze(-1), inside, vb)
        inf = torch.full_like(mu, float("inf"))
        for _ in range(kmax):
            dep, v = dependent(F)
            if not bool(dep.any()):
                break
            vmax = amax(v.abs()).clamp(min=torch.finfo(dt).tiny)
            nz = F & (v.abs() > 1e-10 * vmax.unsqueeze(-1))
            zero = torch.zeros_like(mu)
            tgt_p = torch.where(v > 0, hi, zero)
            tgt_n = torch.where(v > 0, zero, hi)
            safe_v = torch.where(nz, v, torch.ones_like(v))
            tp = torch.where(nz, (tgt_p - mu) / safe_v, inf)
            tn = torch.where(nz, (tgt_n - mu) / safe_v, -inf)
            tp = torch.where(torch.isnan(tp), inf, tp)
            tn = torch.where(torch.isnan(tn), -inf, tn)
            tpos, ip = tp.min(-1)
            tneg, ineg = tn.max(-1)
            use_pos = tpos <= -tneg
            t = torch.where(use_pos, tpos, tneg)
            blk = torch.where(use_pos, ip, ineg)
            go = dep & torch.isfinite(t)
            t = torch.where(go, t, torch.zeros_like(t))
            mu = mu + t.unsqueeze(-1) * v
            target = torch.where(use_pos, tgt_p.gather(1, blk[:, None])[:, 0], tgt_n.gather(1, blk[:, None])[:, 0])
            cur = mu.gather(1, blk[:, None])[:, 0]
            mu = mu.scatter(1, blk[:, None], torch.where(go, target, cur)[:, None])
            hit = torch.zeros_like(F).scatter(1, blk[:, None], go[:, None])
            at_bound = (mu <= tau.unsqueeze(-1)) | (mu >= hi - tau.unsqueeze(-1))
            F = F & ~hit & ~(go.unsqueeze(-1) & at_bound)
            if not bool(go.any()):
                break
        at_hi = vb & ~F & torch.isfinite(hi) & (mu >= 0.5 * hi)
        # back to the rows' order
        keep = torch.zeros(n, m2 + nu, dtype=torch.bool, device=dev).scatter(1, order, F & vb)
        to_pen = torch.zeros_like(keep).scatter(1, order, at_hi)
        was = sy.E > 0
        drop = was & ~keep & touched.unsqueeze(-1)
        up, lo, nn, bu, bl = (t.clone() for t in split_mask(qp, mask))
        drop_s, pen_s = drop[:, :m2], to_pen[:, :m2] & drop[:, :m2]
        free_s = drop_s & ~pen_s
        up, lo = up & ~free_s, lo & ~free_s
        nn = (nn & ~pen_s) | free_s
        drop_b = drop[:, m2:]
        bu, bl = bu & ~drop_b, bl & ~drop_b
        return torch.cat([up, lo, nn, bu, bl], dim=-1)
