"""Sensitivity of the study's conclusions to one or two hyperparameters.

    python -m experiments.sensitivity                                   # batch size x lambda_q grid
    python -m experiments.sensitivity --grid batch_size=1,5,20,50 --grid lambda_q=1,100 --steps 1000

Each setting of the grid runs the whole study (scenarios x strategies x seeds, one batched trainer
per setting). Writes into --out (default runs/sensitivity-<timestamp>/): sensitivity.csv (one row per
setting and run: the grid's columns, then the columns of compare's summary.csv), one TensorBoard
tree per setting under <out>/<setting>/, and figures/sensitivity_<scenario>.png (final cost and
parameter error against the setting, one line per strategy).
"""
from __future__ import annotations

if __name__ == "__main__":     # Ctrl-C during the imports below (seconds): one line, no traceback
    from experiments.study.interrupts import interrupts_quietly
    interrupts_quietly("experiments.sensitivity")

import argparse
import dataclasses
import itertools
import os
import sys
import warnings
from typing import Dict, List, Optional, Sequence

import numpy as np

from experiments.cases import RunSpec, get_case
from experiments.figures import save_figure, strategy_color, strategy_label, strategy_order
from experiments.study.checks import check_guard_box, check_study_plan, check_study_size, fill_guard_box, unused_options
from experiments.study.cli import (EXPECTED_ERRORS, MAX_INT, Parser, add_config_arguments, valid_strategies,
                                   config_from_args, default_workers, explicit_dests, fail, field_kind, int_value,
                                   parse_names, sigterm_as_interrupt)
from experiments.study.engines import add_engine_arguments, engine_from_args
from experiments.study.interrupts import interrupts_as_keyboard_interrupt
from experiments.study.outdir import atomic_write_text, check_out, out_or_default, prepare_out
from experiments.study.report import CSV_COLUMNS, report_failure, run_hparams
from experiments.study.runner import run_study
from experiments.study.stats import fmt
from torch_rlmpc.learning.logger import RunLoggers
from torch_rlmpc.learning.combine import BUILTIN_STRATEGIES
from torch_rlmpc.learning.trainer import TrainerConfig

PROG = "python -m experiments.sensitivity"
NAME = "experiments.sensitivity"
NOT_IN_GRID = ("steps", "seed", "guard_low", "guard_high")


def parse_grid(items: Sequence[str]) -> Dict[str, List]:
    """``NAME=V1,V2,...`` items -> {field: [values]}, each value parsed as its TrainerConfig field
    (booleans as true/false, integers also as 1e3); a name given twice or a value listed twice is refused."""
    kinds = {f.name: field_kind(f) for f in dataclasses.fields(TrainerConfig)}
    valid = [k for k in kinds if k not in NOT_IN_GRID and kinds[k] is not None]
    grid = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--grid takes NAME=V1,V2,..., got {item!r}")
        name, values = item.split("=", 1)
        name = name.strip().replace("-", "_")
        if name not in valid:
            raise ValueError(f"unknown hyperparameter {name!r} in --grid; valid names: {','.join(valid)}")
        if name in grid:
            raise ValueError(f"--grid names {name} twice; give all its values in one NAME=V1,V2,...")
        texts = [v.strip() for v in values.split(",")]
        if not any(texts):
            raise ValueError(f"--grid {name} lists no values")
        if not all(texts):
            raise ValueError(f"--grid {name} has an empty value in {values!r}")
        vals = []
        for v in texts:
            try:
                vals.append(kinds[name](v))
            except (ValueError, argparse.ArgumentTypeError) as exc:
                raise ValueError(f"--grid {name}: {exc}") from None
        twice = [v for k, v in enumerate(vals) if v in vals[:k]]
        if twice:
            raise ValueError(f"--grid {name} lists {twice[0]!r} twice (in {values!r}); each setting runs once")
        grid[name] = vals
    if len(grid) > 2:
        raise ValueError(f"--grid takes one or two hyperparameters, got {len(grid)}")
    return grid


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog=PROG, description=__doc__.split("\n")[0])
    p.add_argument("--grid", action="append", default=None,
                   help="NAME=V1,V2,... (repeat once for a 2-D grid); default batch_size=1,5,20,50 and lambda_q=1,100")
    p.add_argument("--seeds", type=int_value, default=1, help="seeds per scenario, strategy and setting")
    p.add_argument("--strategies", default=",".join(BUILTIN_STRATEGIES),
                   help=f"comma-separated strategies, of: {','.join(valid_strategies())}")
    p.add_argument("--scenarios", default=None,
                   help="comma-separated scenarios, of the paper case study's (nominal,poor); default: all of them")
    p.add_argument("--out", default=None, help="output folder (default: runs/sensitivity-<timestamp>)")
    p.add_argument("--overwrite", action="store_true",
                   help="write into an existing sensitivity folder: its old files are deleted first")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--workers", type=int_value, default=default_workers(),
                   help="processes that share the runs of each setting (default: the usable cores)")
    add_engine_arguments(p)
    add_config_arguments(p, TrainerConfig(steps=1000))
    return p


def figure(path: str, rows: List[dict], names: List[str], scenario: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    settings = list(dict.fromkeys(r["setting"] for r in rows))
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), dpi=110)
    positive = {0: False, 1: False}
    for strategy in strategy_order(r["strategy"] for r in rows):
        sel = [r for r in rows if r["strategy"] == strategy and r["scenario"] == scenario]
        if not sel:
            continue
        for j, (ax, key) in enumerate(zip(axes, ("final_cost_ma100", "final_param_error"))):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)   # a setting whose runs were all lost
                ys = [np.nanmean([float(r[key]) for r in sel if r["setting"] == s]) for s in settings]
            positive[j] |= any(np.isfinite(y) and y > 0 for y in ys)
            ax.plot(range(len(settings)), ys, marker="o", color=strategy_color(strategy), label=strategy_label(strategy))
    for j, (ax, label) in enumerate(zip(axes, ("final 100-step average stage cost", "final parameter error"))):
        ax.set_xticks(range(len(settings)))
        ax.set_xticklabels(settings, rotation=30, ha="right", fontsize=8)
        ax.set_ylabel(label)
        if positive[j]:
            ax.set_yscale("log")
        ax.grid(True, alpha=0.3, which="both")
    if axes[0].get_legend_handles_labels()[0]:
        axes[0].legend(fontsize=7)
    fig.suptitle(f"sensitivity to {', '.join(names)} ({scenario} initial model)")
    fig.tight_layout()
    save_figure(fig, path)


def csv_lines(names: List[str], rows: List[dict]) -> str:
    header = names + CSV_COLUMNS
    lines = [",".join(header)]
    for r in rows:
        lines.append(",".join(str(r[c]) if isinstance(r[c], (str, int, np.integer)) else fmt(float(r[c]))
                              for c in header))
    return "\n".join(lines) + "\n"


def main(argv: Optional[Sequence[str]] = None) -> int:
    interrupts_as_keyboard_interrupt()      # Ctrl-C from here on: KeyboardInterrupt, reported in one line
    sigterm_as_interrupt()
    parser = build_parser()
    args = parser.parse_args(argv)
    given = explicit_dests(parser, argv)
    try:
        grid = parse_grid(args.grid or ["batch_size=1,5,20,50", "lambda_q=1,100"])
        strategies = parse_names(args.strategies, valid_strategies(), "strategies")
        case = get_case("paper")
        scenarios = parse_names(",".join(case.scenarios) if args.scenarios is None else args.scenarios,
                                list(case.scenarios), "scenarios")
        if args.seeds < 1 or args.seeds > MAX_INT:
            raise ValueError(f"--seeds must be a positive integer, got {args.seeds}")
        if args.workers < 1 or args.workers > MAX_INT:
            raise ValueError(f"--workers must be a positive integer, got {args.workers}")
        engine = engine_from_args(args)
        check_guard_box(args.guard_low, args.guard_high, case.problem.nx)
        fill_guard_box(args, getattr(case.make_env(case.x0).unwrapped, "safety_box", None))
        base = config_from_args(args, case=case)
        names = list(grid)
        settings = [dict(zip(names, combo)) for combo in itertools.product(*grid.values())]
        runs = len(scenarios) * len(strategies) * args.seeds
        check_study_size(base, runs, min(args.workers, runs), case.problem.nx, case.problem.nu,
                         case.problem.rows(False).m)
        configs = [_setting_config(base, st, given, strategies, scenarios, runs, args.workers, case)
                   for st in settings]
    except (ValueError, TypeError) as exc:
        fail(NAME, str(exc))
    out = out_or_default(NAME, args.out, "sensitivity")
    check_out(NAME, out, args.overwrite, "sensitivity")
    all_rows = []
    try:
        with engine:   # one connection (or local Ray instance) for every setting, before any file
            prepare_out(NAME, out, args.overwrite, "sensitivity", argv)
            _run_settings(engine, args, out, names, settings, configs, scenarios, strategies, all_rows)
    except EXPECTED_ERRORS as exc:
        report_failure(NAME, out, exc)
    sys.stderr.write(f"wrote {out} ({len(all_rows)} rows)\n")
    return 0


def _setting_config(base, setting: dict, given: set, strategies, scenarios, runs: int, workers: int, case):
    """The config of one grid setting, checked as compare checks its study (its values, its size, an
    option it would not use, what the library checks only once it runs); the ValueError names the
    setting unless the option at fault is a flag outside the grid."""
    label = ",".join(f"{k}={v}" for k, v in setting.items())
    try:
        cfg = dataclasses.replace(base, **setting)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"--grid setting {label}: {exc}") from None
    found = unused_options(given | set(setting), cfg, strategies)
    if found:
        dest, reason = found[0]
        raise ValueError((f"--grid setting {label}: " if dest in setting else "") + reason)
    try:
        check_study_size(cfg, runs, min(workers, runs), case.problem.nx, case.problem.nu, case.problem.rows(False).m)
        check_study_plan(case, cfg, strategies, scenarios, case.x0)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"--grid setting {label}: {exc}") from None
    return cfg


def _run_settings(engine, args, out, names, settings, configs, scenarios, strategies, all_rows) -> None:
    """Run the study of every setting (appending its rows to ``all_rows``), then the figures and the
    one TensorBoard hparams experiment of all settings' runs (in the run <out>/figures)."""
    hparams = []
    for setting, cfg in zip(settings, configs):
        label = ",".join(f"{k}={v}" for k, v in setting.items())
        sys.stderr.write(f"setting {label}\n")
        rows, _, _ = run_study(cfg, strategies, scenarios, args.seeds, os.path.join(out, label.replace(",", "_")),
                               progress=not args.no_progress, workers=args.workers, engine=engine,
                               hparams_experiment=False)
        hparams += run_hparams(cfg, [RunSpec(r["scenario"], r["strategy"], r["seed"]) for r in rows], "paper")
        for r in rows:
            all_rows.append(dict(r, setting=label, **setting))
        # the table so far, as soon as each setting is done (a stopped sweep keeps what it ran)
        atomic_write_text(os.path.join(out, "sensitivity.csv"), csv_lines(names, all_rows))
    os.makedirs(os.path.join(out, "figures"), exist_ok=True)
    for sc in scenarios:
        figure(os.path.join(out, "figures", f"sensitivity_{sc}.png"), all_rows, names, sc)
    logger = RunLoggers([os.path.join(out, "figures")])
    try:
        logger.experiment(hparams)
    finally:
        logger.close()

if __name__ == "__main__":
    raise SystemExit(main())
