"""Statistics of the study's summaries."""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np


def mean_ci95(values: Sequence[float]):
    """Mean and half-width of the 95% confidence interval (Student t over seeds); NaN width for one seed."""
    from scipy import stats
    x = np.asarray([v for v in values if np.isfinite(v)], dtype=np.float64)
    if x.size == 0:
        return float("nan"), float("nan")
    m = float(x.mean())
    if x.size < 2:
        return m, float("nan")
    half = float(stats.t.ppf(0.975, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size))
    return m, half


def fmt(x: float) -> str:
    """Deterministic text of a float for the CSV (12 significant digits)."""
    return "nan" if not np.isfinite(x) else f"{x:.12g}"
