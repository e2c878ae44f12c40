"""One TensorBoard run per scenario and strategy: the mean and 10/90% quantiles over seeds of the
100-step average cost and of the parameter error, with a Custom Scalars layout of margin charts.

With a study's 140 per-seed runs overlaid, TensorBoard's charts are one unreadable band; these
aggregate runs (``<out>/aggregate/<scenario>/<strategy>``) hold only ``aggregate/...`` tags, which
sort first, so the Time Series tab opens on 14 curves per chart (one per scenario and strategy), and
the Custom Scalars tab shows each as its mean with a 10-90% band. Lost runs are left out of the
statistics from the step they were lost.
"""
from __future__ import annotations

import os
import warnings
from typing import Sequence

import numpy as np

from torch_rlmpc.learning.history import moving_average
from torch_rlmpc.learning.logger import RunLoggers

SERIES = {"cost_ma100": "100-step average stage cost", "param_error": "parameter error (the model's parameters - true, 2-norm)"}
"""The aggregated series (tag stem -> what it is)."""
QUANTILES = (0.1, 0.9)

TAGS = {f"aggregate/{k}_{stat}": f"{what}: {label} over the seeds of one scenario and strategy"
        for k, what in SERIES.items()
        for stat, label in (("mean", "mean"), ("q10", "10% quantile"), ("q90", "90% quantile"))}

LAYOUT = {"aggregate over seeds (mean, 10-90% band)": {
    what: ["Margin", [f"aggregate/{k}_mean", f"aggregate/{k}_q10", f"aggregate/{k}_q90"]]
    for k, what in SERIES.items()}}
"""The Custom Scalars layout: one margin chart per series."""


def aggregate_series(runs, history, every: int = 10):
    """``{(scenario, strategy): {tag: (T', ) values}}`` and the steps ``(T',)`` (every ``every`` steps
    and the last), the statistics over the seeds not lost at that step."""
    T = history.stage_cost.shape[1]
    steps = np.unique(np.r_[np.arange(every, T + 1, every), T]) if T else np.zeros(0, dtype=int)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        data = {"cost_ma100": moving_average(history.stage_cost), "param_error": np.asarray(history.param_error)}
    lost = np.asarray(history.terminated_at)
    out = {}
    for key in dict.fromkeys((r.scenario, r.strategy) for r in runs):
        idx = [i for i, r in enumerate(runs) if (r.scenario, r.strategy) == key]
        vals = {}
        for k, arr in data.items():
            a = arr[idx][:, steps - 1].astype(np.float64)
            gone = (lost[idx][:, None] >= 0) & (steps[None, :] >= lost[idx][:, None])
            a[gone] = np.nan
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)   # a step where every seed is lost
                vals[f"aggregate/{k}_mean"] = np.nanmean(a, 0)
                vals[f"aggregate/{k}_q10"] = np.nanquantile(a, QUANTILES[0], 0)
                vals[f"aggregate/{k}_q90"] = np.nanquantile(a, QUANTILES[1], 0)
        out[key] = vals
    return out, steps


def write_aggregate_runs(out: str, runs: Sequence, history, every: int = 10) -> list:
    """Write the aggregate runs under ``<out>/aggregate/``; returns their folders."""
    series, steps = aggregate_series(runs, history, every)
    keys = list(series)
    dirs = [os.path.join(out, "aggregate", sc, st) for sc, st in keys]
    logger = RunLoggers(dirs, descriptions=TAGS)
    try:
        tags = list(TAGS)
        for j, t in enumerate(steps):
            logger.scalars(int(t), {tag: np.array([series[k][tag][j] for k in keys]) for tag in tags})
        logger.custom_scalars(LAYOUT)
    finally:
        logger.close()
    return dirs
