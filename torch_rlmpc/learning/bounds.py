"""Parameter bounds a user sets by name: ``{"B": (0.0, None)}`` -> lower and upper vectors of theta.

A key is a parameter's name (every entry of it: ``"B"``) or one entry's label as
:meth:`~torch_rlmpc.problem.LinearMPCProblem.param_labels` writes it (``"B[1,0]"``, ``"b[0]"``);
an entry named both ways takes the entry's own bound. A value is ``(low, high)``, each a real number
or None (no bound on that side); ``low <= high``. The symmetric terminal weight S cannot be bounded
(it is projected onto the PSD cone after every step, which a bound would contradict).

Every strategy's step respects the bounds through the bounded step of
:mod:`torch_rlmpc.learning.boxqp`, and the safety guard only rolls back to parameters the run has
held, so they hold for the whole run once the initial parameters satisfy them.
"""
from __future__ import annotations

import math
from typing import Dict, Mapping, Optional, Tuple

import numpy as np
import torch
from torch import Tensor

from torch_rlmpc.validation import describe

Bounds = Dict[str, Tuple[Optional[float], Optional[float]]]


def _side(key: str, which: str, v) -> Optional[float]:
    if v is None:
        return None
    ok = not isinstance(v, (bool, np.bool_)) and isinstance(v, (int, float, np.integer, np.floating))
    if not ok or math.isnan(float(v)):
        raise ValueError(f"bounds[{key!r}] {which} must be a real number or None (no bound), got {describe(v)}")
    x = float(v)
    return None if math.isinf(x) and ((which == "low") == (x < 0)) else x


def normalise_bounds(bounds) -> Bounds:
    """Check the form of ``bounds`` (a mapping of str to ``(low, high)``) and return it as plain data
    (floats or None, in insertion order); None gives ``{}``. Names are checked against a problem by
    :func:`bound_vectors`. Raises ValueError naming the bad key or value."""
    if bounds is None:
        return {}
    if not isinstance(bounds, Mapping):
        raise ValueError(f"bounds must be a dict of parameter name -> (low, high), e.g. {{'B': (0.0, None)}}, "
                         f"got {describe(bounds)}")
    out: Bounds = {}
    for key, pair in bounds.items():
        if not isinstance(key, str) or not key:
            raise ValueError(f"bounds keys must be parameter names or entry labels such as 'B' or 'B[1,0]', "
                             f"got {key!r}")
        if isinstance(pair, (str, bytes)) or not hasattr(pair, "__len__") or len(pair) != 2:
            raise ValueError(f"bounds[{key!r}] must be a pair (low, high) of numbers or None, got {describe(pair)}")
        lo, hi = _side(key, "low", pair[0]), _side(key, "high", pair[1])
        if lo is not None and hi is not None and lo > hi:
            raise ValueError(f"bounds[{key!r}] must have low <= high, got ({lo:g}, {hi:g})")
        out[key] = (lo, hi)
    return out


def bound_vectors(bounds: Bounds, problem) -> Tuple[Tensor, Tensor]:
    """``(lower (p,), upper (p,))`` float64 vectors of theta (``-inf`` / ``inf`` where unbounded).

    Raises ValueError for a key that names no parameter or entry of ``problem`` (listing the valid
    names) and for a bound on S.
    """
    labels = problem.param_labels()
    index = {lab: k for k, lab in enumerate(labels)}
    sl = problem.param_slices
    lower = torch.full((problem.num_params,), -math.inf, dtype=torch.float64)
    upper = torch.full((problem.num_params,), math.inf, dtype=torch.float64)
    whole = [(k, v) for k, v in bounds.items() if k in sl]
    entries = [(k, v) for k, v in bounds.items() if k not in sl]
    for key, (lo, hi) in whole + entries:          # entries after names: an entry's own bound wins
        if key in sl:
            idx = list(range(sl[key].start, sl[key].stop))
        elif key in index:
            idx = [index[key]]
        else:
            raise ValueError(f"bounds names {key!r}, which is no parameter or entry of this problem; valid: "
                             f"{', '.join(n for n in sl if n != 'S')} or an entry such as "
                             f"{labels[sl['B'].start if 'B' in sl else problem.model_slice.start]!r}")
        if any(sl["S"].start <= i < sl["S"].stop for i in idx):
            raise ValueError(f"bounds[{key!r}]: S cannot be bounded (it is kept symmetric PSD by projection)")
        lower[idx] = -math.inf if lo is None else lo
        upper[idx] = math.inf if hi is None else hi
    return lower, upper


def check_inside(theta: Tensor, lower: Tensor, upper: Tensor, labels) -> None:
    """Raise ValueError naming the first entry of ``theta (R, p)`` outside ``[lower, upper]``."""
    bad = (theta < lower) | (theta > upper)
    if bool(bad.any()):
        r, k = (int(i) for i in torch.nonzero(bad)[0])
        raise ValueError(f"the initial theta of run {r} has {labels[k]} = {float(theta[r, k]):g}, outside its bounds "
                         f"[{float(lower[k]):g}, {float(upper[k]):g}]; start inside the bounds")
