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
of the batch or declines it (None: the torch entry then solves it). On the CPU both run the same
compiled loop (:mod:`torch_rlmpc.solvers.pdas_compiled`, one QP at a time in machine code) on the
QP's arrays, and hand what it leaves to DAQP's active set and one more pass of the loop; the torch
entry then goes on to the interior point, the host entry declines. The torch entry's batched torch
iterations (:func:`_iterate`: the active-set rule :func:`~torch_rlmpc.qp.masks.pdas_mask`, the
normalisation :func:`~torch_rlmpc.qp.masks.normalise`, the reduced system
:func:`~torch_rlmpc.qp.reduced.system_parts`, the residual :func:`~torch_rlmpc.qp.residuals.relative_parts`)
remain for tensors on other devices, float32, the backend's ``compiled=False`` and an install
without numba (where the host entry declines every batch).

The compiled loop restates the rule, the normalisation, the reduced system and the residual as
loops (numba compiles loops over arrays, not the array-namespace code of qp/);
tests/test_compiled_loop.py holds it to the torch forms iteration by iteration.
"""
from __future__ import annotations

from typing import Optional

import numpy as np
import torch
from torch import Tensor

from torch_rlmpc.solvers import pdas_compiled
from torch_rlmpc.solvers.arrays import QPArrays
from torch_rlmpc.solvers.daqp_backend import daqp_active_sets, daqp_active_sets_host
from torch_rlmpc.solvers.ipm import solve_ipm
from torch_rlmpc.qp.kkt import (QPSolution, SolveStatus, normalise, pdas_mask, relative_parts, relative_residual,
                                solve_reduced, status_of)
from torch_rlmpc.qp.condensed import MPCQP
from torch_rlmpc.qp.status import HostSolution
from torch_rlmpc.qp.small_qp import SmallQP, all_true, select_qp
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
        compiled_max_iter: the compiled loop's iterations (in place of ``max_iter``); its second
            phase is the host entry's (``pdas_batch``'s ``flips``), not taken here.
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
            if compiled:          # the host entry's straggler pass, on the sub-batch's numpy views
                found, part = daqp_pass(QPArrays(sub), tol, c)
                uu, ss, ll, res, num, ok, ex, guess = (torch.from_numpy(a) for a in part[:8])
                passed = torch.from_numpy(found) & ok
                ex = ex[passed]
            else:
                guess, found = daqp_active_sets(sub)
                passed = found
                if bool(found.any()):
                    guess = normalise(sub, guess)
                    uu, ss, ll, ok, fac = solve_reduced(sub, guess, check=False)
                    res, num = relative_residual(sub, uu, ss, ll, with_bound=True)
                    passed = found & ok & (res <= tol)
                    ex = fac.well_at(passed)
            if bool(passed.any()):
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


def daqp_pass(arrays, tol: float, c: float):
    """The stragglers' pass of both entries: DAQP's active sets of the QPs of ``arrays`` (a
    :class:`~torch_rlmpc.qp.small_qp.SmallQP` or :class:`~torch_rlmpc.solvers.arrays.QPArrays`), then one
    pass of the compiled loop on them (the exact solve and its check): ``(found (n,), solve_arrays's
    tuple)``; a QP DAQP found no set for keeps its pass's (unsolved or not) result, and is not taken."""
    guess, found = daqp_active_sets_host(arrays)
    return found, pdas_compiled.solve_arrays(arrays, guess, tol, c, 1)


def solve_active_host(qp: SmallQP, warm_start: Optional[np.ndarray], tol: float, accept_tol: float, max_iter: int,
                      c: float, use_daqp: bool, fallback: bool = True, flips: int = 0) -> Optional[HostSolution]:
    """The small-batch host entry: certified exact solutions of every QP of the batch, or None.

    The compiled loop (:func:`~torch_rlmpc.solvers.pdas_compiled.solve_arrays`, the torch entry's
    kernel) runs ``max_iter`` exact solves from the warm start ``(n, m)`` bool (None: the
    unconstrained solution), then at most ``flips`` changing one row each; a QP that did not pass
    exactly gets DAQP's active set
    (:func:`~torch_rlmpc.solvers.daqp_backend.daqp_active_sets_host`) and one more pass on it. None
    (the batch declined: the torch entry solves it) where numba is not installed, where a QP still
    does not pass at ``tol`` on a well-posed set, or where its largest violation exceeds
    ``FAST_ACCEPT * accept_tol`` (:func:`~torch_rlmpc.qp.tolerances.fast_accepts`). ``fallback``: the
    solution reports a ``fallback (n,)`` mask, as :func:`solve_active`'s does."""
    if not pdas_compiled.AVAILABLE:
        return None
    n, m = qp.n, qp.k.m
    out = pdas_compiled.solve_arrays(qp, np.zeros((n, m), dtype=bool) if warm_start is None else warm_start,
                                     tol, c, max_iter, flips)
    u, s, lam, res, num, solved, exact, act, iters, slack = out
    ok = solved & exact
    if not all_true(ok):
        if not use_daqp:
            return None
        j = np.flatnonzero(~ok)
        found, part = daqp_pass(qp if n == 1 else select_qp(qp, j), tol, c)
        if not all_true(found) or not all_true(part[5] & part[6]):
            return None
        for full, p in zip((u, s, lam, res, num, act, slack), (part[0], part[1], part[2], part[3], part[4], part[7],
                                                               part[9])):
            full[j] = p
    if not all_true(fast_accepts(num, accept_tol)):
        return None                # the scaled check decides this one (torch path)
    return HostSolution(u=u, sigma=s, lam=lam, mask=act, residual=res, bound=num, iterations=iters, slack=slack,
                        fallback=fallback)
