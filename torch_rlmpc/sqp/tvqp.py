"""The condensed QP of a time-varying affine model ``x_{i+1} = A_i x_i + B_i u_i + b_i``.

The SQP's subproblem: the model linearised along the current trajectory ``(xbar, ubar)`` is
``x_{i+1} = f(xbar_i, ubar_i) + A_i (x_i - xbar_i) + B_i (u_i - ubar_i)``, i.e. affine with
``b_i = f(xbar_i, ubar_i) - A_i xbar_i - B_i ubar_i`` (the defects ``f(xbar_i, ubar_i) - xbar_{i+1}``
are inside ``b_i``: the QP's trajectory satisfies the linearised dynamics from ``x_0 = s``, the
multiple-shooting step condensed). The recursion below makes the trajectory maps
``x = c + Tfull u`` from the per-step matrices; the costs and the state rows are the linear MPC's
own (:func:`~torch_rlmpc.qp.condensed.condensed_costs`, :func:`~torch_rlmpc.qp.condensed.state_rows`),
so the result is an :class:`~torch_rlmpc.qp.condensed.MPCQP` that every backend solves. With
constant ``(A, B, b)`` it is :func:`~torch_rlmpc.qp.condensed.build_qp`'s QP.
"""
from __future__ import annotations

from typing import Dict, Optional, Tuple

import torch
from torch import Tensor

from torch_rlmpc.problem import LinearMPCProblem
from torch_rlmpc.qp.condensed import MPCQP, condensed_costs, state_rows


def trajectory_maps(A: Tensor, B: Tensor, b: Tensor, state: Tensor, action: Optional[Tensor]) -> Tuple[Tensor, Tensor]:
    """``c (n, N+1, nx)`` and ``Tfull (n, N+1, nx, n_u)`` with ``x = c + Tfull u`` for the free inputs
    ``u (n, n_u)`` (time-major; without u_0 when ``action (n, nu)`` imposes it).

    Args:
        A: ``(n, N, nx, nx)``; B: ``(n, N, nx, nu)``; b: ``(n, N, nx)``; state: ``(n, nx)``.
    """
    n, N, nx, nu = B.shape
    fixed = action is not None
    offset = 1 if fixed else 0
    n_u = (N - offset) * nu
    c_list, T_list = [state], [state.new_zeros(n, nx, n_u)]
    c_i, T_i = state, T_list[0]
    for i in range(N):
        Ai = A[:, i]
        c_next = (Ai @ c_i.unsqueeze(-1)).squeeze(-1) + b[:, i]
        T_next = Ai @ T_i
        if fixed and i == 0:
            c_next = c_next + (B[:, 0] @ action.unsqueeze(-1)).squeeze(-1)
        else:
            j = i - offset
            T_next = T_next.clone()
            T_next[:, :, j * nu:(j + 1) * nu] += B[:, i]
        c_list.append(c_next)
        T_list.append(T_next)
        c_i, T_i = c_next, T_next
    return torch.stack(c_list, dim=1), torch.stack(T_list, dim=1)


def stage_weights(problem: LinearMPCProblem, dtype, device) -> Tuple[Tensor, Tensor]:
    """``disc = gamma^i (N+1,)`` and the slacks' linear weights ``w (N nb,)`` (time-major)."""
    pb = problem
    N, bidx = pb.horizon, list(pb.bounded)
    disc = pb.gamma ** torch.arange(N + 1, dtype=dtype, device=device)
    w_b = pb.tensor("slack_weight", dtype, device)[bidx]
    return disc, (disc[:N].view(N, 1) * w_b.view(1, len(bidx))).reshape(N * len(bidx))


def offset_bounds(problem: LinearMPCProblem, x_lb: Tensor, x_ub: Tensor):
    """The bounded coordinates' bounds with the learned offsets: ``x_up``, ``x_lo (n, nb)`` (0 where a
    bound is infinite), and ``(fin_u, fin_l) (nb,)`` bools or None when every bound is finite."""
    pb, dt, dev = problem, x_lb.dtype, x_lb.device
    bidx = list(pb.bounded)
    xl, xu = pb.tensor("x_lower", dt, dev)[bidx], pb.tensor("x_upper", dt, dev)[bidx]
    fin_u, fin_l = torch.isfinite(xu), torch.isfinite(xl)
    x_up = torch.where(fin_u, xu, torch.zeros_like(xu)) + x_ub[:, bidx]
    x_lo = torch.where(fin_l, xl, torch.zeros_like(xl)) + x_lb[:, bidx]
    finite = None if (bool(fin_u.all()) and bool(fin_l.all())) else (fin_u, fin_l)
    return x_up, x_lo, finite


def build_tv_qp(A: Tensor, B: Tensor, b: Tensor, cost: Dict[str, Tensor], state: Tensor, action: Optional[Tensor],
                problem: LinearMPCProblem) -> MPCQP:
    """The condensed QP of the MPC with the time-varying affine model ``(A_i, B_i, b_i)``.

    Args:
        A: ``(n, N, nx, nx)``; B: ``(n, N, nx, nu)``; b: ``(n, N, nx)``.
        cost: the cost parameters (:meth:`~torch_rlmpc.sqp.layout.ThetaLayout.cost`): ``V0 (n,)``,
            ``fx (n, nx)``, ``fu (n, nu)``, ``S (n, nx, nx)``, ``x_lb``, ``x_ub (n, nx)``.
        state: ``(n, nx)``; action: ``(n, nu)`` for Q(s, a), or None for V(s).
    Returns:
        The :class:`~torch_rlmpc.qp.condensed.MPCQP` (rows and variables as for the linear MPC).
    """
    pb = problem
    n, N, nu = state.shape[0], pb.horizon, pb.nu
    dt, dev = state.dtype, state.device
    fixed = action is not None
    offset = 1 if fixed else 0
    steps = N - offset
    c, Tfull = trajectory_maps(A, B, b, state, action)
    disc, w = stage_weights(pb, dt, dev)
    Qc, Rc = pb.tensor("state_cost", dt, dev), pb.tensor("input_cost", dt, dev)
    Rk = torch.kron(torch.diag(2.0 * disc[offset:N]), Rc).unsqueeze(0) if steps else None
    H, q, const, Ts, cs = condensed_costs(Tfull, c, cost["S"], cost["fx"], cost["fu"], cost["V0"], action, Qc, Rc,
                                          Rk, disc, offset)
    x_up, x_lo, finite = offset_bounds(pb, cost["x_lb"], cost["x_ub"])
    T_rows, hu, hl = state_rows(Ts, cs, x_up, x_lo, list(pb.bounded), finite)
    ub = pb.tensor("u_upper", dt, dev).repeat(steps)
    lb = pb.tensor("u_lower", dt, dev).repeat(steps)
    return MPCQP(H=H, q=q, w=w.unsqueeze(0).expand(n, -1), rho=float(pb.slack_ridge), const=const, T=T_rows, hu=hu,
                 hl=hl, ub=ub, lb=lb, layout=pb.rows(fixed), c=c, Tfull=Tfull, bounded=pb.bounded, nu_step=nu,
                 fixed_action=action if fixed else None)
