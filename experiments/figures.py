"""The paper's six figures from a study's history (matplotlib, Agg backend)."""
from __future__ import annotations

import functools
import os
import warnings
from typing import Dict, List

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from torch_rlmpc.learning.combine import STRATEGIES  # noqa: E402
from torch_rlmpc.learning.history import moving_average  # noqa: E402
from experiments.study.outdir import atomic_write  # noqa: E402

FIG_DPI = 160
"""Dots per inch of the figures: 7.5 inches wide makes 1200 px (TensorBoard shows images as
thumbnails of its card width; "Show actual image size" shows them whole)."""
FONT = {"font.size": 12, "axes.titlesize": 13, "legend.fontsize": 10}
"""Text sizes of the figures: legible in a TensorBoard thumbnail of about 340 px."""
DESCRIPTIONS = {
    "fig1_baseline": "fig. 1 of the paper: one baseline (RL-only) run's states and input over time, with the bounds",
    "fig2_stage_cost_nominal": "fig. 2: 100-step moving average of the stage cost per strategy, nominal initial model",
    "fig3_param_error_nominal": "fig. 3: parameter error (model parameters - true, 2-norm) per strategy, nominal initial model",
    "fig4_td_error_nominal": "fig. 4: 100-step moving average of |TD error| per strategy, nominal initial model",
    "fig5_stage_cost_poor": "fig. 5: 100-step moving average of the stage cost per strategy, poor initial model",
    "fig6_param_error_poor": "fig. 6: parameter error (model parameters - true, 2-norm) per strategy, poor initial model",
    "performance_profiles": "performance profiles: the fraction of runs whose final cost (ma100) is at most x, per "
                            "strategy and scenario (a lost run is never below x)",
}
"""What each figure of :func:`paper_figures` shows (its TensorBoard description)."""
COLORS = {"rl": "black", "sum": "tab:orange", "hierarchical": "tab:purple", "parallel": "tab:blue",
          "orthogonal": "tab:red", "nullspace": "tab:green", "svd": "tab:brown"}
"""The built-in strategies' colours (:func:`strategy_color` gives every registered strategy one)."""
LABELS = {"rl": "baseline (RL only)", "sum": "weighted sum", "hierarchical": "hierarchical",
          "parallel": "parallel projection", "orthogonal": "orthogonal projection",
          "nullspace": "nullspace projection", "svd": "singular value projection"}
"""The built-in strategies' legend labels (:func:`strategy_label`: any other strategy is labelled by its name)."""
EXTRA_COLORS = ("tab:pink", "tab:olive", "tab:cyan", "tab:gray", "gold", "navy", "teal", "maroon")
"""Colours of strategies registered beyond the built-in ones, by their order of registration."""


def strategy_order(names) -> list:
    """``names`` in the registry's order (strategies that are not registered last, as given)."""
    names = list(dict.fromkeys(names))
    order = list(STRATEGIES)
    return sorted(names, key=lambda n: (order.index(n) if n in order else len(order), names.index(n)))


def strategy_color(strategy: str) -> str:
    """A strategy's line colour: the built-in ones' fixed colours, then :data:`EXTRA_COLORS` in turn."""
    if strategy in COLORS:
        return COLORS[strategy]
    extra = [n for n in STRATEGIES if n not in COLORS]
    k = extra.index(strategy) if strategy in extra else len(extra)
    return EXTRA_COLORS[k % len(EXTRA_COLORS)]


def strategy_label(strategy: str) -> str:
    """A strategy's legend label."""
    return LABELS.get(strategy, strategy)


def lost_steps(history) -> np.ndarray:
    """``(R,)`` the step at which each run was lost (its env's ``terminated``; -1: never)."""
    return np.asarray(history.terminated_at)


def _band(ax, series: np.ndarray, strategy: str, lost: int = 0, log: bool = False):
    """Mean over seeds (rows) with a 95% t-interval band; ``lost`` runs were left out (said in the legend)."""
    from scipy import stats
    label = strategy_label(strategy) + (f" ({lost} lost run{'s' if lost > 1 else ''} left out)" if lost else "")
    if series.shape[0] == 0:
        ax.plot([], [], color=strategy_color(strategy), label=label)
        return
    t = np.arange(1, series.shape[1] + 1)
    with np.errstate(invalid="ignore", over="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)   # columns without any finite value
        mean = np.nanmean(series, axis=0)
        ax.plot(t, mean, color=strategy_color(strategy), label=label, lw=1.4)
        k = series.shape[0]
        if k > 1:
            half = stats.t.ppf(0.975, k - 1) * np.nanstd(series, axis=0, ddof=1) / np.sqrt(k)
            lo = mean - half
            if log:  # a band below zero has no place on a log axis: clip it at a fraction of the mean
                lo = np.maximum(lo, 0.2 * mean)
            ax.fill_between(t, lo, mean + half, color=strategy_color(strategy), alpha=0.15, lw=0)


def save_figure(fig, path: str) -> str:
    """Write ``fig`` as a PNG at ``path`` atomically (a temporary file, then a rename), and close it."""
    try:
        atomic_write(path, lambda fh: fig.savefig(fh, format="png"))
    finally:
        plt.close(fig)
    return path


def _spans_decades(series: List[np.ndarray]) -> bool:
    if not series:
        return False
    vals = np.concatenate([np.ravel(s) for s in series])
    vals = vals[np.isfinite(vals) & (vals > 0)]
    return vals.size > 0 and vals.max() / max(vals.min(), 1e-300) > 30


def _font(fn):
    """Draw the figure of ``fn`` with the FONT sizes."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with plt.rc_context(FONT):
            return fn(*args, **kwargs)
    return wrapper


@_font
def strategy_figure(path: str, curves: Dict[str, np.ndarray], title: str, ylabel: str,
                    lost: Dict[str, int] = None) -> str:
    """One curve per strategy (mean over seeds with a 95% band); log scale when the data span decades."""
    lost = lost or {}
    fig, ax = plt.subplots(figsize=(7.5, 4.2), dpi=FIG_DPI)
    log = _spans_decades([c for c in curves.values() if c.size])
    for strategy, series in curves.items():
        _band(ax, series, strategy, lost.get(strategy, 0), log)
    if log:
        ax.set_yscale("log")
    ax.set_xlabel("time step")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, alpha=0.3, which="both")
    ax.legend(ncol=2, loc="best")
    fig.tight_layout()
    save_figure(fig, path)
    return path


@_font
def baseline_figure(path: str, states: np.ndarray, actions: np.ndarray, title: str, case) -> str:
    """Every state and input of one run over time, with the constraint bounds.

    Args:
        states: ``(T+1, nx)``; actions: ``(T, nu)``; case: the case study (bounds, labels).
    """
    pb = case.problem
    nx, nu = pb.nx, pb.nu
    actions = actions.reshape(actions.shape[0], -1)
    fig, axes = plt.subplots(nx + nu, 1, figsize=(7.5, 2.0 * (nx + nu)), dpi=FIG_DPI, sharex=True, squeeze=False)
    axes = axes[:, 0]
    t = np.arange(states.shape[0])
    for i in range(nx):
        ax = axes[i]
        ax.plot(t, states[:, i], lw=0.8, color="tab:blue")
        for k, bound in enumerate((pb.x_lower[i], pb.x_upper[i])):
            if np.isfinite(bound):
                ax.axhline(bound, color="tab:red", ls="--", lw=1, label="bounds" if k == 0 else None)
        ax.set_ylabel(f"${case.state_labels[i]}$")
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="upper right")
    for j in range(nu):
        ax = axes[nx + j]
        ax.plot(np.arange(actions.shape[0]), actions[:, j], lw=0.8, color="tab:green")
        ax.axhline(pb.u_lower[j], color="tab:red", ls="--", lw=1)
        ax.axhline(pb.u_upper[j], color="tab:red", ls="--", lw=1)
        ax.set_ylabel(f"$u_{j + 1}$" if nu > 1 else "$u$")
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("time step")
    axes[0].set_title(title)
    fig.tight_layout()
    save_figure(fig, path)
    return path


def paper_figures(folder: str, runs, history, case) -> Dict[str, str]:
    """Write the six figures of the paper's layout into ``folder``; returns name -> path.

    Args:
        runs: the RunSpec of each row of the history.
        history: the trainer's :class:`~torch_rlmpc.learning.history.History`.
        case: the case study (bounds and labels for fig. 1, its model's parameter names for figs. 3 and 6).
    """
    os.makedirs(folder, exist_ok=True)
    out = {}
    ma_cost = moving_average(history.stage_cost)
    ma_td = moving_average(np.abs(history.td_abs))

    def rows(scenario, strategy):
        return [i for i, r in enumerate(runs) if r.scenario == scenario and r.strategy == strategy]

    lost_run = lost_steps(history) >= 0

    def curves(scenario, data):
        """Rows of each strategy, lost runs left out (they stop where they were lost)."""
        res, lost = {}, {}
        for strategy in strategy_order(r.strategy for r in runs):
            idx = rows(scenario, strategy)
            if idx:
                keep = [i for i in idx if not lost_run[i]]
                res[strategy] = data[keep]
                lost[strategy] = len(idx) - len(keep)
        return res, lost

    scenarios = sorted({r.scenario for r in runs}, key=lambda s: (s != "nominal", s))
    base_sc = "nominal" if "nominal" in scenarios else scenarios[0]
    base_strategy = "rl" if rows(base_sc, "rl") else runs[0].strategy
    i0 = rows(base_sc, base_strategy)[0]
    out["fig1_baseline"] = baseline_figure(os.path.join(folder, "fig1_baseline.png"), history.states[i0],
                                           history.actions[i0],
                                           f"{LABELS.get(base_strategy, base_strategy)}, {base_sc} scenario, seed {runs[i0].seed}",
                                           case)
    perr = f"parameter error ||{case.model_label} - true||"
    specs = [("fig2_stage_cost_nominal", "nominal", ma_cost, "100-step moving average of stage cost"),
             ("fig3_param_error_nominal", "nominal", history.param_error, perr),
             ("fig4_td_error_nominal", "nominal", ma_td, "100-step moving average of |TD error|"),
             ("fig5_stage_cost_poor", "poor", ma_cost, "100-step moving average of stage cost"),
             ("fig6_param_error_poor", "poor", history.param_error, perr)]
    for name, scenario, data, ylabel in specs:
        if scenario not in scenarios:
            continue
        series, lost = curves(scenario, data)
        out[name] = strategy_figure(os.path.join(folder, name + ".png"), series,
                                    f"{scenario} initial model (mean over seeds, 95% CI)", ylabel, lost)
    return out


def read_png(path: str) -> np.ndarray:
    """An image file as ``(H, W, 3)`` uint8 (for TensorBoard)."""
    img = plt.imread(path)
    if img.dtype != np.uint8:
        img = (np.clip(img, 0, 1) * 255).astype(np.uint8)
    return img[..., :3]
