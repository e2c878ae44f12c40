"""What a solve's per-sample outcome can be: statuses, reasons, their messages, and the solution record.

See :func:`torch_rlmpc.qp.kkt.certify` for what each status means.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import Tensor


EXCLUDED = (1, 2, 3)
"""The :class:`FailureReason` values (S_NOT_PSD, HESSIAN_NOT_PD, NOT_FINITE) whose QPs are not solved."""


class SolveStatus(IntEnum):
    """Per-sample status of a solve."""

    OK = 0
    """The exact solution on a well-posed active set, passing the scaled KKT check."""
    INACCURATE = 1
    """A finite point that is not certified: its KKT residual exceeds the tolerance, or no well-posed
    active set reproduces it (its derivative cannot be trusted)."""
    FAILED = 2
    """No usable point: a non-convex QP, non-finite data or solution, or a solver failure far from a
    solution. Results of FAILED samples are NaN."""


class FailureReason(IntEnum):
    """Per-sample reason of a status other than OK (``NONE`` for OK samples)."""

    NONE = 0
    S_NOT_PSD = 1
    HESSIAN_NOT_PD = 2
    NOT_FINITE = 3
    SOLVER_FAILED = 4
    KKT_VIOLATED = 5
    DEGENERATE = 6
    ILL_CONDITIONED = 7
    # the SQP's own (torch_rlmpc.sqp; from 100 so that they never collide with the QP's)
    SQP_MAX_ITER = 101
    """Not converged within ``max_iter`` SQP iterations (status INACCURATE)."""
    SQP_MODEL_NOT_FINITE = 102
    """The model's value or Jacobian is not finite along the trajectory (status FAILED)."""
    SQP_STALLED = 103
    """The nonlinear KKT residual stayed above tol without decreasing for ``SQPSettings.stall``
    iterations (a rounding floor: status INACCURATE, stopped before ``max_iter``)."""


REASON_TEXT: Dict[int, str] = {
    FailureReason.NONE: "ok",
    FailureReason.S_NOT_PSD: "the QP is not convex: the terminal cost S is not positive semidefinite",
    FailureReason.HESSIAN_NOT_PD: ("the condensed Hessian is not (numerically) positive definite: the QP is not convex, "
                                   "or too ill-conditioned to factor (e.g. an unstable A over a long horizon)"),
    FailureReason.NOT_FINITE: "the QP's data are not finite (overflow: e.g. an unstable A over a long horizon)",
    FailureReason.SOLVER_FAILED: "the solver returned no usable point (failed factorisation or no finite solution)",
    FailureReason.KKT_VIOLATED: "the KKT conditions do not hold at the returned point (residual above accept_tol)",
    FailureReason.DEGENERATE: ("no well-posed active set reproduces the point (linearly dependent or "
                               "ill-conditioned active rows): its derivative cannot be trusted"),
    FailureReason.ILL_CONDITIONED: ("the condensed Hessian is too ill-conditioned (condition number above 1e12, e.g. "
                                    "an unstable A over a long horizon): its solution and derivative cannot be trusted"),
    FailureReason.SQP_MAX_ITER: ("the SQP did not converge within its iteration limit (max_iter): the nonlinear KKT "
                                 "residual is above tol"),
    FailureReason.SQP_STALLED: ("the SQP stalled: the nonlinear KKT residual stopped decreasing above tol (a rounding "
                                "floor; loosen tol)"),
    FailureReason.SQP_MODEL_NOT_FINITE: "the model returned NaN or inf (or a non-finite Jacobian) along the trajectory",
}
"""A sentence per :class:`FailureReason`."""


class MPCSolveError(RuntimeError):
    """Raised by :class:`~torch_rlmpc.mpc.ParametricMPC` with ``on_failure="raise"`` when samples are not OK.

    Attributes:
        indices: the batch indices of the samples that are not OK.
        status: their :class:`SolveStatus` values; ``reasons``: their :class:`FailureReason` values.
    """

    def __init__(self, message: str, indices: Sequence[int] = (), status: Sequence[int] = (),
                 reasons: Sequence[int] = ()):
        super().__init__(message)
        self.indices, self.status, self.reasons = list(indices), list(status), list(reasons)


class MPCSolveWarning(RuntimeWarning):
    """Warned by :class:`~torch_rlmpc.mpc.ParametricMPC` with ``on_failure="warn"`` when samples are not OK."""


def describe_failures(status: Tensor, reason: Optional[Tensor], residual: Optional[Tensor] = None,
                      limit: int = 8) -> Tuple[str, List[int]]:
    """A message naming the samples that are not OK and why, and their indices."""
    st = status.detach().cpu()
    idx = (st != int(SolveStatus.OK)).nonzero().flatten().tolist()
    rs = reason.detach().cpu() if reason is not None else None
    parts = []
    for i in idx[:limit]:
        text = REASON_TEXT.get(int(rs[i]), "unknown") if rs is not None else "see status"
        r = None if residual is None else float(residual[i])
        res = "" if r is None or not math.isfinite(r) else f", residual {r:.3g}"
        parts.append(f"sample {i}: {SolveStatus(int(st[i])).name} ({text}{res})")
    more = f"; and {len(idx) - limit} more" if len(idx) > limit else ""
    return f"{len(idx)} of {st.numel()} MPC solves are not OK: " + "; ".join(parts) + more, idx


@dataclass
class QPSolution:
    """Solution of a batch of structured QPs.

    Attributes:
        u: ``(n, n_u)`` free inputs.
        sigma: ``(n, m2)`` slacks.
        lam: ``(n, m)`` inequality duals (row order of :class:`~torch_rlmpc.problem.RowLayout`; 0 on absent rows).
        status: ``(n,)`` int64, values of :class:`SolveStatus`.
        residual: ``(n,)`` the KKT residual the status was judged by: :func:`kkt_residual`, except
            for exact active-set solutions whose :func:`relative_residual` (times its scale) bounds it
            far below the tolerance, which keep the latter (a backend's own, uncertified solution
            holds its :func:`relative_residual`).
        iterations: iterations used by the backend.
        fallback: ``(n,)`` bool, samples the ``"active"`` backend handed to the interior point (None
            for the other backends).
        reason: ``(n,)`` int64 :class:`FailureReason` (set by :func:`certify`; None before).
        mask: ``(n, m)`` bool, the (normalised, well-posed) active set whose exact solution is the
            point (to ``accept_tol``), where ``exact``; None when unknown. A differentiable solve
            differentiates the system on it.
        exact: ``(n,)`` bool, ``mask`` is well-posed and reproduces the point.
        bound: ``(n,)`` the largest absolute KKT violation of an exact solution (the numerator of
            :func:`relative_residual`; inf where unknown), or None: :func:`certify` skips the scaled
            check where it is far below the tolerance (it bounds every term of that check).
    """

    u: Tensor
    sigma: Tensor
    lam: Tensor
    status: Tensor
    residual: Tensor
    iterations: int
    fallback: Optional[Tensor] = None
    reason: Optional[Tensor] = None
    mask: Optional[Tensor] = None
    exact: Optional[Tensor] = None
    bound: Optional[Tensor] = None

    def replace(self, **changes) -> "QPSolution":
        d = dict(self.__dict__)
        d.update(changes)
        return QPSolution(**d)


@dataclass
class HostSolution:
    """What a backend's small-batch host entry returns: certified exact solutions of every QP of a
    :class:`~torch_rlmpc.qp.small_qp.SmallQP` batch of n (the host form of :class:`QPSolution`, every
    sample OK; numpy arrays).

    Attributes:
        u: ``(n, n_u)`` free inputs; sigma: ``(n, m2)`` slacks; lam: ``(n, m)`` duals (not yet canonical).
        mask: ``(n, m)`` bool, the active set each solution is exact on.
        residual: ``(n,)`` relative KKT residual; bound: ``(n,)`` its numerator (largest absolute violation).
        iterations: exact solves of the longest-running sample.
        slack: ``(n, m)`` ``h - G z`` at the solution.
        fallback: whether the backend reports a ``fallback (n,)`` mask (all False here), as its torch
            entry's :class:`QPSolution` does.
    """

    u: np.ndarray
    sigma: np.ndarray
    lam: np.ndarray
    mask: np.ndarray
    residual: np.ndarray
    bound: np.ndarray
    iterations: int
    slack: np.ndarray
    fallback: bool = False


def status_of(residual: Tensor, accept_tol: float, failed: Optional[Tensor] = None) -> Tensor:
    """``(n,)`` int64 :class:`SolveStatus`: OK at most ``accept_tol``, INACCURATE above, FAILED when
    not finite or ``failed``. (A backend's preliminary status; :func:`certify` decides the final one.)"""
    st = torch.full(residual.shape, int(SolveStatus.OK), dtype=torch.int64, device=residual.device)
    st = torch.where(residual > accept_tol, torch.full_like(st, int(SolveStatus.INACCURATE)), st)
    bad = ~torch.isfinite(residual)
    if failed is not None:
        bad = bad | failed
    return torch.where(bad, torch.full_like(st, int(SolveStatus.FAILED)), st)
