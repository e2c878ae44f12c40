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

from torch import Tensor

from torch_rlmpc.problem import LinearMPCProblem
from torch_rlmpc.qp.condensed import MPCQP, QPConstants, cached_constants, condensed_costs, state_rows
from torch_rlmpc.qp.xp import namespace_of


def trajectory_maps(A: Tensor, B: Tensor, b: Tensor, state: Tensor, action: Optional[Tensor]) -> Tuple[Tensor, Tensor]:
    """``c (n, N+1, nx)`` and ``Tfull (n, N+1, nx, n_u)`` with ``x = c + Tfull u`` for the free inputs
    ``u (n, n_u)`` (time-major; without u_0 when ``action (n, nu)`` imposes it); tensors or numpy
    arrays alike (:mod:`torch_rlmpc.qp.xp`).

    Args:
        A: ``(n, N, nx, nx)``; B: ``(n, N, nx, nu)``; b: ``(n, N, nx)``; state: ``(n, nx)``.
    """
    n, N, nx, nu = B.shape
    xp = namespace_of(B)
    fixed = action is not None
    offset = 1 if fixed else 0
    n_u = (N - offset) * nu
    As, bs, Bs = xp.unbind(A, 1), xp.unbind(b[..., None], 1), xp.unbind(B, 1)
    c_list, T_list = [state[..., None]] * (N + 1), [xp.zeros((n, nx, n_u), state)] * (N + 1)   # (filled below)
    for i in range(N):
        c_next = xp.bmm(As[i], c_list[i]) + bs[i]                    # (n, nx, 1)
        T_next = xp.bmm(As[i], T_list[i])
        if fixed and i == 0:
            c_next = c_next + xp.bmm(Bs[0], action[..., None])
        else:                                 # columns of step j are zero in A_i T_i (causality): set them
            j = i - offset
            T_next[:, :, j * nu:(j + 1) * nu] = Bs[i]
        c_list[i + 1], T_list[i + 1] = c_next, T_next
    return xp.stack(c_list, 1)[..., 0], xp.stack(T_list, 1)


def offset_bounds(problem: LinearMPCProblem, x_lb: Tensor, x_ub: Tensor, k: Optional[QPConstants] = None):
    """The bounded coordinates' bounds with the learned offsets: ``x_up``, ``x_lo (n, nb)`` (0 where a
    bound is infinite), and ``(fin_u, fin_l) (nb,)`` bools or None when every bound is finite (``k``: the
    problem's :func:`~torch_rlmpc.qp.condensed.cached_constants` of V(s) in x_lb's dtype and device, looked
    up if None)."""
    if k is None:
        k = cached_constants(problem, False, x_lb.dtype, x_lb.device)
    x_up = k.xu_f + x_ub[:, k.bidx]
    x_lo = k.xl_f + x_lb[:, k.bidx]
    return x_up, x_lo, None if k.all_finite else k.finite


def build_tv_qp(A: Tensor, B: Tensor, b: Tensor, cost: Dict[str, Tensor], state: Tensor, action: Optional[Tensor],
                problem: LinearMPCProblem, k: Optional[QPConstants] = None,
                kv: Optional[QPConstants] = None) -> MPCQP:
    """The condensed QP of the MPC with the time-varying affine model ``(A_i, B_i, b_i)``.

    Args:
        A: ``(n, N, nx, nx)``; B: ``(n, N, nx, nu)``; b: ``(n, N, nx)``.
        cost: the cost parameters (:meth:`~torch_rlmpc.sqp.layout.ThetaLayout.cost`): ``V0 (n,)``,
            ``fx (n, nx)``, ``fu (n, nu)``, ``S (n, nx, nx)``, ``x_lb``, ``x_ub (n, nx)``.
        state: ``(n, nx)``; action: ``(n, nu)`` for Q(s, a), or None for V(s).
        k, kv: the problem's :func:`~torch_rlmpc.qp.condensed.cached_constants` of this QP's kind and of
            V(s) (state's dtype and device), looked up where None.
    Returns:
        The :class:`~torch_rlmpc.qp.condensed.MPCQP` (rows and variables as for the linear MPC).
    """
    pb = problem
    if k is None:
        k = cached_constants(pb, action is not None, state.dtype, state.device)
    return tv_mpcqp(tv_qp_data(A, B, b, cost, state, action, pb, k, kv), k.w, k.ub, k.lb, pb, action)


def tv_mpcqp(data, w: Tensor, ub: Tensor, lb: Tensor, problem: LinearMPCProblem, action: Optional[Tensor]) -> MPCQP:
    """The :class:`~torch_rlmpc.qp.condensed.MPCQP` of :func:`tv_qp_data`'s tensors ``data`` with the QP kind's
    slack weights ``w (m2,)`` and input bounds ``ub``, ``lb (n_u,)``, and ``action (n, nu)`` or None."""
    H, q, const, T_rows, hu, hl, c, Tfull = data
    fixed = action is not None
    return MPCQP(H=H, q=q, w=w[None].expand(q.shape[0], -1), rho=float(problem.slack_ridge), const=const, T=T_rows,
                 hu=hu, hl=hl, ub=ub, lb=lb, layout=problem.rows(fixed), c=c, Tfull=Tfull, bounded=problem.bounded,
                 nu_step=problem.nu, fixed_action=action)


def tv_qp_data(A, B, b, cost: Dict, state, action, problem: LinearMPCProblem, k: QPConstants,
               kv: Optional[QPConstants] = None):
    """:func:`build_tv_qp`'s arrays ``(H, q, const, T, hu, hl, c, Tfull)`` (:class:`~torch_rlmpc.qp.condensed.MPCQP`'s
    shapes), written once for tensors and for the small path's numpy arrays: ``A``, ``B``, ``b``, ``cost``'s
    ``S``, ``fx``, ``fu``, ``V0``, ``x_lb``, ``x_ub``, ``state``, ``action`` and the constants ``k`` (this QP's
    kind) and ``kv`` (V(s)'s, looked up in torch where None) all of one namespace."""
    c, Tfull = trajectory_maps(A, B, b, state, action)
    H, q, const, Ts, cs = condensed_costs(Tfull, c, cost["S"], cost["fx"], cost["fu"], cost["V0"], action, k.Qc, k.Rc,
                                          k.Rk[None] if k.steps else None, k.disc, k.offset)
    x_up, x_lo, finite = offset_bounds(problem, cost["x_lb"], cost["x_ub"], kv)
    T_rows, hu, hl = state_rows(Ts, cs, x_up, x_lo, k.bidx, finite)
    return H, q, const, T_rows, hu, hl, c, Tfull
