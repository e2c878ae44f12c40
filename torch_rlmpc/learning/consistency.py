"""The data-consistency safeguard: a model step may not make the model inconsistent with the data.

RL steps move the model's parameters (A, B, b) as freely as the cost's, so a run whose RL step keeps
pushing the model where the data do not go (for the paper's plant: the input gain B to the wrong
sign) ends with an MPC that pushes the plant the wrong way. In the spirit of Zanon and Gros (safe RL
with robust MPC, IEEE TAC 2021: only parameters whose model is consistent with the observed data
may be chosen), every step's model part is shortened so that the PEM loss of the forgotten window
(:mod:`torch_rlmpc.learning.pem`) at the new parameters stays within a tolerance of the best fit's::

    phi(theta + s d) - phi*  <=  max(phi(theta) - phi*,  tol phi*)

with ``phi* = min phi`` (the least-squares fit's loss: ``tol`` is the allowed excess as a multiple of
the noise the data show) and the largest ``s in [0, 1]``. A model already outside that set (the
initial guess, typically) may only move towards it. The excess ``phi(theta) - phi*`` is ``||e||^2``
of the window's square-root form ``(J_f, e)`` (:meth:`~torch_rlmpc.learning.pem.PEMWindow.compressed`),
and along the step it is the quadratic ``||e - s J_f d||^2``, so ``s`` has a closed form: no line
search, no extra solve. Only the model part of the step is shortened; the cost's parameters move as
the strategy says.
"""
from __future__ import annotations

from torch import Tensor
import torch


def consistent_fraction(J_f: Tensor, e: Tensor, d: Tensor, fit_loss: Tensor, tol: float) -> Tensor:
    """The largest fraction ``s (R,)`` in [0, 1] of the step ``d`` whose excess PEM loss stays within bounds.

    Args:
        J_f: ``(R, M, p)`` and e: ``(R, M)``: the window's square-root PEM problem at theta
            (``||e - J_f d||^2`` is the excess loss of ``theta + d``);
        d: ``(R, p)`` the step (its non-model entries have no column in J_f and do not count);
        fit_loss: ``(R,)`` the best fit's loss ``phi*`` (>= 0); tol: the allowed excess, ``>= 0``.
    Returns:
        ``(R,)`` float64 in [0, 1].
    """
    Jd = (J_f @ d.unsqueeze(-1)).squeeze(-1)
    e0 = (e * e).sum(-1)
    a = -2.0 * (e * Jd).sum(-1)
    b = (Jd * Jd).sum(-1)
    limit = torch.maximum(e0, tol * fit_loss.clamp(min=0.0))
    full = e0 + a + b <= limit
    disc = (a * a + 4.0 * b * (limit - e0)).clamp(min=0.0)
    root = (-a + disc.sqrt()) / torch.where(b > 0, 2.0 * b, torch.ones_like(b))
    return torch.where(full, torch.ones_like(b), root.clamp(0.0, 1.0))
