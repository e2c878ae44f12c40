"""The SQP's own reasons for a status other than OK (next to the QP's :class:`~torch_rlmpc.qp.status.FailureReason`).

A sample of an SQP solve is OK only at a converged point: its QP subproblem solved OK and the
nonlinear KKT residual (:func:`torch_rlmpc.sqp.loop.nlp_residual`) at most the SQP's ``tol``.
Otherwise it is INACCURATE with :attr:`SQPReason.MAX_ITER` (a finite point, not converged within the
iteration limit) or :attr:`SQPReason.STALLED` (its residual stopped decreasing above tol), or FAILED with the QP's reason (a subproblem that could not be solved) or
:attr:`SQPReason.MODEL_NOT_FINITE` (the model returned NaN or inf along the trajectory).

The values start at 100 so that they never collide with the QP's; their sentences are added to
:data:`~torch_rlmpc.qp.status.REASON_TEXT` so that failure messages name them.
"""
from __future__ import annotations

from enum import IntEnum

from torch_rlmpc.qp.status import REASON_TEXT


class SQPReason(IntEnum):
    """Per-sample reason of an SQP solve that is not OK (beyond the QP's own reasons)."""

    MAX_ITER = 101
    """Not converged within ``max_iter`` SQP iterations (status INACCURATE)."""
    MODEL_NOT_FINITE = 102
    """The model's value or Jacobian is not finite along the trajectory (status FAILED)."""
    STALLED = 103
    """The nonlinear KKT residual stayed above tol without decreasing for ``SQPSettings.stall``
    iterations (a rounding floor: status INACCURATE, stopped before ``max_iter``)."""


REASON_TEXT.update({
    SQPReason.MAX_ITER: ("the SQP did not converge within its iteration limit (max_iter): the nonlinear KKT "
                         "residual is above tol"),
    SQPReason.STALLED: ("the SQP stalled: the nonlinear KKT residual stopped decreasing above tol (a rounding "
                        "floor; loosen tol)"),
    SQPReason.MODEL_NOT_FINITE: "the model returned NaN or inf (or a non-finite Jacobian) along the trajectory",
})
