"""The SQP's own reasons for a status other than OK (next to the QP's :class:`~torch_rlmpc.qp.status.FailureReason`).

A sample of an SQP solve is OK only at a converged point: its QP subproblem solved OK and the
nonlinear KKT residual (:func:`torch_rlmpc.sqp.nlp.nlp_residual`) at most the SQP's ``tol``.
Otherwise it is INACCURATE with :attr:`SQPReason.MAX_ITER` (a finite point, not converged within the
iteration limit) or :attr:`SQPReason.STALLED` (its residual stopped decreasing above tol), or FAILED with the QP's reason (a subproblem that could not be solved) or
:attr:`SQPReason.MODEL_NOT_FINITE` (the model returned NaN or inf along the trajectory).

They are members of :class:`~torch_rlmpc.qp.status.FailureReason` (from 101, so that they never
collide with the QP's), with their sentences in :data:`~torch_rlmpc.qp.status.REASON_TEXT`; this
module names them for the SQP.
"""
from __future__ import annotations

from enum import IntEnum

from torch_rlmpc.qp.status import FailureReason


class SQPReason(IntEnum):
    """Per-sample reason of an SQP solve that is not OK (beyond the QP's own reasons); the same
    values as :class:`~torch_rlmpc.qp.status.FailureReason`'s ``SQP_*`` members."""

    MAX_ITER = int(FailureReason.SQP_MAX_ITER)
    """Not converged within ``max_iter`` SQP iterations (status INACCURATE)."""
    MODEL_NOT_FINITE = int(FailureReason.SQP_MODEL_NOT_FINITE)
    """The model's value or Jacobian is not finite along the trajectory (status FAILED)."""
    STALLED = int(FailureReason.SQP_STALLED)
    """The nonlinear KKT residual stayed above tol without decreasing (status INACCURATE)."""
