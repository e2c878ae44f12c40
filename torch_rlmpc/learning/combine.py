"""The seven ways of combining the RL and SYSID steps (the paper's section 3), and the registry a user adds to.

Every registered strategy is called the same way::

    step = STRATEGIES[name](J_Q, delta, J_f, e, *, alpha, beta, lambda_q, lambda_f, **options)

with ``J_Q (..., B, p)``, ``delta (..., B)``, ``J_f (..., M, p)``, ``e (..., M)`` and the total
parameter step ``(..., p)`` returned (leading dimensions are runs). ``dQ`` and ``df`` are the
regularised Gauss-Newton steps of :mod:`torch_rlmpc.learning.steps`.

A strategy declares its options when it is registered (:func:`register_strategy`). One
:class:`~torch_rlmpc.learning.config.TrainerConfig` holds the options of every strategy of a study, so
a strategy passes over the options that other registered strategies declare; an option that no
registered strategy declares is a ValueError naming the valid ones.

The built-in strategies' options:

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

import inspect
import math
import re
from dataclasses import dataclass, field
from typing import Callable, Dict, Mapping, Optional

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


def _dq(J_Q, delta, lambda_q, gn_steps=None):
    """``dQ (..., p)``: the caller's (``gn_steps[0]``, of these same arguments), else made here."""
    return gauss_newton_step(J_Q, delta, lambda_q) if gn_steps is None else gn_steps[0]


def _steps(J_Q, delta, J_f, e, lambda_q, lambda_f, gn_steps=None):
    """``(dQ (..., p), df (..., p))``: ``gn_steps`` when the caller made them (of these same arguments), else made here."""
    if gn_steps is not None:
        return gn_steps
    return _dq(J_Q, delta, lambda_q), gauss_newton_step(J_f, e, lambda_f)


def _mv(P: Tensor, v: Tensor) -> Tensor:
    return (P @ v.unsqueeze(-1)).squeeze(-1)


def rl(J_Q, delta, J_f, e, *, alpha, beta, lambda_q, lambda_f, gn_steps=None) -> Tensor:
    """Baseline, RL only: ``alpha dQ``."""
    _check(alpha, beta, lambda_q, lambda_f)
    return alpha * _dq(J_Q, delta, lambda_q, gn_steps)


def weighted_sum(J_Q, delta, J_f, e, *, alpha, beta, lambda_q, lambda_f, gn_steps=None) -> Tensor:
    """Weighted sum of steps: ``alpha dQ + beta df``."""
    _check(alpha, beta, lambda_q, lambda_f)
    dQ, df = _steps(J_Q, delta, J_f, e, lambda_q, lambda_f, gn_steps)
    return alpha * dQ + beta * df


def parallel(J_Q, delta, J_f, e, *, alpha, beta, lambda_q, lambda_f, gn_steps=None) -> Tensor:
    """``alpha dQ + beta P df`` with ``P = dQ dQ^T / dQ^T dQ`` (0 when dQ = 0)."""
    _check(alpha, beta, lambda_q, lambda_f)
    dQ, df = _steps(J_Q, delta, J_f, e, lambda_q, lambda_f, gn_steps)
    return alpha * dQ + beta * _mv(_parallel_projector(dQ), df)


def orthogonal(J_Q, delta, J_f, e, *, alpha, beta, lambda_q, lambda_f, gn_steps=None) -> Tensor:
    """``alpha dQ + beta (I - P) df`` with ``P = dQ dQ^T / dQ^T dQ`` (all of df when dQ = 0)."""
    _check(alpha, beta, lambda_q, lambda_f)
    dQ, df = _steps(J_Q, delta, J_f, e, lambda_q, lambda_f, gn_steps)
    return alpha * dQ + beta * (df - _mv(_parallel_projector(dQ), df))


def nullspace(J_Q, delta, J_f, e, *, alpha, beta, lambda_q, lambda_f,
              null_rtol=DEFAULT_OPTIONS["null_rtol"], gn_steps=None) -> Tensor:
    """``alpha dQ + beta N N^T df``, N an orthonormal basis of the numerical null space of J_Q^T J_Q."""
    _check(alpha, beta, lambda_q, lambda_f)
    dQ, df = _steps(J_Q, delta, J_f, e, lambda_q, lambda_f, gn_steps)
    return alpha * dQ + beta * _mv(nullspace_projector(J_Q, null_rtol), df)


def singular_value(J_Q, delta, J_f, e, *, alpha, beta, lambda_q, lambda_f, svd_k=DEFAULT_OPTIONS["svd_k"],
                   svd_rtol=DEFAULT_OPTIONS["svd_rtol"], gn_steps=None) -> Tensor:
    """``alpha dQ + beta V_k V_k^T df`` on the least sensitive singular directions of J_Q^T J_Q."""
    _check(alpha, beta, lambda_q, lambda_f)
    dQ, df = _steps(J_Q, delta, J_f, e, lambda_q, lambda_f, gn_steps)
    return alpha * dQ + beta * _mv(smallest_singular_projector(J_Q, svd_k, svd_rtol), df)


def hierarchical(J_Q, delta, J_f, e, *, alpha, beta, lambda_q, lambda_f, null_rtol=DEFAULT_OPTIONS["null_rtol"],
                 hier_lambda=DEFAULT_OPTIONS["hier_lambda"], gn_steps=None) -> Tensor:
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
    dQ = alpha * _dq(J_Q, delta, lambda_q, gn_steps)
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
"""``fn(J_Q, delta, J_f, e, *, alpha, beta, lambda_q, lambda_f, **its_options) -> step (..., p)``."""

STEP_ARGUMENTS = ("alpha", "beta", "lambda_q", "lambda_f")
"""The keyword arguments every strategy takes (the step lengths and the regularisers)."""

_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_-]*$")
_PLAIN = (type(None), bool, int, float, str)


@dataclass(frozen=True)
class Strategy:
    """A registered strategy: its name, its function and its options (name -> default value).

    Calling it checks the step arguments and the options (see the module doc), fills in the
    defaults of its own options, and calls ``fn`` with those only.
    """

    name: str
    fn: StrategyFn
    options: Mapping[str, object] = field(default_factory=dict)
    takes_steps: bool = False
    """``fn`` also takes ``gn_steps=(dQ (..., p), df (..., p))``, the two Gauss-Newton steps of its
    arguments made by the caller (the built-in strategies do; the trainer makes them once per update)."""

    def __call__(self, J_Q: Tensor, delta: Tensor, J_f: Tensor, e: Tensor, *, alpha, beta, lambda_q, lambda_f,
                 gn_steps=None, **options) -> Tensor:
        """The strategy's step ``(..., p)``; ``gn_steps``: ``(dQ, df)`` of these arguments when the caller
        has them (used by a strategy that takes them, else ignored)."""
        _check(alpha, beta, lambda_q, lambda_f)
        check_options(options, self.name)
        own = {k: options.get(k, default) for k, default in self.options.items()}
        if gn_steps is not None and self.takes_steps:
            own["gn_steps"] = gn_steps
        return self.fn(J_Q, delta, J_f, e, alpha=alpha, beta=beta, lambda_q=lambda_q, lambda_f=lambda_f, **own)


STRATEGIES: Dict[str, Strategy] = {}
"""The registered strategies by name, in registration order (the built-in seven first)."""


_DECLARED: list = [None, None]      # (the registered strategies, their declared options) last seen


def declared_options() -> Dict[str, object]:
    """Every option that a registered strategy declares, with its default (the first declaration's).

    Made again only when the registered strategies have changed (a copy is returned)."""
    now = tuple(STRATEGIES.values())
    if _DECLARED[0] != now:
        out: Dict[str, object] = {}
        for st in now:
            for k, v in getattr(st, "options", {}).items():
                out.setdefault(k, v)
        _DECLARED[:] = [now, out]
    return dict(_DECLARED[1])


def check_options(options: Mapping[str, object], strategy: Optional[str] = None) -> None:
    """Raise ValueError for an option that no registered strategy declares, naming the valid ones."""
    known = declared_options()
    unknown = sorted(set(options) - set(known))
    if unknown:
        own = f"strategy {strategy!r} takes {sorted(STRATEGIES[strategy].options) if strategy in STRATEGIES else []}; "
        raise ValueError(f"unknown strategy option {unknown[0]!r}; {own if strategy else ''}"
                         f"the registered strategies' options: {sorted(known)}")


def register_strategy(name: str, fn: StrategyFn, options: Optional[Mapping[str, object]] = None, *,
                      replace: bool = False) -> Strategy:
    """Register ``fn`` as the strategy ``name``, usable by :func:`~torch_rlmpc.learn`, the
    :class:`~torch_rlmpc.Trainer` and the studies; returns the :class:`Strategy`.

    Args:
        name: letters, digits, ``_`` and ``-``, starting with a letter (it is a command-line value).
        fn: ``fn(J_Q (..., B, p), delta (..., B), J_f (..., M, p), e (..., M), *, alpha, beta,
            lambda_q, lambda_f, **its_options)`` returning the parameter step ``(..., p)``.
        options: the strategy's own options, name -> default (None, bool, int, float or str: plain
            data, for checkpoints); their values come from
            :attr:`~torch_rlmpc.TrainerConfig.extra_options` or, for the built-in options, the
            config's fields of the same names.
        replace: allow replacing a strategy registered before (not a built-in one).

    Raises ValueError naming what is wrong: a bad or taken name, a function that does not take the
    arguments above, an option that is not an identifier, clashes with a step argument or has a
    default that is not plain data.
    """
    if not isinstance(name, str) or not _NAME.match(name):
        raise ValueError(f"a strategy name must be letters, digits, '_' or '-', starting with a letter, got {name!r}")
    options = dict(options or {})
    same = name in STRATEGIES and STRATEGIES[name].fn is fn and dict(STRATEGIES[name].options) == options
    if same:               # registered again as it is (e.g. a module imported a second time)
        return STRATEGIES[name]
    if name in BUILTIN_STRATEGIES or (name in STRATEGIES and not replace):
        what = "a built-in strategy" if name in BUILTIN_STRATEGIES else "registered already (replace=True replaces it)"
        raise ValueError(f"strategy {name!r} is {what}; registered strategies: {list(STRATEGIES)}")
    if not callable(fn):
        raise ValueError(f"strategy {name!r}: fn must be callable, got {type(fn).__name__}")
    for k, v in options.items():
        if not isinstance(k, str) or not k.isidentifier() or k in STEP_ARGUMENTS + ("gn_steps",):
            raise ValueError(f"strategy {name!r}: an option name must be an identifier other than "
                             f"{', '.join(STEP_ARGUMENTS)} and gn_steps, got {k!r}")
        if not isinstance(v, _PLAIN) or (isinstance(v, float) and math.isnan(v)):
            raise ValueError(f"strategy {name!r}: the default of option {k!r} must be None, a bool, int, float "
                             f"(not NaN) or str, got {v!r}")
    try:
        inspect.signature(fn).bind(None, None, None, None, **dict.fromkeys(STEP_ARGUMENTS), **options)
    except TypeError as exc:
        raise ValueError(f"strategy {name!r}: fn must take (J_Q, delta, J_f, e, *, "
                         f"{', '.join(STEP_ARGUMENTS + tuple(options))}): {exc}") from None
    except ValueError:      # no signature to inspect (some builtins): trust it
        pass
    STRATEGIES[name] = Strategy(name, fn, options)
    return STRATEGIES[name]


def unregister_strategy(name: str) -> None:
    """Remove a strategy registered by :func:`register_strategy` (the built-in ones stay)."""
    if name in BUILTIN_STRATEGIES:
        raise ValueError(f"strategy {name!r} is built in and cannot be removed")
    if name not in STRATEGIES:
        raise ValueError(f"unknown strategy {name!r}; registered strategies: {list(STRATEGIES)}")
    del STRATEGIES[name]


def strategies_with_option(option: str):
    """The names of the registered strategies that declare ``option``, in registration order."""
    return [n for n, st in STRATEGIES.items() if option in getattr(st, "options", {})]


def get_strategy(name: str) -> StrategyFn:
    """The registered strategy ``name``; raises ValueError listing the valid names."""
    try:
        return STRATEGIES[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown strategy {name!r}; valid strategies: {list(STRATEGIES)}") from None


_NULL = {"null_rtol": DEFAULT_OPTIONS["null_rtol"]}
for _name, _fn, _opts in (
        ("rl", rl, {}), ("sum", weighted_sum, {}),
        ("hierarchical", hierarchical, {**_NULL, "hier_lambda": DEFAULT_OPTIONS["hier_lambda"]}),
        ("parallel", parallel, {}), ("orthogonal", orthogonal, {}), ("nullspace", nullspace, _NULL),
        ("svd", singular_value, {"svd_k": DEFAULT_OPTIONS["svd_k"], "svd_rtol": DEFAULT_OPTIONS["svd_rtol"]})):
    STRATEGIES[_name] = Strategy(_name, _fn, _opts, takes_steps=True)
BUILTIN_STRATEGIES = tuple(STRATEGIES)
"""The seven strategies of the paper, in its order (they cannot be replaced or removed)."""
