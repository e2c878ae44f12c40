"""The data-consistency safeguard: a model step may not make the model inconsistent with the data.

RL steps move the model's parameters (A, B, b) as freely as the cost's, so a run whose RL step keeps
pushing the model where the data do not go (for the paper's plant: the input gain B to the wrong
sign) ends with an MPC that pushes the plant the wrong way. In the spirit of Zanon and Gros (safe RL
with robust MPC, IEEE TAC 2021: only parameters whose model is consistent with the observed data
may be chosen), the model part of every RL step is shortened so that the PEM loss of the forgotten window
(:mod:`torch_rlmpc.learning.pem`) at the new parameters stays within a tolerance of the best fit's.
The step's model part is split into what SYSID asks for, ``d_sysid``, which is taken whole (it moves
the model towards the data), and the RL part ``d_rl = alpha dQ`` (the pure-RL step; for every
built-in strategy the strategy's step is ``alpha dQ`` plus its SYSID part), which is shortened::

    phi(theta + d_sysid + s d_rl) - phi*  <=  max(phi(theta) - phi*,  tol phi*)

with ``phi* = min phi`` (the least-squares fit's loss: ``tol`` is the allowed excess as a multiple of
the noise the data show) and the largest ``s in [0, 1]``. A model already outside that set (the
initial guess, typically) may only move towards it. The excess ``phi(theta) - phi*`` is ``||e||^2``
of the window's square-root form ``(J_f, e)`` (:meth:`~torch_rlmpc.learning.pem.PEMWindow.compressed`),
and along the step it is the quadratic ``||e - J_f d_sysid - s J_f d_rl||^2``, so ``s`` has a closed
form: no line search, no extra solve. If the SYSID part alone ends outside the bound, ``s`` is the
fraction of the RL part that makes the model most consistent (the quadratic's minimiser in [0, 1]).
Only the model part of the RL step is shortened; the cost's parameters move as the strategy says.

Measured (the paper's plant, poor initial model, parallel strategy, 50 seeds): shortening the whole
model part, SYSID's share included, left 6-10 of 50 runs stuck near a cost of 0.5 (tolerances 0.25,
1 and 4 alike); shortening only the RL part, 3 of 50, as many as without the safeguard.
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor


def consistent_fraction(J_f: Tensor, e: Tensor, d: Tensor, fit_loss: Tensor, tol: float,
                        base: Optional[Tensor] = None) -> Tensor:
    """The largest fraction ``s (R,)`` in [0, 1] of the step ``d``, taken after ``base``, whose excess
    PEM loss stays within bounds.

    Args:
        J_f: ``(R, M, p)`` and e: ``(R, M)``: the window's square-root PEM problem at theta
            (``||e - J_f d||^2`` is the excess loss of ``theta + d``);
        d: ``(R, p)`` the step that is shortened (the RL part; entries without a column in J_f, the
            cost's, do not count);
        fit_loss: ``(R,)`` the best fit's loss ``phi*`` (>= 0); tol: the allowed excess, ``>= 0``;
        base: ``(R, p)`` the part taken whole (the SYSID part), or None (zero).
    Returns:
        ``(R,)`` float64 in [0, 1]: the largest ``s`` with ``||e - J_f (base + s d)||^2 <=
        max(||e||^2, tol phi*)``, or, where no ``s`` satisfies it, the ``s`` in [0, 1] that
        minimises the left side.
    """
    limit = torch.maximum((e * e).sum(-1), tol * fit_loss.clamp(min=0.0))
    if base is not None:
        e = e - (J_f @ base.unsqueeze(-1)).squeeze(-1)
    Jd = (J_f @ d.unsqueeze(-1)).squeeze(-1)
    e0 = (e * e).sum(-1)
    a = -2.0 * (e * Jd).sum(-1)
    b = (Jd * Jd).sum(-1)
    full = e0 + a + b <= limit
    disc = (a * a + 4.0 * b * (limit - e0)).clamp(min=0.0)   # < 0 only if no s fits: then -a / 2b
    root = (-a + disc.sqrt()) / torch.where(b > 0, 2.0 * b, torch.ones_like(b))
    return torch.where(full, torch.ones_like(b), root.clamp(0.0, 1.0))
