"""The SQP loop: linearise, condense, solve the QP with a registered backend, line search, repeat.

One iteration at the iterate ``p = (X, U, sigma)`` (batched, each sample on its own):

1. the model and its Jacobians along ``(X, U)`` (:meth:`~torch_rlmpc.sqp.models.ModelFunction.jacobians`);
2. the time-varying condensed QP of the linearised model (:func:`~torch_rlmpc.sqp.tvqp.build_tv_qp`):
   a Gauss-Newton SQP (the QP's Hessian is the cost's: positive definite, no second derivative of
   the model), solved by any backend through :func:`torch_rlmpc.solvers.registry.solve`, warm
   started with the previous iteration's active set;
3. the convergence test (:func:`~torch_rlmpc.sqp.nlp.nlp_residual`): the QP's scaled KKT residual
   (:func:`~torch_rlmpc.qp.residuals.kkt_residual`) at the iterate itself with the QP's duals, which
   is the nonlinear problem's KKT residual (the QP's gradient at the iterate is the exact reduced
   gradient: its maps are the model's first derivatives), together with the relative defects;
   a sample whose QP solved OK and whose residual is at most ``tol`` stops there, OK;
4. otherwise a step towards the QP's point that the l1 merit accepts (:mod:`torch_rlmpc.sqp.merit`;
   a rejected full step is first tried with its second-order correction, :func:`correction`).

Only the samples still running are linearised, condensed and solved (compact indexing): a sample
leaves the batch once it converged or failed, so no QP is solved again at a converged point.
A sample still running after ``max_iter`` iterations is INACCURATE with
:attr:`~torch_rlmpc.sqp.status.SQPReason.MAX_ITER`, one whose residual stopped decreasing above
``tol`` (a rounding floor) for ``stall`` iterations INACCURATE with ``STALLED``; one whose QP FAILED is FAILED with the QP's reason.
Warm start: ``inputs (n, N, nu)`` (e.g. :func:`shift` of the previous solution) as the first
iterate's inputs, its states simulated from s; the QP's active set ``warm_start (n, m)``.

The loop is written once over an array namespace (:mod:`torch_rlmpc.qp.xp`): a batch small enough for
the host at its start (:func:`~torch_rlmpc.sqp.host.host_solve`) runs it on numpy arrays, the model
and its Jacobians called on tensors viewing them (:mod:`torch_rlmpc.sqp.host`); any other batch on
tensors. The outcome is tensors either way.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable, Dict, NamedTuple, Optional, Tuple

import torch
from torch import Tensor

from torch_rlmpc.qp.condensed import MPCQP, QPConstants, cached_constants, inputs_of, trajectory_of
from torch_rlmpc.qp.masks import active_mask
from torch_rlmpc.qp.small_qp import consts
from torch_rlmpc.qp.xp import NP, TORCH, namespace_of
from torch_rlmpc.qp.status import FailureReason, QPSolution, SolveStatus
from torch_rlmpc.solvers.registry import Backend
from torch_rlmpc.sqp.host import host_solve, host_view, solve_linearised, solve_subproblem
from torch_rlmpc.sqp.layout import ThetaLayout
from torch_rlmpc.sqp.merit import directional, line_search, penalty
from torch_rlmpc.sqp.nlp import Iterate, cost, cost_gradient, costates, nlp_residual, slack_floor, state_gradient
from torch_rlmpc.sqp.status import SQPReason
from torch_rlmpc.sqp.tvqp import build_tv_qp


@dataclass
class SQPSettings:
    """The SQP's settings."""

    max_iter: int = 50
    """SQP iterations (QP solves) per solve at most."""
    tol: float = 1e-10
    """The nonlinear KKT residual (:func:`~torch_rlmpc.sqp.nlp.nlp_residual`) at which a sample has converged."""
    stall: int = 5
    """A sample whose residual has not fallen below ``STALL_FACTOR`` times its best for this many
    iterations stops, INACCURATE with :attr:`~torch_rlmpc.sqp.status.SQPReason.STALLED`."""
    correction: bool = True
    """Try the second-order correction of a rejected full step (:func:`correction`; False: backtrack only)."""

    def __post_init__(self):
        if isinstance(self.max_iter, bool) or not isinstance(self.max_iter, int) or self.max_iter < 1:
            raise ValueError(f"max_iter must be a positive integer, got {self.max_iter!r}")
        if not (isinstance(self.tol, (int, float)) and 0 < self.tol < 1):
            raise ValueError(f"tol must be a number in (0, 1), got {self.tol!r}")
        if isinstance(self.stall, bool) or not isinstance(self.stall, int) or self.stall < 1:
            raise ValueError(f"stall must be a positive integer, got {self.stall!r}")
        if not isinstance(self.correction, bool):
            raise ValueError(f"correction must be True or False, got {self.correction!r}")


@dataclass
class SQPOutcome:
    """What the loop returns (all detached, float64).

    Attributes:
        point: the final :class:`~torch_rlmpc.sqp.nlp.Iterate`; value: ``(n,)`` J there.
        lam: ``(n, m)`` the QP's duals there; nu: ``(n, N+1, nx)`` the costates of the dynamics.
        status, reason: ``(n,)`` int64; residual: ``(n,)`` the nonlinear KKT residual;
        iterations: ``(n,)`` int64, the QP solves each sample took.
        qp: the last QP subproblem; solution: its solution with the final point's ``u``, ``sigma``,
        duals, status, residual and reason in it.
    """

    point: Iterate
    value: Tensor
    lam: Tensor
    nu: Tensor
    status: Tensor
    reason: Tensor
    residual: Tensor
    iterations: Tensor
    qp: MPCQP
    solution: QPSolution


def shift(inputs: Tensor) -> Tensor:
    """A warm start from a previous solution's inputs ``(n, N, nu)``: shifted by one step, the last repeated."""
    return torch.cat([inputs[:, 1:], inputs[:, -1:]], dim=1)


def initial_iterate(layout: ThetaLayout, theta: Tensor, state: Tensor, action: Optional[Tensor],
                    inputs: Optional[Tensor], own: Optional[bool] = None) -> Iterate:
    """The first iterate: ``inputs`` (or zeros) clipped to the input bounds, with u_0 = a for Q(s, a),
    the states simulated from s and the smallest feasible slacks (``own``: the model's
    :meth:`~torch_rlmpc.sqp.models.ModelFunction.owns` of theta's model part, or None)."""
    pb = layout.problem
    n, dt, dev = state.shape[0], state.dtype, state.device
    U = state.new_zeros(n, pb.horizon, pb.nu) if inputs is None else inputs.to(dt).clone()
    U = torch.clamp(U, pb.tensor("u_lower", dt, dev), pb.tensor("u_upper", dt, dev))
    if action is not None:
        U[:, 0] = action
    X = layout.model.simulate(layout.model_params(theta), state, U, own)
    return Iterate(X=X, U=U, sigma=slack_floor(pb, layout.cost(theta), X))


def _merit(layout: ThetaLayout, params: Tensor, cp: Dict[str, Tensor], mu: Tensor, kc: QPConstants,
           own: Optional[bool] = None, seen: Optional[list] = None):
    """The l1 merit ``phi (n,)`` of :mod:`torch_rlmpc.sqp.merit` at an iterate (``params``:
    ``layout.model_params(theta)``, ``cp``: ``layout.cost(theta)``, ``kc``: the problem's
    :func:`~torch_rlmpc.qp.condensed.cached_constants` of V(s); ``own``: the model's
    :meth:`~torch_rlmpc.sqp.models.ModelFunction.owns` of ``params``, or None; ``seen``: a list
    ``[iterate, J (n,)]`` that each evaluation overwrites with its iterate and cost, or None)."""
    pb = layout.problem

    def phi(p: Iterate) -> Tensor:
        xp = namespace_of(p.X)                      # (the model takes and gives tensors)
        d = xp.from_torch(layout.model(params, xp.to_torch(p.X[:, :-1]), xp.to_torch(p.U), own=own)) - p.X[:, 1:]
        J = cost(pb, cp, p, kc)
        if seen is not None:
            seen[:] = p, J
        return J + mu * abs(d).sum((1, 2))          # (contiguous: the one reduction of flatten(1).sum(-1))
    return phi


def known_cost(seen: list, p: Iterate, problem, cost_params: Callable[[], Dict[str, Tensor]], kc: QPConstants) -> Tensor:
    """J at ``p`` ``(n,)``: the merit's own value where it evaluated this very iterate last (``seen``, as
    :func:`_merit` writes it: the accepted trial of a line search is the loop's next iterate; iterates
    are never written into), else :func:`~torch_rlmpc.sqp.nlp.cost` with ``cost_params()``, the cost
    parameters of p's rows (made only then)."""
    return seen[1] if seen[0] is p else cost(problem, cost_params(), p, kc)


def correction(layout: ThetaLayout, params: Tensor, cp: Dict[str, Tensor], kc: QPConstants, own: Optional[bool] = None):
    """The second-order correction of a step (:mod:`torch_rlmpc.sqp.merit`): ``iterate -> iterate`` with
    the iterate's inputs, the states re-simulated from its ``x_0`` by the model (no defects: the
    linearised dynamics' error, ``O(|step|^2)``, removed) and the smallest feasible slacks of those states.
    ``params``: ``layout.model_params(theta)``, ``cp``: ``layout.cost(theta)`` (in the iterates' namespace),
    which the caller has; ``kc``: the problem's constants of V(s) in that namespace; ``own``: the model's
    :meth:`~torch_rlmpc.sqp.models.ModelFunction.owns` of ``params``, or None."""
    pb = layout.problem

    def correct(t: Iterate) -> Iterate:
        xp = namespace_of(t.X)
        X = xp.from_torch(layout.model.simulate(params, xp.to_torch(t.X[:, 0]), xp.to_torch(t.U), own))
        return Iterate(X=X, U=t.U, sigma=slack_floor(pb, cp, X, kc))
    return correct


def _linearised(layout, params, p: Iterate, own: Optional[bool] = None):
    """The model along ``p`` and its linearisation ``x_{i+1} = A_i x_i + B_i u_i + b_i``: ``(A, B, b, gaps,
    finite)``, ``A (n, N, nx, nx)``, ``B (n, N, nx, nu)``, ``b (n, N, nx)``, ``gaps (n, N, nx)`` the defects'
    absolute values ``|model(x_i, u_i) - x_{i+1}|``, ``finite (n,)`` bool, or None where every sample's
    model and Jacobians are finite (a sample's that are not are zeros in A, B, b) (``params (n, pm)``:
    ``layout.model_params(theta)``; ``own``: the model's
    :meth:`~torch_rlmpc.sqp.models.ModelFunction.owns` of ``params``, or None). The arrays in p's namespace
    (the model is called on tensors); ``finite`` a tensor."""
    xp = namespace_of(p.X)
    f, A, B = layout.model.jacobians(params, xp.to_torch(p.X[:, :-1]), xp.to_torch(p.U), own)
    finite = None
    # a sum is finite only where every term is (an inf or NaN entry makes it inf or NaN): per sample only
    # where the sum is not (some entry is not finite, or the sum overflowed)
    if not bool(torch.isfinite(f.sum() + A.sum() + B.sum())):
        finite = torch.isfinite(torch.cat([f.flatten(1), A.flatten(1), B.flatten(1)], dim=1)).all(-1)
    if finite is not None and not bool(finite.all()):
        k = ~finite
        f, A, B = (torch.where(k.view(-1, *([1] * (t.dim() - 1))), torch.zeros_like(t), t) for t in (f, A, B))
    f, A, B = xp.from_torch(f), xp.from_torch(A), xp.from_torch(B)
    b = f - (A @ p.X[:, :-1, :, None])[..., 0] - (B @ p.U[..., None])[..., 0]
    return A, B, b, abs(f - p.X[:, 1:]), finite


class _Sub(NamedTuple):
    """A subproblem's QPs and solution: ``qp`` the :class:`~torch_rlmpc.qp.condensed.MPCQP` (tensors), the rest
    in the loop's namespace: ``src`` the QPs that the shared formulas read (qp itself, or the host's
    :class:`~torch_rlmpc.qp.small_qp.SmallQP`), ``u (k, n_u)``, ``sigma (k, m2)``, ``lam (k, m)``, ``status``,
    ``reason (k,)`` int64, ``res (k,)`` the iterate's nonlinear residual; ``checked``: theta's S is known to
    pass the host data check."""

    qp: MPCQP
    src: object
    u: Tensor
    sigma: Tensor
    lam: Tensor
    status: Tensor
    reason: Tensor
    res: Tensor
    checked: bool


def _subproblem(layout, A, B, b, cp, state, action, theta, backend, warm, p: Iterate, gaps, checked: bool, host: bool,
                finite: bool, kq: QPConstants, kc: QPConstants) -> _Sub:
    """The QPs of the linearisation ``(A, B, b)`` (:func:`_linearised`) at the iterate ``p`` of the samples
    running, solved, and p's :func:`~torch_rlmpc.sqp.nlp.nlp_residual` (a :class:`_Sub`; the arrays, ``cp``,
    ``state (k, nx)``, ``action (k, nu)`` or None, ``warm (k, m)`` bool or None in the loop's namespace,
    ``theta (k, p)`` a tensor): built, solved and checked on the host where ``host`` (a host solve:
    numpy arrays), ``finite`` (every sample's model and Jacobians are) and the host entry certifies them (:func:`~torch_rlmpc.sqp.host.solve_linearised`), else built in torch
    (``kq``, ``kc``: the cached constants of the QPs' kind and of V(s) as tensors) and solved by
    :func:`~torch_rlmpc.sqp.host.solve_subproblem` (``checked``: theta's S is known to pass the host
    data check)."""
    xp = namespace_of(b)
    got = solve_linearised(layout, A, B, b, cp, state, action, theta, backend, warm, p, gaps, checked) \
        if host and finite else None
    if got is not None:
        qp, hq, u, sigma, lam, res = got
        zeros = xp.full_int((u.shape[0],), 0, u)
        return _Sub(qp, hq, u, sigma, lam, zeros, zeros, res, True)
    T, F = xp.to_torch, xp.from_torch
    ta = None if action is None else T(action)
    qp = build_tv_qp(T(A), T(B), T(b), {key: T(v) for key, v in cp.items()}, T(state), ta, layout.problem, kq, kc)
    sol, checked = solve_subproblem(layout, qp, theta, backend, None if warm is None else T(warm), checked)
    res = nlp_residual(qp, p.map(T), sol.lam, T(gaps), action is not None)
    src = host_view(qp, layout, theta) if host else qp
    return _Sub(qp, src, F(sol.u), F(sol.sigma), F(sol.lam), F(sol.status), F(sol.reason), F(res), checked)


STALL_FACTOR = 0.99
"""A residual below this times the sample's best so far counts as progress."""

QP_BATCH_FIELDS = ("H", "q", "w", "const", "T", "hu", "hl", "c", "Tfull", "fixed_action")
"""The fields of an :class:`~torch_rlmpc.qp.condensed.MPCQP` with one entry per sample (the rest are shared)."""


def rows_of(t: Tensor, idx: Tensor) -> Tensor:
    """The samples ``idx (k,)`` of a batch-first tensor ``(n, ...)``; one row shared by all (n = 1 or a
    stride-0 expand, e.g. one theta for the batch) stays a stride-0 expand, so the model keeps its shared path."""
    if t.shape[0] == 1 or t.stride(0) == 0:
        return t[:1].expand(idx.shape[0], *t.shape[1:])
    return t[idx]


def _put_qp(full: Optional[MPCQP], owned: bool, idx: Tensor, part: MPCQP, n: int) -> Tuple[MPCQP, bool]:
    """Every sample's last QP, ``(qp, owned)``: ``part`` (of the samples ``idx``, ``n`` in all) itself
    while every sample still runs (each iteration's QP is a new one: nothing is copied), else ``part``
    written into ``full`` (``owned`` False: its per-sample fields are copied first, once)."""
    if part.q.shape[0] == n:
        return part, False
    if not owned:
        full = replace(full, **{k: getattr(full, k).clone() for k in QP_BATCH_FIELDS if getattr(full, k) is not None})
    for k in QP_BATCH_FIELDS:
        if getattr(full, k) is not None:
            getattr(full, k)[idx] = getattr(part, k)
    return full, True


def _step(layout: ThetaLayout, params: Tensor, cp: Dict[str, Tensor], p: Iterate, q: Iterate, lam: Tensor, A: Tensor,
          gaps: Tensor, mu: Tensor, grads: Tuple[Tensor, Tensor, Tensor], kc: QPConstants,
          correct: bool = True, own: Optional[bool] = None, seen: Optional[list] = None) -> Tuple[Iterate, Tensor]:
    """The globalised step of the k samples still running from ``p`` towards the QP's point ``q``
    (``params (k, pm)``: ``layout.model_params(theta)``, ``cp``: ``layout.cost(theta)``, ``lam (k, m)``,
    ``A (k, N, nx, nx)``, ``gaps (k, N, nx)`` the defects' absolute values, ``mu (k,)``;
    ``grads``: :func:`~torch_rlmpc.sqp.nlp.cost_gradient` at ``p``, which the loop has; ``kc``: the
    problem's :func:`~torch_rlmpc.qp.condensed.cached_constants` of V(s);
    ``correct``: try the second-order correction of a rejected full step; ``own``: the model's
    :meth:`~torch_rlmpc.sqp.models.ModelFunction.owns` of ``params``, or None; ``seen``: the
    loop's ``[iterate, J]`` of :func:`known_cost`, read for ``p`` and written by the merit): ``(next iterate, mu (k,))``."""
    pb = layout.problem
    mu = penalty(mu, costates(pb, A, state_gradient(pb, cp, q.X, kc), lam, kc))
    l1 = gaps.sum((1, 2))                     # (contiguous: the one reduction of flatten(1).sum(-1))
    slope = directional(grads, p, q, l1, mu)
    phi0 = (cost(pb, cp, p, kc) if seen is None else known_cost(seen, p, pb, lambda: cp, kc)) + mu * l1
    nxt, _, _ = line_search(_merit(layout, params, cp, mu, kc, own, seen), p, q, phi0, slope,
                            correct=correction(layout, params, cp, kc, own) if correct else None)
    return nxt, mu


def solve_sqp(layout: ThetaLayout, theta: Tensor, state: Tensor, action: Optional[Tensor], backend: Backend,
              settings: SQPSettings, inputs: Optional[Tensor] = None,
              warm_start: Optional[Tensor] = None) -> SQPOutcome:
    """Solve a batch of nonlinear MPCs by SQP (no autograd; see :mod:`torch_rlmpc.sqp.sensitivity`).

    Each iteration linearises, builds and solves the QPs of the samples still running only (a
    sample that converged or failed leaves the batch: compact indexing).

    Args:
        layout: theta's layout (problem and model); theta: ``(n, p)`` float64.
        state: ``(n, nx)``; action: ``(n, nu)`` for Q(s, a), or None for V(s).
        backend: the QP backend; settings: :class:`SQPSettings`.
        inputs: ``(n, N, nu)`` the first iterate's inputs (a warm start), or None (zeros).
        warm_start: ``(n, m)`` bool, the first QP's active-set guess.
    """
    with torch.no_grad():
        theta, state = theta.detach(), state.detach()
        action = None if action is None else action.detach()
        pb, n, dev = layout.problem, state.shape[0], state.device
        kc = cached_constants(pb, False, state.dtype, dev)     # (V(s)'s: the NLP's cost terms)
        kq = kc if action is None else cached_constants(pb, True, state.dtype, dev)     # (the QPs' kind)
        own = layout.model.owns(layout.model_params(theta))    # (every model call below: autograd off)
        host = host_solve(n, state, backend, layout)     # (the loop on numpy arrays: only the model in torch)
        xp = NP if host else TORCH
        F, T = xp.from_torch, xp.to_torch                # (tensors to the loop's arrays and back)
        kx = consts(pb, False) if host else kc           # (V(s)'s constants in the loop's namespace)
        fixed = action is not None
        seen = [None, None]                 # the merit's last iterate and its J (known_cost)
        p0 = initial_iterate(layout, theta, state, action, inputs, own)
        p = p0.map(F)
        state_x, action_x = F(state), None if action is None else F(action)
        like = p.X
        status = xp.full_int((n,), int(SolveStatus.INACCURATE), like)
        reason = xp.full_int((n,), int(SQPReason.MAX_ITER), like)
        iterations = xp.full_int((n,), 0, like)
        mu = xp.zeros((n,), like)
        residual = xp.full((n,), float("inf"), like)
        best = xp.full((n,), float("inf"), like)
        since = xp.full_int((n,), 0, like)         # iterations without progress
        lam = final_qp = None
        nu = xp.zeros((n, pb.horizon + 1, pb.nx), like)          # written at each sample's last iteration
        owned = False                   # whether final_qp's per-sample fields are the loop's own copies
        s_checked = False               # whether theta's S passed the host data check (host.solve_subproblem)
        mask = None if warm_start is None else xp.copy(F(warm_start))
        run = xp.arange(n, like)                       # the samples still running
        for k in range(settings.max_iter):
            if k == 0 or run.shape[0] < n:     # (while every sample runs, the first iteration's rows)
                idx = T(run)
                th, st = rows_of(theta, idx), state_x[run]
                ac = None if action is None else action_x[run]
                cp, params = _cost_arrays(layout, th, F), layout.model_params(th)
            pk = p if run.shape[0] == n else p.take(run)   # (nothing writes into an iterate's arrays)
            A, B, b, gaps, finite = _linearised(layout, params, pk, own)
            sub = _subproblem(layout, A, B, b, cp, st, ac, th, backend, None if mask is None else mask[run], pk,
                              gaps, s_checked, host, finite is None, kq, kc)
            s_checked, res = sub.checked, sub.res
            grads = cost_gradient(pb, cp, pk, kx)
            if lam is None:
                lam = xp.zeros((n, sub.lam.shape[1]), like)
            lam[run], residual[run], iterations[run] = sub.lam, res, k + 1
            final_qp, owned = _put_qp(final_qp, owned, idx, sub.qp, n)
            failed = sub.status == int(SolveStatus.FAILED)
            if finite is not None:
                finite = F(finite)
                failed = failed | ~finite
            conv = ~failed & (sub.status == int(SolveStatus.OK)) & (res <= settings.tol)
            status[run[conv]], reason[run[conv]] = int(SolveStatus.OK), int(FailureReason.NONE)
            if bool(failed.any()):
                why = sub.reason if finite is None else xp.where(finite, sub.reason, int(SQPReason.MODEL_NOT_FINITE))
                status[run[failed]], reason[run[failed]] = int(SolveStatus.FAILED), why[failed]
            better = res < STALL_FACTOR * best[run]
            best[run] = xp.where(better, res, best[run])
            since[run] = (since[run] + 1) * ~better           # 0 where better
            stalled = ~conv & ~failed & (since[run] >= settings.stall)
            reason[run[stalled]] = int(SQPReason.STALLED)
            stop = conv | failed | stalled
            g = xp.flatnonzero(~stop)                     # positions (in run) that go on
            last = g.shape[0] == 0 or k + 1 == settings.max_iter
            if last or g.shape[0] < run.shape[0]:     # the costates of the samples that stop here (all: last)
                j = slice(None) if last else xp.flatnonzero(stop)
                nu[run[j]] = costates(pb, A, grads[0], sub.lam, kx)[j]
            if last:
                break
            if mask is None:
                mask = xp.falses((n, sub.lam.shape[1]), like)
            mask[run] = active_mask(sub.src, sub.u, sub.sigma, sub.lam)
            q = Iterate(X=trajectory_of(sub.src.c, sub.src.Tfull, sub.u), U=inputs_of(sub.u, ac, pb.nu), sigma=sub.sigma)
            if g.shape[0] == run.shape[0]:     # every running sample goes on: the rows it has
                params_g, cp_g, p_g = params, cp, pk
            else:
                th_g, p_g, q = rows_of(th, T(g)), pk.take(g), q.take(g)
                cp_g, params_g = _cost_arrays(layout, th_g, F), layout.model_params(th_g)
            nxt, mu_g = _step(layout, params_g, cp_g, p_g, q, sub.lam[g], A[g], gaps[g], mu[run[g]],
                              (grads[0][g], grads[1][g], grads[2][g]), kx, settings.correction, own, seen)
            run = run[g]               # (every sample still running: nxt is the whole batch, in order)
            p, mu[run] = nxt if run.shape[0] == n else p.put(run, nxt), mu_g
        value = known_cost(seen, p, pb, lambda: _cost_arrays(layout, theta, F), kx)
        return _outcome(p.map(T), *(T(a) for a in (value, lam, nu, status, reason, residual, iterations)),
                        final_qp, fixed)


def _cost_arrays(layout: ThetaLayout, theta: Tensor, F) -> Dict:
    """:meth:`~torch_rlmpc.sqp.layout.ThetaLayout.cost` of ``theta (n, p)`` in the loop's namespace
    (``F``: its ``from_torch``)."""
    return {key: F(v) for key, v in layout.cost(theta).items()}


def _outcome(point: Iterate, value, lam, nu, status, reason, residual, iterations, qp: MPCQP,
             fixed: bool) -> SQPOutcome:
    """The :class:`SQPOutcome` of the loop's final point and arrays (tensors: the per-sample results),
    its last QPs ``qp`` and whether u_0 was imposed (``fixed``)."""
    sigma = point.sigma
    sol = QPSolution(u=point.free_inputs(fixed), sigma=sigma, lam=lam, status=status, residual=residual,
                     iterations=int(iterations.max()), reason=reason)
    return SQPOutcome(point=point, value=value, lam=lam, nu=nu, status=status, reason=reason, residual=residual,
                      iterations=iterations, qp=qp, solution=sol)
