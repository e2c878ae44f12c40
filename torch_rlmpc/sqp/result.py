"""What an SQP solve returns: :class:`SQPResult`, an :class:`~torch_rlmpc.result.MPCResult` with the SQP's own fields."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import torch
from torch import Tensor

from torch_rlmpc.qp.condensed import slacks_of
from torch_rlmpc.qp.status import SolveStatus
from torch_rlmpc.result import MPCResult
from torch_rlmpc.sqp.loop import SQPOutcome, shift


@dataclass
class SQPResult(MPCResult):
    """An :class:`~torch_rlmpc.result.MPCResult` of a nonlinear MPC (``qp`` is the last QP
    subproblem, ``solution`` its solution with the final point in it), and:

    Attributes:
        iterations: ``(B,)`` int64, the SQP iterations (QP solves) of each sample.
        costates: ``(B, N+1, nx)`` the costates of the dynamics at the final point (``costates[:, 0]``
            is dV/ds where OK).
        duals: ``(B, m)`` the duals of the QP rows at the final point.
    """

    iterations: Optional[Tensor] = None
    costates: Optional[Tensor] = field(default=None, repr=False)
    duals: Optional[Tensor] = field(default=None, repr=False)

    def shifted(self) -> Tensor:
        """A warm start for the next solve (the plant one step on): the inputs shifted by one step,
        ``(B, N, nu)`` (pass it as ``inputs=``)."""
        return shift(self.inputs.detach())


def sqp_result(outcome: SQPOutcome, value: Tensor, problem) -> SQPResult:
    """The result of an outcome, with ``value (B,)`` (J, possibly with its derivative attached):
    FAILED samples' outputs are NaN."""
    p = outcome.point
    failed = outcome.status == int(SolveStatus.FAILED)
    slacks = slacks_of(p.sigma, problem.bounded, problem.horizon, problem.nx)
    outs = [value, p.U, p.X, slacks]
    if bool(failed.any()):
        outs = [torch.where(failed.view(-1, *([1] * (o.dim() - 1))), torch.full_like(o, float("nan")), o)
                for o in outs]
    value, inputs, states, slacks = outs
    return SQPResult(value=value, action=inputs[:, 0, :], states=states, inputs=inputs, slacks=slacks,
                     status=outcome.status, residual=outcome.residual, qp=outcome.qp, solution=outcome.solution,
                     reason=outcome.reason, iterations=outcome.iterations, costates=outcome.nu, duals=outcome.lam)
