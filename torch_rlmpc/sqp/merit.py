"""The globalisation: an l1 merit function on the dynamics defects and a backtracking (Armijo) line search.

``phi(p) = J(p) + mu ||d(p)||_1`` with the defects ``d_i = model(x_i, u_i) - x_{i+1}`` (the state
rows are linear, so every point between two feasible points is feasible: only the dynamics need a
penalty). Along the SQP step ``D`` (the QP's point minus the iterate), which satisfies the
linearised dynamics, the directional derivative is ``J'(p) D - mu ||d(p)||_1``; with ``mu`` above
the largest costate (``||nu||_inf``, the dual norm of l1: :func:`penalty`) it is negative wherever
the step is not zero, and the search halves ``alpha`` from 1 until ``phi`` decreases by ``eta alpha``
times it (per sample, batched).

Second-order correction (the Maratos effect): near a solution the cost decreases along the step by
``O(|D|^2)`` only, while the defects the model's curvature leaves after the full step are
``O(|D|^2)`` too and weigh ``mu``, which the costates make large (slack weights of 100: ``mu ~ 200``);
so the full step is rejected and the SQP crawls with ``alpha = 1/16 .. 1/32``, often to
``max_iter``. A rejected full step is therefore first corrected (``correct``: the loop re-simulates
the states from the step's inputs, removing the defects, a change of ``O(|D|^2)``) and the
corrected point taken if it passes the same Armijo test; otherwise the search backtracks as above.
"""
from __future__ import annotations

from typing import Callable, Optional, Tuple

import torch
from torch import Tensor

from torch_rlmpc.qp.xp import namespace_of
from torch_rlmpc.sqp.nlp import Iterate

ARMIJO_ETA = 1e-4
"""The fraction of the predicted decrease a step must achieve."""

MAX_HALVINGS = 30
"""The line search's trials: alpha = 1, 1/2, ..., 2^-MAX_HALVINGS."""

ROUNDING = 100 * torch.finfo(torch.float64).eps
"""A predicted decrease below ``ROUNDING (1 + |phi|)`` is at the level of phi's rounding: the merit
cannot rank such a step (near convergence, where the step is ~1e-8), so it is taken in full."""

PENALTY_MARGIN = 1.1
"""mu is at least this times the largest costate (plus one)."""


def penalty(mu: Tensor, nu: Tensor) -> Tensor:
    """The l1 penalty ``(n,)``: never decreasing, at least ``PENALTY_MARGIN ||nu||_inf + 1``."""
    xp = namespace_of(nu)
    need = PENALTY_MARGIN * xp.amax(abs(nu).reshape(nu.shape[0], -1)) + 1.0
    return xp.maximum(mu, need)


def directional(grads: Tuple[Tensor, Tensor, Tensor], p: Iterate, q: Iterate, defect_l1: Tensor, mu: Tensor) -> Tensor:
    """``D phi (n,)`` along ``q - p``: ``J'(p) (q - p) - mu ||d(p)||_1``."""
    gX, gU, gS = grads
    # (the products are contiguous: a sum over their last two axes is the one reduction of flatten(1).sum(-1))
    dJ = ((q.X - p.X) * gX).sum((1, 2)) + ((q.U - p.U) * gU).sum((1, 2)) + ((q.sigma - p.sigma) * gS).sum(-1)
    return dJ - mu * defect_l1


def line_search(merit: Callable[[Iterate], Tensor], p: Iterate, q: Iterate, phi0: Tensor, slope: Tensor,
                active: Optional[Tensor] = None, correct: Optional[Callable[[Iterate], Iterate]] = None
                ) -> Tuple[Iterate, Tensor, Tensor]:
    """Backtrack from the full step ``q`` towards ``p`` until ``phi`` decreases enough.

    Args:
        merit: ``phi(iterate) -> (n,)``; p: the iterate; q: the QP's point; phi0: ``phi(p) (n,)``;
            slope: the directional derivative ``(n,)``; active: ``(n,)`` bool, the samples that move
            (None: all of them).
        correct: the second-order correction of the full step, ``iterate -> iterate`` (the same batch),
            tried where the full step is rejected (None: none).
    Returns:
        ``(new iterate, alpha (n,), accepted (n,) bool)``: samples that are not active stay (alpha 0);
        those whose slope is not below the rounding level of phi (:data:`ROUNDING`: a step the merit
        cannot rank) take the full step; a rejected full step whose correction passes the test takes
        the corrected point (alpha 1); a sample that no trial satisfies takes the last (smallest) one, not accepted.
    """
    n, xp = phi0.shape[0], namespace_of(phi0)
    alpha = xp.full((n,), 1.0, phi0)
    accepted = ~(slope < -ROUNDING * (1.0 + abs(phi0)))
    if active is not None:
        accepted = ~active | accepted
    decrease = ARMIJO_ETA * slope              # times alpha (a power of 2: exact) the decrease required
    trial = p.step(q, alpha)
    done = bool(accepted.all())
    for k in range(MAX_HALVINGS + 1):
        if done:
            break
        phi = merit(trial)
        ok = accepted | (xp.isfinite(phi) & (phi <= phi0 + decrease * alpha))
        if k == 0 and correct is not None and not bool(ok.all()):
            fixed = correct(trial)
            phi_c = merit(fixed)
            ok_c = ~ok & xp.isfinite(phi_c) & (phi_c <= phi0 + decrease)
            trial = fixed.where(ok_c, trial)
            ok = ok | ok_c
        accepted = ok
        done = bool(accepted.all())
        if not done:                                           # the next trial where still rejected
            alpha = xp.where(accepted, alpha, 0.5 * alpha)
            trial = trial.where(accepted, p.step(q, alpha))
    if active is None:
        return trial, alpha, accepted
    return p.where(~active, trial), xp.where(active, alpha, 0.0), accepted
