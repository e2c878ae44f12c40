"""A torch :class:`~torch_rlmpc.qp.condensed.MPCQP` as numpy views: the form the host kernels read.

The compiled active-set loop (:mod:`torch_rlmpc.solvers.pdas_compiled`) and DAQP's formulation
(:mod:`torch_rlmpc.solvers.daqp_backend`) work on a QP's arrays, one QP at a time. The small path's
:class:`~torch_rlmpc.qp.small_qp.SmallQP` has them as numpy arrays already; :class:`QPArrays` gives a
torch QP (CPU float64 tensors: views of their memory; elsewhere copies) the same attribute names, so
both entries of a backend call the same host code.
"""
from __future__ import annotations

from torch_rlmpc.transforms import numpy_of


class QPArrays:
    """The arrays of an :class:`~torch_rlmpc.qp.condensed.MPCQP` under :class:`~torch_rlmpc.qp.small_qp.SmallQP`'s
    names: ``H (n1, nu, nu)``, ``q (n, nu)``, ``w (1 or n, m2)``, ``T (n1, m2, nu)``, ``hu``, ``hl (n, m2)``,
    ``ub``, ``lb (nu,)``, ``valid (m,)``, ``has_up``, ``has_lo (m2,)`` (the present state rows), ``rho``,
    ``all_valid``, ``n``, ``m2``, ``nu``, ``layout`` (its :class:`~torch_rlmpc.problem.RowLayout`). A torch
    QP has no kind's or shared theta's cache: ``k``, ``param`` and ``dh`` are None."""

    k = None
    param = None
    dh = None

    def __init__(self, qp):
        self.n, self.m2, self.nu, self.layout = qp.n, qp.m2, qp.nu, qp.layout
        self.H, self.q, self.T, self.hu, self.hl = (numpy_of(t) for t in (qp.H, qp.q, qp.T, qp.hu, qp.hl))
        w = qp.w
        self.w = numpy_of(w[:1] if w.dim() == 2 and w.shape[0] > 1 and w.stride(0) == 0 else w)   # (an expanded row)
        self.ub, self.lb, self.valid = numpy_of(qp.ub), numpy_of(qp.lb), numpy_of(qp.valid)
        self.rho, self.all_valid = qp.rho, qp.all_valid
        m2 = self.m2
        self.has_up, self.has_lo = self.valid[:m2], self.valid[m2:2 * m2]
