"""The MPC as pure functions: build the QP, solve it, assemble the result (no module state)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Union

import torch
from torch import Tensor

from .backends import Backend, solve
from .kkt import QPSolution, SolveStatus, active_mask
from .problem import LinearMPCProblem
from .qp import MPCQP, build_qp


@dataclass
class MPCResult:
    """What one batched MPC solve returns.

    Attributes:
        value: ``(B,)`` V(s), or Q(s, a) when an action was imposed.
        action: ``(B, nu)`` the first input u_0 (pi(s) for V; the imposed a for Q).
        states: ``(B, N+1, nx)`` predicted states x_0..x_N.
        inputs: ``(B, N, nu)`` predicted inputs u_0..u_{N-1}.
        slacks: ``(B, N, nx)`` slacks sigma_0..sigma_{N-1} (0 for coordinates without a finite bound).
        status: ``(B,)`` int64 per-sample :class:`~torch_rlmpc.kkt.SolveStatus` (0 = OK).
        residual: ``(B,)`` relative KKT residual of each sample.
        qp: the QP that was solved (structured form).
        solution: the backend's raw solution (primal, duals).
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

    @property
    def ok(self) -> Tensor:
        """``(B,)`` bool, True where the solve is accurate."""
        return self.status == int(SolveStatus.OK)

    @property
    def active(self) -> Tensor:
        """``(B, m)`` bool, the active set of the solution in the row order of
        :class:`~torch_rlmpc.problem.RowLayout`: a warm start for the next solve of the same kind."""
        sol = self.solution
        with torch.no_grad():
            return active_mask(self.qp, sol.u.detach(), sol.sigma.detach(), sol.lam.detach())


def mpc_result(qp: MPCQP, sol: QPSolution, problem: LinearMPCProblem) -> MPCResult:
    """Assemble an :class:`MPCResult` (value, first action, trajectories, status) from a QP and its solution."""
    inputs = qp.inputs(sol.u)
    return MPCResult(value=qp.objective(sol.u, sol.sigma), action=inputs[:, 0, :], states=qp.trajectory(sol.u),
                     inputs=inputs, slacks=qp.slacks(sol.sigma, problem.nx), status=sol.status,
                     residual=sol.residual, qp=qp, solution=sol)


def solve_mpc(theta: Tensor, state: Tensor, action: Optional[Tensor], problem: LinearMPCProblem,
              backend: Union[str, Backend] = "active", differentiate: str = "polish",
              warm_start: Optional[Tensor] = None) -> MPCResult:
    """Solve a batch of MPCs (no input validation: see :class:`~torch_rlmpc.mpc.ParametricMPC`).

    Args:
        theta: ``(n, p)`` one parameter set per problem.
        state: ``(n, nx)``; action: ``(n, nu)`` or None (then V(s)).
        backend: a backend or its name.
        differentiate: ``"polish"`` or ``"native"`` (the backend's own backward), used when autograd
            needs the solution.
        warm_start: ``(n, m)`` bool active-set guess (used by warm-startable backends).
    Returns:
        :class:`MPCResult`, differentiable (through the solution) when autograd is enabled and an
        input requires grad.
    """
    needs_grad = torch.is_grad_enabled() and (theta.requires_grad or state.requires_grad
                                               or (action is not None and action.requires_grad))
    qp = build_qp(theta, state, action, problem)
    sol = solve(qp, backend, differentiable=needs_grad, native_grad=(differentiate == "native"),
                warm_start=warm_start)
    return mpc_result(qp, sol, problem)
