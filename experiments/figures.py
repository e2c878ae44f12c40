"""The paper's six figures from a study's history (matplotlib, Agg backend)."""
from __future__ import annotations

import os
from typing import Dict, List, Sequence, Tuple

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from torch_rlmpc.plant import X_LOWER, X_UPPER  # noqa: E402
from torch_rlmpc.trainer import moving_average  # noqa: E402

COLORS = {"rl": "black", "sum": "tab:orange", "hierarchical": "tab:purple", "parallel": "tab:blue",
          "orthogonal": "tab:red", "nullspace": "tab:green", "svd": "tab:brown"}
LABELS = {"rl": "baseline (RL only)", "sum": "weighted sum", "hierarchical": "hierarchical",
          "parallel": "parallel projection", "orthogonal": "orthogonal projection",
          "nullspace": "nullspace projection", "svd": "singular value projection"}


def _band(ax, series: np.ndarray, strategy: str):
    """Mean over seeds (rows) with a 95% t-interval band."""
    from scipy import stats
    t = np.arange(1, series.shape[1] + 1)
    mean = np.nanmean(series, axis=0)
    ax.plot(t, mean, color=COLORS.get(strategy), label=LABELS.get(strategy, strategy), lw=1.4)
    k = series.shape[0]
    if k > 1:
        half = stats.t.ppf(0.975, k - 1) * np.nanstd(series, axis=0, ddof=1) / np.sqrt(k)
        ax.fill_between(t, mean - half, mean + half, color=COLORS.get(strategy), alpha=0.18, lw=0)


def _spans_decades(series: List[np.ndarray]) -> bool:
    vals = np.concatenate([np.ravel(s) for s in series])
    vals = vals[np.isfinite(vals) & (vals > 0)]
    return vals.size > 0 and vals.max() / max(vals.min(), 1e-300) > 30


def strategy_figure(path: str, curves: Dict[str, np.ndarray], title: str, ylabel: str) -> str:
    """One curve per strategy (mean over seeds with a 95% band); log scale when the data span decades."""
    fig, ax = plt.subplots(figsize=(7.5, 4.2), dpi=110)
    for strategy, series in curves.items():
        _band(ax, series, strategy)
    if _spans_decades(list(curves.values())):
        ax.set_yscale("log")
    ax.set_xlabel("time step")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, alpha=0.3, which="both")
    ax.legend(fontsize=8, ncol=2, loc="best")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def baseline_figure(path: str, states: np.ndarray, actions: np.ndarray, title: str) -> str:
    """States x1, x2 and action u of one run over time, with the constraint bounds."""
    fig, axes = plt.subplots(3, 1, figsize=(7.5, 6.0), dpi=110, sharex=True)
    t = np.arange(states.shape[0])
    for i, ax in enumerate(axes[:2]):
        ax.plot(t, states[:, i], lw=0.8, color="tab:blue")
        ax.axhline(X_LOWER[i], color="tab:red", ls="--", lw=1, label="bounds")
        ax.axhline(X_UPPER[i], color="tab:red", ls="--", lw=1)
        ax.set_ylabel(f"$x_{i + 1}$")
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=8, loc="upper right")
    axes[2].plot(np.arange(actions.shape[0]), actions, lw=0.8, color="tab:green")
    axes[2].axhline(-1, color="tab:red", ls="--", lw=1)
    axes[2].axhline(1, color="tab:red", ls="--", lw=1)
    axes[2].set_ylabel("$u$")
    axes[2].set_xlabel("time step")
    axes[2].grid(True, alpha=0.3)
    axes[0].set_title(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def paper_figures(folder: str, runs, history) -> Dict[str, str]:
    """Write the six figures into ``folder``; returns name -> path.

    Args:
        runs: the RunSpec of each row of the history.
        history: the trainer's :class:`History`.
    """
    os.makedirs(folder, exist_ok=True)
    out = {}
    ma_cost = moving_average(history.stage_cost)
    ma_td = moving_average(np.abs(history.td_abs))

    def rows(scenario, strategy):
        return [i for i, r in enumerate(runs) if r.scenario == scenario and r.strategy == strategy]

    def curves(scenario, data):
        res = {}
        for strategy in COLORS:
            idx = rows(scenario, strategy)
            if idx:
                res[strategy] = data[idx]
        return res

    scenarios = sorted({r.scenario for r in runs}, key=lambda s: (s != "nominal", s))
    base_sc = "nominal" if "nominal" in scenarios else scenarios[0]
    base_strategy = "rl" if rows(base_sc, "rl") else runs[0].strategy
    i0 = rows(base_sc, base_strategy)[0]
    out["fig1_baseline"] = baseline_figure(os.path.join(folder, "fig1_baseline.png"), history.states[i0],
                                           history.actions[i0],
                                           f"{LABELS.get(base_strategy, base_strategy)}, {base_sc} scenario, seed {runs[i0].seed}")
    specs = [("fig2_stage_cost_nominal", "nominal", ma_cost, "100-step moving average of stage cost"),
             ("fig3_param_error_nominal", "nominal", history.param_error, "parameter error ||[A,B,b] - true||"),
             ("fig4_td_error_nominal", "nominal", ma_td, "100-step moving average of |TD error|"),
             ("fig5_stage_cost_poor", "poor", ma_cost, "100-step moving average of stage cost"),
             ("fig6_param_error_poor", "poor", history.param_error, "parameter error ||[A,B,b] - true||")]
    for name, scenario, data, ylabel in specs:
        if scenario not in scenarios:
            continue
        out[name] = strategy_figure(os.path.join(folder, name + ".png"), curves(scenario, data),
                                    f"{scenario} initial model", ylabel)
    return out


def read_png(path: str) -> np.ndarray:
    """An image file as ``(H, W, 3)`` uint8 (for TensorBoard)."""
    img = plt.imread(path)
    if img.dtype != np.uint8:
        img = (np.clip(img, 0, 1) * 255).astype(np.uint8)
    return img[..., :3]
