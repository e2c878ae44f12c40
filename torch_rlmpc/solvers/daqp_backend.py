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
from torch_rlmpc.validation import dense_chunk, dense_qp_bytes


def daqp_active_sets(qp: MPCQP) -> Tuple[Tensor, Tensor]:
    """Active sets found by DAQP, one QP at a time: ``(mask (n, m) bool, found (n,) bool)``.

    The dense form is made for a chunk of QPs at a time (:func:`~torch_rlmpc.validation.dense_chunk`):
    it is ``3 N nb`` rows by ``N nb`` columns per QP, and the whole batch's could exceed the memory
    the solve was estimated to need."""
    import daqp
    n = qp.n
    z = np.zeros((n, qp.nz))
    found = np.zeros(n, dtype=bool)
    lam_full = torch.zeros(n, qp.m, dtype=qp.H.dtype, device=qp.H.device)
    step = dense_chunk(n, dense_qp_bytes(qp.nz, qp.m))
    for start in range(0, n, step):              # the dense form of a chunk at a time (its memory is bounded)
        chunk = qp.select(slice(start, min(n, start + step)))
        Hd, qd, Gd, hd = (t.detach().cpu().numpy() for t in chunk.dense())
        lower = np.full(hd.shape[1], -DAQP_INF)
        lam = np.zeros(hd.shape)
        for c in range(chunk.n):
            x, _, exitflag, info = daqp.solve(Hd[c], qd[c], Gd[c], hd[c], lower)
            if exitflag >= 1 and x is not None:
                i = start + c
                z[i], lam[c], found[i] = x, np.maximum(np.asarray(info["lam"]), 0.0), True
        del Hd, Gd
        lam_full[start:start + chunk.n] = chunk.full_duals(torch.as_tensor(lam, dtype=qp.H.dtype, device=qp.H.device))
    dev, dt = qp.H.device, qp.H.dtype
    uu, ss = qp.split(torch.as_tensor(z, dtype=dt, device=dev))
    mask = active_mask(qp, uu, ss, lam_full)
    return mask, torch.as_tensor(found, device=dev)
