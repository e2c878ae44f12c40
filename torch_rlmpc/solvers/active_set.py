"""A warm-startable primal-dual active-set method for the structured MPC QP (no autograd).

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

Two entries, one method: :func:`solve_active` takes a batch of torch QPs
(:class:`~torch_rlmpc.qp.condensed.MPCQP`), :func:`solve_active_host` the small path's numpy QPs
(:class:`~torch_rlmpc.qp.small_qp.SmallQP`, :mod:`torch_rlmpc.qp.small`) and either certifies every QP
of the batch or declines it (None: the torch entry then solves it). They share the active-set rule
(:func:`~torch_rlmpc.qp.masks.pdas_mask`), the normalisation of a set
(:func:`~torch_rlmpc.qp.masks.normalise`), the reduced system (:func:`~torch_rlmpc.qp.reduced.system_parts`)
and the residual (:func:`~torch_rlmpc.qp.residuals.relative_parts`), each written once over an array
namespace. Not shared yet: the loops' bookkeeping (the torch entry scatters into preallocated
tensors and hands stragglers on to the interior point; the host entry collects pieces and declines),
the factorisation (torch's batched solve against numpy's, plus the host's cached Cholesky factors of
one theta's QP) and the host's one-QP route (:func:`_solve_one`: 1-D arrays, the residual on the
dense form).

On the CPU, :func:`solve_active`'s iterations (and the exact solve on DAQP's sets) run compiled
(:mod:`torch_rlmpc.solvers.pdas_compiled`, the backend's ``compiled`` setting): the same steps, one QP
at a time in machine code. It restates the rule, the normalisation, the reduced system and the
residual as loops (numba compiles loops over arrays, not this module's array-namespace code);
tests/test_compiled_loop.py holds it to the torch forms iteration by iteration. The batched torch
iterations (:func:`_iterate`) remain for tensors on other devices.
"""
from __future__ import annotations

from typing import Optional

import numpy as np
import torch
from torch import Tensor

from torch_rlmpc.solvers import pdas_compiled
from torch_rlmpc.solvers.daqp_backend import daqp_active_set_host, daqp_active_sets, daqp_active_sets_host
from torch_rlmpc.solvers.ipm import solve_ipm
from torch_rlmpc.qp.kkt import (QPSolution, SolveStatus, normalise, pdas_mask, relative_parts, relative_residual,
                                solve_reduced, status_of)
from torch_rlmpc.qp.condensed import MPCQP
from torch_rlmpc.qp import small_kkt as host
from torch_rlmpc.qp.small_kkt import HostSolution
from torch_rlmpc.qp.small_qp import SmallQP, rany, select_qp
from torch_rlmpc.qp.tolerances import fast_accepts
from torch_rlmpc.validation import check_warm_start
from torch_rlmpc.qp.xp import no_grad


def solve_active(qp: MPCQP, tol: float = 1e-12, accept_tol: float = 1e-6, max_iter: int = 3, c: float = 1.0,
                 use_daqp: bool = True, ipm_max_iter: int = 60, warm_start: Optional[Tensor] = None,
                 compiled: bool = False, compiled_max_iter: int = 10) -> QPSolution:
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
        compiled: run the iterations in the compiled loop
            (:func:`torch_rlmpc.solvers.pdas_compiled.pdas_batch`) where it applies (:func:`compiled_applies`:
            a CPU float64 batch, numba installed); the fallbacks are the same.
        compiled_max_iter: the compiled loop's iterations (in place of ``max_iter``).
    Returns:
        :class:`~torch_rlmpc.qp.kkt.QPSolution` whose ``fallback (n,)`` marks the samples solved by the
        interior point.
    """
    with no_grad():
        n, m = qp.n, qp.m
        dev = qp.H.device
        if warm_start is None:
            mask = torch.zeros(n, m, dtype=torch.bool, device=dev)
        else:
            check_warm_start(qp.n, qp.m, warm_start)
            mask = warm_start.to(device=dev, dtype=torch.bool)
        compiled = compiled and compiled_applies(qp)      # (a sub-batch has the same device and dtype)
        if compiled:
            u, sigma, lam, residual, bound, solved, exact, solved_on, iters = pdas_compiled.solve_batch(
                qp, mask, tol, c, compiled_max_iter)
        else:
            u, sigma, lam, residual, bound, solved, exact, solved_on, iters = _iterate(qp, normalise(qp, mask), tol,
                                                                                      max_iter, c)
        rest = ~solved
        if bool(rest.any()) and use_daqp:
            # stragglers (the active-set rule cycles on some ill-conditioned problems): DAQP's dual
            # active set, then the exact solve on the set it found and the check
            j = rest.nonzero().squeeze(-1)
            sub = qp.select(j)
            guess, found = daqp_active_sets(sub)
            if bool(found.any()):
                if compiled:                                # the exact solve and check: one pass of the loop
                    uu, ss, ll, res, num, ok, ex, guess, _ = pdas_compiled.solve_batch(sub, guess, tol, c, 1)
                    passed = found & ok
                    ex = ex[passed]
                else:
                    guess = normalise(sub, guess)
                    uu, ss, ll, ok, fac = solve_reduced(sub, guess, check=False)
                    res, num = relative_residual(sub, uu, ss, ll, with_bound=True)
                    passed = found & ok & (res <= tol)
                    ex = fac.well_at(passed)
                k = j[passed]
                u[k], sigma[k], lam[k], residual[k], bound[k] = uu[passed], ss[passed], ll[passed], res[passed], num[passed]
                solved[k], solved_on[k], exact[k] = True, guess[passed], ex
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


def compiled_applies(qp: MPCQP) -> bool:
    """Whether the compiled loop takes this batch: numba is installed and the QP's tensors are float64
    on the CPU (the loop reads their memory)."""
    return pdas_compiled.AVAILABLE and qp.H.device.type == "cpu" and qp.H.dtype == torch.float64


def _iterate(qp: MPCQP, mask: Tensor, tol: float, max_iter: int, c: float):
    """The batched torch iterations from the normalised ``mask (n, m)``: ``(u, sigma, lam, residual,
    bound, solved, exact, active, iterations)`` as :func:`~torch_rlmpc.solvers.pdas_compiled.solve_batch`
    returns them (unsolved samples: zeros, an infinite residual and bound, False)."""
    n, m, nu, m2 = qp.n, qp.m, qp.nu, qp.m2
    dt, dev = qp.H.dtype, qp.H.device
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
            solved[j], solved_on[j], exact[j] = True, mask[passed], fac.well_at(passed)
        go_on = ok & ~passed
        if not bool(go_on.any()):
            break
        if not bool(go_on.all()):
            sub, uu, ss, ll, idx = sub.select(go_on), uu[go_on], ss[go_on], ll[go_on], idx[go_on]
            slack = slack[go_on]
        mask = pdas_mask(sub, uu, ss, ll, float(c), slack)
    return u, sigma, lam, residual, bound, solved, exact, solved_on, iters


SMALL_TRIES = 1
"""Exact solves (the warm start, then primal-dual active-set updates) before a QP of the small path
goes to DAQP (measured: see the docs/speed.md)."""


def solve_active_host(qp: SmallQP, warm_start: Optional[np.ndarray], tol: float, accept_tol: float, max_iter: int,
                      c: float, use_daqp: bool, fallback: bool = True, compiled: bool = False,
                      compiled_max_iter: int = 10) -> Optional[HostSolution]:
    """The small-batch host entry: certified exact solutions of every QP of the batch, or None.

    Tries the warm start ``(n, m)`` bool (None: the unconstrained solution), then DAQP's active set
    (without DAQP: up to ``max_iter`` primal-dual active-set updates). One QP of a cached theta takes
    the same steps on the factorisations cached per active set
    (:func:`~torch_rlmpc.qp.small_kkt.solve_on`) and the dense residual. None (the batch declined:
    the torch entry solves it) where a QP does not pass at ``tol`` or its largest violation exceeds
    ``FAST_ACCEPT * accept_tol`` (:func:`~torch_rlmpc.qp.tolerances.fast_accepts`). ``fallback``: the solution reports a ``fallback (n,)`` mask, as
    :func:`solve_active`'s does. ``compiled`` (numba installed): the compiled loop's
    ``compiled_max_iter`` iterations first, then DAQP's sets (:func:`_solve_host_compiled`)."""
    if compiled and pdas_compiled.AVAILABLE:
        return _solve_host_compiled(qp, warm_start, tol, accept_tol, compiled_max_iter, c, use_daqp, fallback)
    n = qp.n
    tries = int(max_iter)
    if use_daqp and tries > SMALL_TRIES:
        tries = SMALL_TRIES
    if n == 1 and tries <= 1 and use_daqp and qp.param is not None and qp.dh is not None:
        return _solve_one(qp, warm_start, tol, accept_tol, fallback)
    mask = host.normalise(qp, np.zeros((n, qp.k.m), dtype=bool) if warm_start is None else warm_start)
    pieces = []                     # (indices into the batch or None for all of it, the parts solved there)
    idx = None
    sub = qp
    iters = 0
    # the path taken depends on the inputs only, never on what the caches hold: a resumed run
    # repeats its solves bit for bit (a skip of warm starts "from another theta", keyed on the
    # solves seen before, was measured 9% faster in learning and removed for this reason)
    for it in range(tries if tries > 1 else 1):
        iters = it + 1
        u, s, lam, well = host.solve_on(sub, mask)
        res, num, slack = host.residual(sub, u, s, lam)
        passed = well & (res <= tol)
        if host.all_true(passed):
            pieces.append((idx, (u, s, lam, mask, res, num, slack)))
            sub = None
            break
        if passed.shape[0] > 1 and rany(passed):      # (one QP that did not pass: none did)
            go = ~passed
            at = np.arange(n) if idx is None else idx
            pieces.append((at[passed], [p[passed] for p in (u, s, lam, mask, res, num, slack)]))
            sub, u, s, lam, slack, idx, mask = select_qp(sub, go), u[go], s[go], lam[go], slack[go], at[go], mask[go]
        if it + 1 < tries:
            mask = pdas_mask(sub, u, s, lam, c, slack)
    if sub is not None:
        if not use_daqp:
            return None
        guess, found = daqp_active_sets_host(sub)
        if not host.all_true(found):
            return None
        guess = host.normalise(sub, guess)
        u, s, lam, well = host.solve_on(sub, guess)
        res, num, slack = host.residual(sub, u, s, lam)
        if not host.all_true(well & (res <= tol)):
            return None
        pieces.append((idx, (u, s, lam, guess, res, num, slack)))
    u, s, lam, mask, res, num, slack = _gathered(pieces, n)
    if not host.all_true(fast_accepts(num, accept_tol)):
        return None                # the scaled check decides this one (torch path)
    return HostSolution(u=u, sigma=s, lam=lam, mask=mask, residual=res, bound=num, iterations=iters, slack=slack,
                        fallback=fallback)


def _solve_host_compiled(qp: SmallQP, warm_start: Optional[np.ndarray], tol: float, accept_tol: float,
                         max_iter: int, c: float, use_daqp: bool, fallback: bool) -> Optional[HostSolution]:
    """:func:`solve_active_host` by the compiled loop: ``max_iter`` iterations from the warm start,
    DAQP's set and one exact pass for the QPs that did not pass exactly, None where any QP still
    does not (or its largest violation exceeds ``FAST_ACCEPT * accept_tol``)."""
    n, m = qp.n, qp.k.m
    out = pdas_compiled.solve_arrays(qp, np.zeros((n, m), dtype=bool) if warm_start is None else warm_start,
                                     tol, c, max_iter)
    u, s, lam, res, num, solved, exact, act, iters, slack = out
    ok = solved & exact
    if not host.all_true(ok):
        if not use_daqp:
            return None
        j = np.flatnonzero(~ok)
        sub = qp if n == 1 else select_qp(qp, j)
        guess, found = daqp_active_sets_host(sub)
        if not host.all_true(found):
            return None
        part = pdas_compiled.solve_arrays(sub, guess, tol, c, 1)
        if not host.all_true(part[5] & part[6]):
            return None
        for full, p in zip((u, s, lam, res, num, act, slack), (part[0], part[1], part[2], part[3], part[4], part[7],
                                                               part[9])):
            full[j] = p
    if not host.all_true(fast_accepts(num, accept_tol)):
        return None                # the scaled check decides this one (torch path)
    return HostSolution(u=u, sigma=s, lam=lam, mask=act, residual=res, bound=num, iterations=iters, slack=slack,
                        fallback=fallback)


def _solve_one(qp: SmallQP, warm_start: Optional[np.ndarray], tol: float, accept_tol: float,
               fallback: bool) -> Optional[HostSolution]:
    """:func:`solve_active_host` of one QP of a cached theta with DAQP and one try: the same steps (the
    warm start ``(1, m)`` or None, then DAQP's set) on 1-D arrays and floats
    (:func:`~torch_rlmpc.qp.small_kkt.solve_one`, :func:`~torch_rlmpc.qp.small_kkt.residual_one`)."""
    mask, key = host.normalise_one(qp, np.zeros((1, qp.k.m), dtype=bool) if warm_start is None else warm_start)
    z, lam, well = host.solve_one(qp, mask[0], key)
    res, num, slack = host.residual_one(qp, z, lam)
    if not (well and res <= tol):
        guess = daqp_active_set_host(qp)
        if guess is None:
            return None
        mask, key = host.normalise_one(qp, guess[None])
        z, lam, well = host.solve_one(qp, mask[0], key)
        res, num, slack = host.residual_one(qp, z, lam)
        if not (well and res <= tol):
            return None
    if not fast_accepts(num, accept_tol):
        return None                # the scaled check decides this one (torch path)
    n_u = qp.k.n_u
    return HostSolution(u=z[:n_u][None], sigma=z[n_u:][None], lam=lam[None], mask=mask, residual=np.array([res]),
                        bound=np.array([num]), iterations=1, slack=slack[None], fallback=fallback)


def _gathered(pieces, n: int):
    """The parts of the pieces ``(indices or None, parts)`` placed in batch order: arrays ``(n, ...)``."""
    if len(pieces) == 1 and pieces[0][0] is None:
        return pieces[0][1]         # one piece covering the batch in order (always for one QP)
    out = [np.empty((n,) + p.shape[1:], dtype=p.dtype) for p in pieces[0][1]]
    for at, parts in pieces:
        for o, p in zip(out, parts):
            o[at] = p
    return out
