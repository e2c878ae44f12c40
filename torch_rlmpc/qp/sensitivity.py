"""J_Q: the theta-derivative of the MPC's Lagrangian at a primal-dual point, written out once.

At a KKT point ``(u*, sigma*, lam*)`` of the condensed QP the value's derivative is the Lagrangian's,
``dV/dtheta = dL/dtheta (u*, sigma*, lam*, theta)`` (the envelope theorem), with
``L = objective + lam' (G z - h)`` (:meth:`~torch_rlmpc.qp.condensed.MPCQP.lagrangian`). The condensed data
are not affine in theta (powers of A), so rather than differentiating them this module uses the
*uncondensed* problem: with the predicted states ``x_i`` (``x_0 = s``, ``x_{i+1} = A x_i + B u_i + b``)
and the costates ``p_i`` of the dynamics from the backward recursion

    p_N = 2 gamma^N S_sym x_N,
    p_i = 2 gamma^i Q x_i + gamma^i f_x + A' p_{i+1} + (lam_up_i - lam_lo_i)     (1 <= i < N)

(the state rows' duals placed on their coordinates) the state derivative of the uncondensed
Lagrangian ``L + sum_i p_{i+1}' (A x_i + B u_i + b - x_{i+1})`` vanishes, and that Lagrangian equals
the condensed one where the dynamics hold. So, for *any* ``(u, lam)`` (not only a KKT point), the
condensed Lagrangian's total derivative is the uncondensed one's partial derivative::

    dL/dV0 = 1                          dL/dS = gamma^N x_N x_N'
    dL/df  = sum_i gamma^i [x_i; u_i]   dL/dA = sum_i p_{i+1} x_i'
    dL/dB  = sum_i p_{i+1} u_i'         dL/db = sum_i p_{i+1}
    dL/dx_ub = -sum_i lam_up_i          dL/dx_lb = sum_i lam_lo_i     (bounded coordinates; i < N)

The slacks do not appear (their cost and rows do not depend on theta). Both paths call
:func:`lagrangian_jacobian` (the batched torch route of :func:`torch_rlmpc.jacobians.value_jacobian`
on tensors, the small path on numpy arrays; the namespace is the arrays'); the tests check it against
autograd of :meth:`~torch_rlmpc.qp.condensed.MPCQP.lagrangian`, against the differentiable solve
(``method="autograd"``) and against finite differences of the values.
"""
from __future__ import annotations

from torch_rlmpc.qp.condensed import slacks_of
from torch_rlmpc.qp.xp import namespace_of


def lagrangian_jacobian(theta, x, inputs, lam, k):
    """``dL/dtheta (n, p)`` at a primal-dual point, by the costates of the uncondensed problem (module docstring).

    Args:
        theta: ``(n1, p)``, ``n1`` 1 (shared by the batch) or n; a tensor or a numpy array (the others
            of the same kind and dtype; the result too).
        x: ``(n, N+1, nx)`` the predicted states at the point (``trajectory_of(c, Tfull, u)``).
        inputs: ``(n, N, nu)`` all inputs, the imposed ``u_0 = a`` of Q(s, a) included (``inputs_of``).
        lam: ``(n, m)`` the duals in :class:`~torch_rlmpc.problem.RowLayout`'s order (only the state
            rows' are read; pass the canonical ones, :func:`torch_rlmpc.qp.kkt.canonical_duals`).
        k: the QP kind's constants (:class:`~torch_rlmpc.qp.small_qp.Consts`: ``N, nx, nu, m2, disc (N+1,),
            Qc (nx, nx), bidx (nb,), bounded, valid (m,), all_valid, slices``), numpy.
    """
    xp = namespace_of(theta)
    n, N, nx, nu, m2 = x.shape[0], k.N, k.nx, k.nu, k.m2
    sl, bidx = k.slices, k.bidx
    th = xp.broadcast_to(theta, (n, theta.shape[1]))
    A = th[:, sl["A"]].reshape(n, nx, nx)
    S = th[:, sl["S"]].reshape(n, nx, nx)
    fx = th[:, sl["f"]][:, :nx]
    disc, Qc = xp.asarray(k.disc, theta), xp.asarray(k.Qc, theta)
    nb = len(bidx)
    lup = lam[:, :m2].reshape(n, N, nb)
    llo = lam[:, m2:2 * m2].reshape(n, N, nb)
    if not k.all_valid:
        lup = lup * xp.asarray(k.valid[:m2].reshape(N, nb), theta)
        llo = llo * xp.asarray(k.valid[m2:2 * m2].reshape(N, nb), theta)
    dlam = slacks_of(lup - llo, k.bounded, N, nx)                  # (n, N, nx)
    S_sym = 0.5 * (S + S.swapaxes(-1, -2))
    P = xp.zeros((n, N + 1, nx), theta)                                 # P[:, i] = p_i, i = 1..N
    P[:, N] = 2.0 * disc[N] * (S_sym @ x[:, N, :, None])[..., 0]
    At = A.swapaxes(-1, -2)
    xQ = x @ Qc                                                         # (n, N+1, nx)
    for i in range(N - 1, 0, -1):
        P[:, i] = (2.0 * disc[i]) * xQ[:, i] + disc[i] * fx + (At @ P[:, i + 1, :, None])[..., 0] + dlam[:, i]
    Pn = P[:, 1:]                                                       # p_{i+1}, i = 0..N-1: (n, N, nx)
    Pt = Pn.swapaxes(-1, -2)
    xs = x[:, :N]
    J = xp.zeros((n, theta.shape[1]), theta)
    J[:, sl["V0"]] = 1.0
    dn = disc[:N].reshape(1, N, 1)
    J[:, sl["f"]] = xp.cat([(dn * xs).sum(1), (dn * inputs).sum(1)], -1)
    J[:, sl["S"]] = (disc[N] * x[:, N, :, None] * x[:, N, None, :]).reshape(n, nx * nx)
    J[:, sl["A"]] = (Pt @ xs).reshape(n, nx * nx)
    J[:, sl["B"]] = (Pt @ inputs).reshape(n, nx * nu)
    J[:, sl["b"]] = Pn.sum(1)
    if nb:
        J[:, [sl["x_ub"].start + int(j) for j in bidx]] = -lup.sum(1)
        J[:, [sl["x_lb"].start + int(j) for j in bidx]] = llo.sum(1)
    return J
