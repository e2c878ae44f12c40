"""What a solve returns: :class:`MPCResult`, and :class:`LazyResult`, the small path's form of it.

Its own module, the layer's data: :func:`torch_rlmpc.solve.mpc_result` assembles the torch path's
results and :func:`torch_rlmpc.solve.host_result` the small (host) path's.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import torch
from torch import Tensor

from torch_rlmpc.qp.kkt import QPSolution, SolveStatus, active_mask, describe_failures
from torch_rlmpc.qp.condensed import MPCQP


@dataclass
class MPCResult:
    """What one batched MPC solve returns.

    Attributes:
        value: ``(B,)`` V(s), or Q(s, a) when an action was imposed (NaN for FAILED samples).
        action: ``(B, nu)`` the first input u_0 (pi(s) for V; the imposed a for Q; NaN for FAILED).
        states: ``(B, N+1, nx)`` predicted states x_0..x_N.
        inputs: ``(B, N, nu)`` predicted inputs u_0..u_{N-1}.
        slacks: ``(B, N, nx)`` slacks sigma_0..sigma_{N-1} (0 for coordinates without a finite bound).
        status: ``(B,)`` int64 per-sample :class:`~torch_rlmpc.qp.kkt.SolveStatus` (0 = OK).
        residual: ``(B,)`` scaled KKT residual of each sample.
        qp: the QP that was solved (structured form, float64).
        solution: the backend's raw solution (primal, duals; float64).
        reason: ``(B,)`` int64 :class:`~torch_rlmpc.qp.kkt.FailureReason` of each sample (0 for OK).
        active_cache: ``(B, m)`` bool, :attr:`active` when the solver already has it (else computed on demand).

    Under autograd only OK samples carry gradients: the outputs of the others are constants (their
    gradients are exactly zero, so masking them out of a loss is safe), and FAILED ones are NaN.
    """

    value: Tensor
    action: Tensor
    states: Tensor
    inputs: Tensor
    slacks: Tensor
    status: Tensor
    residual: Tensor
    qp: MPCQP = field(repr=False)
    solution: QPSolution = field(repr=False)
    reason: Optional[Tensor] = None
    active_cache: Optional[Tensor] = field(default=None, repr=False)

    @property
    def ok(self) -> Tensor:
        """``(B,)`` bool, True where the solve is certified (see :class:`~torch_rlmpc.qp.kkt.SolveStatus`)."""
        return self.status == int(SolveStatus.OK)

    @property
    def active(self) -> Tensor:
        """``(B, m)`` bool, the active set of the solution in the row order of
        :class:`~torch_rlmpc.problem.RowLayout`: a warm start for the next solve of the same kind."""
        if self.active_cache is not None:
            return self.active_cache
        sol = self.solution
        with torch.no_grad():
            return active_mask(self.qp, sol.u.detach(), sol.sigma.detach(), sol.lam.detach())

    def failures(self) -> str:
        """A message naming the samples that are not OK and why (empty when all are OK)."""
        if bool(self.ok.all()):
            return ""
        return describe_failures(self.status, self.reason, self.residual)[0]


class LazyResult(MPCResult):
    """An :class:`MPCResult` whose ``states``, ``slacks``, ``qp`` and ``solution`` are made when first
    read, by ``make(*args) -> (states, slacks, qp, solution)``, and whose ``value`` is made when first
    read by ``value_make(*value_args)`` (a controller in the loop reads only the action and the
    active set). Pickles as a plain :class:`MPCResult`."""

    _LAZY = ("states", "slacks", "qp", "solution")

    def __init__(self, *, action, inputs, status, residual, reason, active_cache, make, args, value_make,
                 value_args):
        self.__dict__ = {"action": action, "inputs": inputs, "status": status, "residual": residual,
                         "reason": reason, "active_cache": active_cache, "_lazy": (make, args),
                         "_lazy_value": (value_make, value_args)}   # (no update call)

    def _fill(self):
        d = self.__dict__
        if "_lazy" in d:
            make, args = d.pop("_lazy")
            d["states"], d["slacks"], d["qp"], d["solution"] = make(*args)
        if "_lazy_value" in d:
            self._fill_value()

    def _fill_value(self):
        d = self.__dict__
        make, args = d.pop("_lazy_value")
        d["value"] = value = make(*args)
        return value

    def __getattr__(self, name):          # only called for attributes not set yet
        d = self.__dict__
        if name == "value" and "_lazy_value" in d:
            return self._fill_value()
        if name in LazyResult._LAZY and "_lazy" in d:
            self._fill()
            return d[name]
        raise AttributeError(name)

    def __reduce__(self):
        self._fill()
        return (_rebuild, ({f: getattr(self, f) for f in MPCResult.__dataclass_fields__},))


def _rebuild(kwargs):
    return MPCResult(**kwargs)
