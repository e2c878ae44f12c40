"""A finished study's outputs: summary.csv, summary.md, convergence.md, claims.md, history.npz and
the figures; and the one line for a study that stopped."""
from __future__ import annotations

import dataclasses
import math
import os
import sys
import warnings
from typing import List

import numpy as np

from experiments.claims import evaluate as evaluate_claims, markdown as claims_markdown
from experiments.figures import (DESCRIPTIONS as FIGURE_DESCRIPTIONS, lost_steps, paper_figures, read_png,
                                 strategy_color, strategy_label)
from experiments.study.identification import identification_markdown
from experiments.study.checkpoints import newest_complete_checkpoint
from experiments.study.cli import StudyError, valid_strategies, fail, os_error_text
from experiments.study.outdir import atomic_write, atomic_write_text
from experiments.study.aggregate import write_aggregate_runs
from experiments.study.robust import profile_figure, robust_table
from experiments.study.stats import fmt, mean_ci95
from torch_rlmpc.learning.history import divergence, moving_average
from torch_rlmpc.learning.logger import RunLoggers


CSV_COLUMNS = ["scenario", "strategy", "seed", "final_cost_ma100", "final_param_error", "final_td_ma100",
               "solver_failures", "rejected_steps", "rollbacks", "initial_cost_ma100", "initial_param_error", "max_abs_state", "lost_at_step",
               "diverged", "above_start"]


def summary_rows(runs, history, divergence_cost: float = math.inf) -> List[dict]:
    """One row per run (the columns of summary.csv). ``diverged`` (0/1): the last 100 steps' mean
    cost is at least ``divergence_cost`` (the case study's) or more than twice the first 100 steps';
    ``above_start`` (0/1): it is above the first 100 steps' (torch_rlmpc.learning.history.divergence). A run
    that is not lost and has a NaN or infinite stage cost in its last 100 steps counts as diverged."""
    ma_cost = moving_average(history.stage_cost)
    div, above = divergence(history.stage_cost, divergence_cost)
    ma_td = moving_average(np.abs(history.td_abs))
    lost = lost_steps(history)
    rows = []
    for i, r in enumerate(runs):
        # a run not lost with a cost in its last 100 steps that is not a finite number (an overflow, a
        # NaN state: the moving average skips them) has diverged; never neither lost nor diverged
        nan_cost = lost[i] < 0 and not np.isfinite(history.stage_cost[i, -100:]).all()
        rows.append({
            "scenario": r.scenario, "strategy": r.strategy, "seed": r.seed,
            "final_cost_ma100": ma_cost[i, -1], "final_param_error": history.param_error[i, -1],
            "final_td_ma100": ma_td[i, -1], "solver_failures": int(history.solver_failures[i]),
            "rejected_steps": int(history.rejected_steps[i]),
            "rollbacks": int(history.rollbacks[i]) if history.rollbacks is not None else 0,
            "initial_cost_ma100": ma_cost[i, min(99, ma_cost.shape[1] - 1)],
            "initial_param_error": history.param_error[i, 0],
            "max_abs_state": float(np.abs(history.states[i]).max()),
            "lost_at_step": int(lost[i]),
            "diverged": int(bool(div[i]) or nan_cost), "above_start": int(above[i]),
        })
    return rows


def csv_text(rows: List[dict]) -> str:
    lines = [",".join(CSV_COLUMNS)]
    for row in rows:
        vals = []
        for c in CSV_COLUMNS:
            v = row[c]
            vals.append(v if isinstance(v, str) else str(v) if isinstance(v, (int, np.integer)) else fmt(v))
        lines.append(",".join(str(v) for v in vals))
    return "\n".join(lines) + "\n"


def convergence_table(runs, history, times=(500, 1000, 2500, 5000)) -> str:
    """Markdown: medians over the runs not lost of the 100-step average cost at several times, the
    final parameter error and the early |TD| average, per scenario and strategy."""
    T = history.stage_cost.shape[1]
    times = [t for t in times if t <= T] or [T]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        ma_cost = moving_average(history.stage_cost)
        ma_td = moving_average(np.abs(history.td_abs))
    lost = lost_steps(history) >= 0
    head = ("| scenario | strategy | " + " | ".join(f"cost ma100 t={t}" for t in times)
            + f" | param error t={T} | \\|TD\\| ma100 t={times[0]} | lost |")
    out = ["Medians over the runs that were not lost:", "", head, "|---|---|" + "---|" * (len(times) + 3)]
    seen = list(dict.fromkeys((r.scenario, r.strategy) for r in runs))
    order = valid_strategies()
    for sc, st in sorted(seen, key=lambda k: (k[0] != "nominal", k[0], order.index(k[1]))):
        idx = [i for i, r in enumerate(runs) if r.scenario == sc and r.strategy == st]
        keep = [i for i in idx if not lost[i]]
        med = (lambda a: float(np.nanmedian(a)) if len(keep) else float("nan"))
        cells = [f"{med(ma_cost[keep, t - 1]):.3g}" for t in times]
        cells += [f"{med(history.param_error[keep, T - 1]):.3g}", f"{med(ma_td[keep, times[0] - 1]):.3g}"]
        out.append(f"| {sc} | {st} | " + " | ".join(cells) + f" | {len(idx) - len(keep)} |")
    return "\n".join(out) + "\n"


def markdown_summary(rows: List[dict], header: str) -> str:
    metrics = [("final_cost_ma100", "cost (ma100)"), ("final_param_error", "param error"),
               ("final_td_ma100", "\\|TD\\| (ma100)"), ("solver_failures", "solver failures"), ("rollbacks", "rollbacks")]
    out = [header, "", "A run is *lost* when its environment reports `terminated`: the plant's state can no longer be "
           "brought back (for the paper's plant |x_2| > 2: x_2 is the open-loop unstable mode, eigenvalue 1.1, "
           "and |u| <= 1); a lost run stops there. A run has *diverged* when its last 100 steps' mean cost is at "
           "least the case study's limit (the paper's: 10) or more than twice its first 100 steps'; *above start* "
           "counts the runs whose last 100 steps cost more than their first 100. Means, intervals and "
           "medians are over the runs not lost.", ""]
    scenarios = sorted({r["scenario"] for r in rows}, key=lambda s: (s != "nominal", s))
    for sc in scenarios:
        out += [f"### {sc} initial model", "",
                "| strategy | seeds | " + " | ".join(m[1] + " (mean ± 95% CI)" for m in metrics)
                + " | median cost | runs lost | diverged | above start |",
                "|---|---|" + "---|" * (len(metrics) + 4)]
        strategies = [s for s in valid_strategies() if any(r["strategy"] == s and r["scenario"] == sc for r in rows)]
        for st in strategies:
            sel = [r for r in rows if r["scenario"] == sc and r["strategy"] == st]
            kept = [r for r in sel if int(r["lost_at_step"]) < 0]
            cells = []
            for key, _ in metrics:
                m, h = mean_ci95([float(r[key]) for r in kept]) if kept else (float("nan"), float("nan"))
                cells.append(f"{m:.4g}" + ("" if not np.isfinite(h) else f" ± {h:.2g}"))
            med = float(np.median([float(r["final_cost_ma100"]) for r in kept])) if kept else float("nan")
            lost = len(sel) - len(kept)
            div = sum(int(r.get("diverged", 0)) for r in sel)
            above = sum(int(r.get("above_start", 0)) for r in sel)
            out.append(f"| {st} | {len(sel)} | " + " | ".join(cells) + f" | {med:.4g} | {lost} | {div} | {above} |")
        out.append("")
    return "\n".join(out) + "\n"


def run_hparams(config, runs, problem: str) -> List[dict]:
    """The hyperparameters of each run for TensorBoard's HPARAMS tab: the config, then the run's
    strategy, seed and scenario, and the case study's name."""
    base = {k: (v if isinstance(v, (int, float, str, bool)) else str(v)) for k, v in dataclasses.asdict(config).items()}
    return [dict(base, strategy=r.strategy, seed=r.seed, scenario=r.scenario, problem=problem) for r in runs]


def write_results(out, runs, history, case, config, scenarios, strategies, seeds, extra_header="",
                  hparams_experiment=True) -> List[dict]:
    """Every output of a finished study, each written atomically as soon as it is known: the summaries
    first (summary.csv, summary.md, robust.md, convergence.md, identification.md for a linear case, and
    claims.md for the paper's case), then
    history.npz, then the figures. Returns the
    summary rows. With ``hparams_experiment`` the run ``figures`` also holds the study's one hparams
    experiment (every run's hyperparameters and their domains; see RunLoggers.experiment). Raises
    OSError (with the path) when a file cannot be written."""
    rows = summary_rows(runs, history, case.divergence_cost)
    atomic_write_text(os.path.join(out, "summary.csv"), csv_text(rows))
    header = (f"# Study summary: {case.description}\n\n{len(runs)} runs ({', '.join(scenarios)} x "
              f"{', '.join(strategies)} x {seeds} seeds), {config.steps} steps each. {extra_header}")
    atomic_write_text(os.path.join(out, "summary.md"), markdown_summary(rows, header))
    atomic_write_text(os.path.join(out, "robust.md"), robust_table(rows, strategies))
    atomic_write_text(os.path.join(out, "convergence.md"), convergence_table(runs, history))
    if case.make_mpc is None:     # a linear case: each run's model beside its own data's least-squares fit
        atomic_write_text(os.path.join(out, "identification.md"), identification_markdown(
            [(r.scenario, r.strategy, r.seed) for r in runs], history, case, config.pem_memory))
    if case.name == "paper":      # the paper's section-4 claims, with 95% CIs over the seeds
        atomic_write_text(os.path.join(out, "claims.md"), claims_markdown(evaluate_claims(
            [(r.scenario, r.strategy, r.seed) for r in runs], history)))
    arrays = {k: v for k, v in vars(history).items() if v is not None}
    arrays["runs"] = np.array([f"{r.scenario},{r.strategy},{r.seed}" for r in runs])
    atomic_write(os.path.join(out, "history.npz"), lambda fh: np.savez_compressed(fh, **arrays))
    figs = paper_figures(os.path.join(out, "figures"), runs, history, case)
    figs["performance_profiles"] = profile_figure(os.path.join(out, "figures", "performance_profiles.png"), rows,
                                                  strategies, strategy_color, strategy_label)
    write_aggregate_runs(out, runs, history, config.log_every)
    fig_logger = RunLoggers([os.path.join(out, "figures")])
    try:
        for name, path in figs.items():
            fig_logger.image(f"figures/{name}", read_png(path), step=config.steps, description=FIGURE_DESCRIPTIONS[name])
        if hparams_experiment:
            fig_logger.experiment(run_hparams(config, runs, case.name))
    finally:
        fig_logger.close()
    return rows


def report_failure(name: str, out: str, exc: BaseException) -> None:
    """One line for a study that stopped (and where to resume it from), then exit."""
    ck = newest_complete_checkpoint(out) if out and os.path.isdir(out) else None
    where = f"; resume with --resume {ck}" if ck else ""
    if isinstance(exc, KeyboardInterrupt):
        fail(name, f"interrupted{where}")
    if isinstance(exc, OSError):
        fail(name, os_error_text(exc, out) + where)
    text = str(exc)
    if isinstance(exc, StudyError) and "Traceback (most recent call last)" in text:
        sys.stderr.write(text + "\n")        # a bug in a worker: its traceback is the report
        raise SystemExit(1)
    fail(name, text + where)
