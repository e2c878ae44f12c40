"""Statistics a reader can trust at a glance (after Agarwal et al., Deep RL at the edge of the
statistical precipice, NeurIPS 2021): the interquartile mean of the final cost with a stratified
bootstrap CI, the share of failing runs with its Wilson interval, and performance profiles.

Computed with scipy (``scipy.stats.bootstrap``, ``trim_mean``, ``binomtest(...).proportion_ci``):
the same estimators as the rliable package, without its plotting dependencies. A lost run's final
cost counts as ``+inf`` (worse than any run that was not lost): the interquartile mean trims it
unless more than a quarter of the runs were lost.
"""
from __future__ import annotations

import math
from typing import Callable, Dict, List, Sequence, Tuple

import numpy as np

BOOTSTRAP_RESAMPLES = 2000
"""Resamples of the bootstrap CIs (seeded: the tables are the same bytes for the same rows)."""


def final_costs(rows: Sequence[dict]) -> np.ndarray:
    """``(n,)`` each run's final cost (ma100), ``+inf`` for a lost run or a non-finite cost."""
    out = []
    for r in rows:
        c = float(r["final_cost_ma100"])
        out.append(math.inf if int(r["lost_at_step"]) >= 0 or not math.isfinite(c) else c)
    return np.asarray(out, dtype=np.float64)


def failing(rows: Sequence[dict]) -> int:
    """Runs lost or diverged (the summary's ``lost_at_step >= 0`` or ``diverged``)."""
    return sum(1 for r in rows if int(r["lost_at_step"]) >= 0 or int(r["diverged"]))


def iqm(x: np.ndarray, axis: int = -1) -> np.ndarray:
    """Interquartile mean: the mean of the middle 50% (scipy's ``trim_mean(x, 0.25)``)."""
    from scipy import stats
    with np.errstate(invalid="ignore"):
        return stats.trim_mean(x, 0.25, axis=axis)


def iqm_ci(strata: Sequence[np.ndarray], level: float = 0.95, seed: int = 0) -> Tuple[float, float, float]:
    """IQM of the pooled samples and its stratified-bootstrap percentile CI (each stratum, e.g. a
    scenario, resampled on its own): ``(iqm, low, high)``. One stratum of one value: no interval (NaN)."""
    from scipy import stats
    strata = [np.asarray(s, dtype=np.float64) for s in strata if len(s)]
    pooled = np.concatenate(strata) if strata else np.zeros(0)
    if pooled.size == 0:
        return math.nan, math.nan, math.nan
    point = float(iqm(pooled))
    if pooled.size < 2 or all(np.all(s == s[0]) for s in strata):
        return point, (point if pooled.size >= 2 else math.nan), (point if pooled.size >= 2 else math.nan)

    def stat(*samples, axis=-1):
        return iqm(np.concatenate(samples, axis=axis), axis=axis)
    with np.errstate(invalid="ignore"):
        res = stats.bootstrap(tuple(strata), stat, n_resamples=BOOTSTRAP_RESAMPLES, confidence_level=level,
                              method="percentile", vectorized=True, paired=False, random_state=seed)
    return point, float(res.confidence_interval.low), float(res.confidence_interval.high)


def wilson(k: int, n: int, level: float = 0.95) -> Tuple[float, float]:
    """Wilson score interval of a proportion ``k / n``: ``(low, high)``."""
    from scipy import stats
    if n == 0:
        return math.nan, math.nan
    ci = stats.binomtest(int(k), int(n)).proportion_ci(confidence_level=level, method="wilson")
    return float(ci.low), float(ci.high)


def _num(x: float) -> str:
    return "inf" if x == math.inf else "nan" if not math.isfinite(x) else f"{x:.3g}"


def robust_table(rows: Sequence[dict], strategies: Sequence[str]) -> str:
    """Markdown: per scenario and strategy, the runs, the IQM of the final cost with its 95% bootstrap
    CI, the failing runs (lost or diverged) with the Wilson 95% interval of their share; then per
    strategy over all scenarios (the bootstrap stratified by scenario)."""
    scenarios = sorted({r["scenario"] for r in rows}, key=lambda s: (s != "nominal", s))
    head = ["| scenario | strategy | runs | IQM final cost [95% CI] | failing | failing share [95% Wilson] |",
            "|---|---|---|---|---|---|"]
    out = ["Interquartile mean (IQM) of the final cost (ma100) with a 95% percentile-bootstrap CI "
           f"({BOOTSTRAP_RESAMPLES} resamples; a lost run counts as +inf), and the runs that failed (lost or "
           "diverged) with the 95% Wilson interval of their share. The \"all\" rows pool the scenarios, "
           "resampling each scenario on its own (a stratified bootstrap).", ""] + head
    cells: Dict[Tuple[str, str], List[dict]] = {}
    for r in rows:
        cells.setdefault((r["scenario"], r["strategy"]), []).append(r)
    order = [s for s in strategies if any(k[1] == s for k in cells)]
    for sc in scenarios + ["all"]:
        for st in order:
            sel = [cells.get((s, st), []) for s in (scenarios if sc == "all" else [sc])]
            flat = [r for part in sel for r in part]
            if not flat:
                continue
            m, lo, hi = iqm_ci([final_costs(part) for part in sel])
            k, n = failing(flat), len(flat)
            wl, wh = wilson(k, n)
            out.append(f"| {sc} | {st} | {n} | {_num(m)} [{_num(lo)}, {_num(hi)}] | {k} | "
                       f"{k / n:.3f} [{wl:.3f}, {wh:.3f}] |")
    return "\n".join(out) + "\n"


def profile(costs: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Performance profile: ``(len(grid),)`` the fraction of runs whose final cost is at most x."""
    c = np.sort(np.asarray(costs, dtype=np.float64))
    return np.searchsorted(c, grid, side="right") / max(1, c.size)


def profile_figure(path: str, rows: Sequence[dict], strategies: Sequence[str], color: Callable[[str], str],
                   label: Callable[[str], str]) -> str:
    """One panel per scenario: the fraction of runs whose final cost is below x, per strategy (log x;
    a lost run is never below any x). Returns the path (a PNG)."""
    import matplotlib.pyplot as plt
    from experiments.figures import FIG_DPI, FONT, save_figure
    scenarios = sorted({r["scenario"] for r in rows}, key=lambda s: (s != "nominal", s))
    costs = final_costs(rows)
    finite = costs[np.isfinite(costs) & (costs > 0)]
    finite = finite if finite.size else np.array([0.01, 1.0])
    lo, hi = float(finite.min()) / 1.5, float(finite.max()) * 1.5
    grid = np.geomspace(lo, hi, 400)
    with plt.rc_context(FONT):
        fig, axes = plt.subplots(1, len(scenarios), figsize=(7.5, 4.4), dpi=FIG_DPI, sharey=True, squeeze=False)
        for ax, sc in zip(axes[0], scenarios):
            for st in strategies:
                sel = [r for r in rows if r["scenario"] == sc and r["strategy"] == st]
                if sel:
                    ax.step(grid, profile(final_costs(sel), grid), where="post", color=color(st),
                            label=label(st), lw=1.4)
            ax.set_xscale("log")
            ax.set_title(f"{sc} initial model")
            ax.set_xlabel("final cost (ma100) x")
            ax.grid(alpha=0.3)
        axes[0][0].set_ylabel("fraction of runs with cost <= x")
        handles, names = axes[0][0].get_legend_handles_labels()
        fig.legend(handles, names, loc="lower center", ncol=4, fontsize=8, frameon=False)
        fig.tight_layout(rect=(0, 0.14, 1, 1))
        return save_figure(fig, path)
