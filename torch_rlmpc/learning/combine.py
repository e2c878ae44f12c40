"""The seven ways of combining the RL and SYSID steps (the paper's section 3), one registry.

Every strategy has the same signature::

    step = STRATEGIES[name](J_Q, delta, J_f, e, *, alpha, beta, lambda_q, lambda_f, **options)

with ``J_Q (..., B, p)``, ``delta (..., B)``, ``J_f (..., M, p)``, ``e (..., M)`` and the total
parameter step ``(..., p)`` returned (leading dimensions are runs). ``dQ`` and ``df`` are the
regularised Gauss-Newton steps of :mod:`torch_rlmpc.learning.steps`.

Options (all strategies accept and ignore the ones they do not use):

- ``null_rtol`` (default 1e-6): a right singular direction of J_Q is in its numerical null space when
  its singular value is at most ``null_rtol`` times the largest one. Directions beyond the rank of
  J_Q (there are at least ``p - B`` when ``B < p``) have singular value 0 and are always included.
- ``hier_lambda`` (default None, i.e. lambda_f): the regulariser of the PEM Hessian restricted to the
  null space in the hierarchical step. The restricted inverse amplifies directions that mix model
  and non-model parameters by up to ``1 / hier_lambda``; the trainer sets 1.0 (measured: with 0.01,
  3 of 10 hierarchical runs of the default study diverged).
- ``svd_k`` (default None): the singular-value strategy keeps the ``svd_k`` directions with the
  smallest singular values of ``H = J_Q^T J_Q``; when None it keeps those with singular value of H at
  most ``svd_rtol`` times the largest (``svd_rtol`` default 1e-2).

Departures from the paper's printed text, derived from its own definitions (test_combine.py checks
the defining equations):

- hierarchical: the PEM part is ``N (N^T Hphi N)^-1 N^T (J_f^T e - J_f^T J_f dtheta_Q)``, i.e. it
  *subtracts* the coupling through the RL step (the printed eq. has ``+ Hphi^+_perp Hphi dtheta_Q^H``;
  with ``grad phi = -2 J_f^T e`` and ``Hphi = 2 J_f^T J_f`` the KKT condition
  ``N^T (Hphi dtheta + grad phi) = 0`` gives the minus sign), and the printed ``F^T (...)`` in front of
  the RL part is ``F (...)``. The regularisers are matched to their own objectives (the printed
  regularised form has lambda_f on the RL Hessian and lambda_Q on the PEM one): the RL part is
  ``dQ = (J_Q^T J_Q + lambda_Q I)^-1 J_Q^T delta`` (which lies in range(J_Q^T) = F) and the PEM
  Hessian is regularised by lambda_f. With alpha != 1 the coupling uses the RL step actually taken,
  ``alpha dQ``; the PEM part is then scaled by beta.
- singular value: the paper's "p smallest" is called ``svd_k`` here (p is the parameter count).
"""
from __future__ import annotations

from typing import Callable, Dict, Optional

import torch
from torch import Tensor

from torch_rlmpc.learning.steps import gauss_newton_step

DEFAULT_OPTIONS = {"null_rtol": 1e-6, "svd_k": None, "svd_rtol": 1e-2, "hier_lambda": None}


def _check(alpha, beta, lambda_q, lambda_f):
    for name, v in (("alpha", alpha), ("beta", beta)):
        if not (v >= 0):
            raise ValueError(f"{name} must be >= 0, got {v!r}")
    for name, v in (("lambda_q", lambda_q), ("lambda_f", lambda_f)):
        if not (v >= 0):
            raise ValueError(f"{name} must be >= 0, got {v!r}")


def _right_singular(J: Tensor):
    """Right singular vectors ``V (..., p, p)`` (columns) and singular values padded to ``(..., p)``."""
    p = J.shape[-1]
    _, s, Vh = torch.linalg.svd(J, full_matrices=True)
    if s.shape[-1] < p:
        s = torch.cat([s, s.new_zeros(*s.shape[:-1], p - s.shape[-1])], dim=-1)
    return Vh.transpose(-1, -2), s


def _projector(V: Tensor, mask: Tensor) -> Tensor:
    """``V diag(mask) V^T``: the orthogonal projector on the selected columns of V, ``(..., p, p)``."""
    return (V * mask.unsqueeze(-2).to(V.dtype)) @ V.transpose(-1, -2)


def nullspace_projector(J_Q: Tensor, null_rtol: float = DEFAULT_OPTIONS["null_rtol"]) -> Tensor:
    """Orthogonal projector ``N N^T`` on the numerical null space of ``H = J_Q^T J_Q``: ``(..., p, p)``."""
    V, s = _right_singular(J_Q)
    smax = s.amax(-1, keepdim=True)
    return _projector(V, s <= null_rtol * smax)


def smallest_singular_projector(J_Q: Tensor, svd_k: Optional[int] = None,
                                svd_rtol: float = DEFAULT_OPTIONS["svd_rtol"]) -> Tensor:
    """Projector on the least sensitive directions of ``H = J_Q^T J_Q``: ``(..., p, p)``.

    The ``svd_k`` directions with the smallest singular values of H, or, when ``svd_k`` is None,
    those whose singular value of H is at most ``svd_rtol`` times the largest.
    """
    V, s = _right_singular(J_Q)           # singular values of H are s**2, same vectors
    p = s.shape[-1]
    if svd_k is not None:
        if int(svd_k) != svd_k or not 0 <= svd_k <= p:
            raise ValueError(f"svd_k must be an integer in [0, {p}], got {svd_k!r}")
        order = torch.argsort(s, dim=-1)  # ascending
        mask = torch.zeros_like(s, dtype=torch.bool)
        mask.scatter_(-1, order[..., : int(svd_k)], True)
    else:
        h = s * s
        mask = h <= svd_rtol * h.amax(-1, keepdim=True)
    return _projector(V, mask)


def _parallel_projector(dQ: Tensor) -> Tensor:
    nrm2 = (dQ * dQ).sum(-1, keepdim=True)
    safe = torch.where(nrm2 > 0, nrm2, torch.ones_like(nrm2))
    P = dQ.unsqueeze(-1) * dQ.unsqueeze(-2) / safe.unsqueeze(-1)
    return torch.where((nrm2 > 0).unsqueeze(-1), P, torch.zeros_like(P))   # dQ = 0: nothing is parallel


def _steps(J_Q, delta, J_f, e, lambda_q, lambda_f):
    return gauss_newton_step(J_Q, delta, lambda_q), gauss_newton_step(J_f, e, lambda_f)


def _mv(P: Tensor, v: Tensor) -> Tensor:
    return (P @ v.unsqueeze(-1)).squeeze(-1)


def rl(J_Q, delta, J_f, e, *, alpha, beta, lambda_q, lambda_f, **options) -> Tensor:
    """Baseline, RL only: ``alpha dQ``."""
    _check(alpha, beta, lambda_q, lambda_f)
    return alpha * gauss_newton_step(J_Q, delta, lambda_q)


def weighted_sum(J_Q, delta, J_f, e, *, alpha, beta, lambda_q, lambda_f, **options) -> Tensor:
    """Weighted sum of steps: ``alpha dQ + beta df``."""
    _check(alpha, beta, lambda_q, lambda_f)
    dQ, df = _steps(J_Q, delta, J_f, e, lambda_q, lambda_f)
    return alpha * dQ + beta * df


def parallel(J_Q, delta, J_f, e, *, alpha, beta, lambda_q, lambda_f, **options) -> Tensor:
    """``alpha dQ + beta P df`` with ``P = dQ dQ^T / dQ^T dQ`` (0 when dQ = 0)."""
    _check(alpha, beta, lambda_q, lambda_f)
    dQ, df = _steps(J_Q, delta, J_f, e, lambda_q, lambda_f)
    return alpha * dQ + beta * _mv(_parallel_projector(dQ), df)


def orthogonal(J_Q, delta, J_f, e, *, alpha, beta, lambda_q, lambda_f, **options) -> Tensor:
    """``alpha dQ + beta (I - P) df`` with ``P = dQ dQ^T / dQ^T dQ`` (all of df when dQ = 0)."""
    _check(alpha, beta, lambda_q, lambda_f)
    dQ, df = _steps(J_Q, delta, J_f, e, lambda_q, lambda_f)
    return alpha * dQ + beta * (df - _mv(_parallel_projector(dQ), df))


def nullspace(J_Q, delta, J_f, e, *, alpha, beta, lambda_q, lambda_f, null_rtol=DEFAULT_OPTIONS["null_rtol"],
              **options) -> Tensor:
    """``alpha dQ + beta N N^T df``, N an orthonormal basis of the numerical null space of J_Q^T J_Q."""
    _check(alpha, beta, lambda_q, lambda_f)
    dQ, df = _steps(J_Q, delta, J_f, e, lambda_q, lambda_f)
    return alpha * dQ + beta * _mv(nullspace_projector(J_Q, null_rtol), df)


def singular_value(J_Q, delta, J_f, e, *, alpha, beta, lambda_q, lambda_f, svd_k=DEFAULT_OPTIONS["svd_k"],
                   svd_rtol=DEFAULT_OPTIONS["svd_rtol"], **options) -> Tensor:
    """``alpha dQ + beta V_k V_k^T df`` on the least sensitive singular directions of J_Q^T J_Q."""
    _check(alpha, beta, lambda_q, lambda_f)
    dQ, df = _steps(J_Q, delta, J_f, e, lambda_q, lambda_f)
    return alpha * dQ + beta * _mv(smallest_singular_projector(J_Q, svd_k, svd_rtol), df)


def hierarchical(J_Q, delta, J_f, e, *, alpha, beta, lambda_q, lambda_f, null_rtol=DEFAULT_OPTIONS["null_rtol"],
                 hier_lambda=DEFAULT_OPTIONS["hier_lambda"], **options) -> Tensor:
    """Quasi-Newton step on the KKT system of ``min phi s.t. grad psi = 0`` (see the module doc).

    ``alpha dQ + beta N (N^T (J_f^T J_f + lambda_f I) N)^-1 N^T (J_f^T e - J_f^T J_f alpha dQ)``.
    The restricted inverse is formed without a ragged basis: with ``P = N N^T`` and
    ``M = J_f^T J_f + lambda_f I``, ``N (N^T M N)^-1 N^T = (P M P + I - P)^-1 - (I - P)``.
    With lambda_f = 0 and ``N^T J_f^T J_f N`` singular, a pseudo-inverse is used.
    """
    _check(alpha, beta, lambda_q, lambda_f)
    if hier_lambda is not None:
        if not hier_lambda >= 0:
            raise ValueError(f"hier_lambda must be >= 0, got {hier_lambda!r}")
        lambda_f = hier_lambda
    p = J_Q.shape[-1]
    dQ = alpha * gauss_newton_step(J_Q, delta, lambda_q)
    P = nullspace_projector(J_Q, null_rtol)
    I = torch.eye(p, dtype=J_Q.dtype, device=J_Q.device)
    JfT = J_f.transpose(-1, -2)
    M = JfT @ J_f + lambda_f * I
    inner = P @ M @ P + (I - P)
    if lambda_f > 0:
        inv, info = torch.linalg.inv_ex(inner)
        restricted = inv - (I - P)
        if bool((info != 0).any()):  # singular: NaN marks the step as unusable, callers reject it
            restricted = torch.where((info != 0)[..., None, None], torch.full_like(inv, float("nan")), restricted)
    else:
        restricted = P @ torch.linalg.pinv(P @ M @ P, hermitian=True) @ P
    g = _mv(JfT, e) - _mv(JfT @ J_f, dQ)
    return dQ + beta * _mv(restricted, g)


StrategyFn = Callable[..., Tensor]

STRATEGIES: Dict[str, StrategyFn] = {
    "rl": rl,
    "sum": weighted_sum,
    "hierarchical": hierarchical,
    "parallel": parallel,
    "orthogonal": orthogonal,
    "nullspace": nullspace,
    "svd": singular_value,
}


def get_strategy(name: str) -> StrategyFn:
    """The strategy function ``name``; raises ValueError listing the valid names."""
    try:
        return STRATEGIES[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown strategy {name!r}; valid strategies: {list(STRATEGIES)}") from None
