"""DAQP (a compiled dual active-set solver made for embedded MPC) on the dense form, one QP at a time.

Only the active set is taken from DAQP: its solutions are accurate to about 1e-8, and the exact
solve on its active set (:func:`torch_rlmpc.qp.kkt.solve_on_active_set`) gives values and duals to
rounding. Used by the ``"daqp"`` backend and by the ``"active"`` backend for its stragglers.
"""
from __future__ import annotations

from typing import Tuple

import numpy as np
import torch
from torch import Tensor

from torch_rlmpc.qp.kkt import active_mask
from torch_rlmpc.qp.condensed import MPCQP
from torch_rlmpc.qp.tolerances import DAQP_INF


def daqp_active_sets(qp: MPCQP) -> Tuple[Tensor, Tensor]:
    """Active sets found by DAQP, one QP at a time: ``(mask (n, m) bool, found (n,) bool)``."""
    import daqp
    Hd, qd, Gd, hd = (t.detach().cpu().numpy() for t in qp.dense())
    n, m_valid = hd.shape
    lower = np.full(m_valid, -DAQP_INF)
    lam = np.zeros((n, m_valid))
    z = np.zeros((n, qp.nz))
    found = np.zeros(n, dtype=bool)
    for i in range(n):
        x, _, exitflag, info = daqp.solve(Hd[i], qd[i], Gd[i], hd[i], lower)
        if exitflag >= 1 and x is not None:
            z[i], lam[i], found[i] = x, np.maximum(np.asarray(info["lam"]), 0.0), True
    dev, dt = qp.H.device, qp.H.dtype
    uu, ss = qp.split(torch.as_tensor(z, dtype=dt, device=dev))
    mask = active_mask(qp, uu, ss, qp.full_duals(torch.as_tensor(lam, dtype=dt, device=dev)))
    return mask, torch.as_tensor(found, device=dev)
