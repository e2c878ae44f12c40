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

import argparse
import dataclasses
import itertools
import os
import sys
import time
from typing import Dict, List, Optional, Sequence

import numpy as np

from experiments.common import (VALID_SCENARIOS, VALID_STRATEGIES, add_config_arguments, atomic_write_text,
                                config_from_args, fail, fmt, parse_names)
from experiments.compare import CSV_COLUMNS, run_study

PROG = "python -m experiments.sensitivity"


def parse_grid(items: Sequence[str]) -> Dict[str, List]:
    from torch_rlmpc.trainer import TrainerConfig
    kinds = {f.name: type(f.default) for f in dataclasses.fields(TrainerConfig)}
    grid = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--grid takes NAME=V1,V2,..., got {item!r}")
        name, values = item.split("=", 1)
        name = name.strip().replace("-", "_")
        if name not in kinds or name in ("steps", "seed", "guard_low", "guard_high"):
            valid = [k for k in kinds if k not in ("steps", "seed", "guard_low", "guard_high")]
            raise ValueError(f"unknown hyperparameter {name!r} in --grid; valid names: {','.join(valid)}")
        try:
            vals = [kinds[name](v) for v in values.split(",") if v.strip()]
        except ValueError:
            raise ValueError(f"--grid {name}: values must be of type {kinds[name].__name__}, got {values!r}") from None
        if not vals:
            raise ValueError(f"--grid {name} lists no values")
        grid[name] = vals
    if len(grid) > 2:
        raise ValueError(f"--grid takes one or two hyperparameters, got {len(grid)}")
    return grid


def build_parser() -> argparse.ArgumentParser:
    from torch_rlmpc.trainer import TrainerConfig
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--grid", action="append", default=None,
                   help="NAME=V1,V2,... (repeat once for a 2-D grid); default batch_size=1,5,20,50 and lambda_q=1,100")
    p.add_argument("--seeds", type=int, default=1, help="seeds per scenario, strategy and setting")
    p.add_argument("--strategies", default=",".join(VALID_STRATEGIES), help="comma-separated strategies")
    p.add_argument("--scenarios", default=",".join(VALID_SCENARIOS), help="comma-separated scenarios")
    p.add_argument("--out", default=None, help="output folder (default: runs/sensitivity-<timestamp>)")
    p.add_argument("--overwrite", action="store_true", help="allow writing into an existing non-empty --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    from experiments.compare import default_workers
    p.add_argument("--workers", type=int, default=default_workers(),
                   help="processes that share the runs of each setting (default: the usable cores)")
    add_config_arguments(p, TrainerConfig(steps=1000))
    return p


def figure(path: str, rows: List[dict], names: List[str], scenario: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from experiments.figures import COLORS, LABELS
    settings = list(dict.fromkeys(r["setting"] for r in rows))
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), dpi=110)
    for strategy in COLORS:
        sel = [r for r in rows if r["strategy"] == strategy and r["scenario"] == scenario]
        if not sel:
            continue
        for ax, key in zip(axes, ("final_cost_ma100", "final_param_error")):
            ys = [np.nanmean([float(r[key]) for r in sel if r["setting"] == s]) for s in settings]
            ax.plot(range(len(settings)), ys, marker="o", color=COLORS[strategy], label=LABELS[strategy])
    for ax, label in zip(axes, ("final 100-step average stage cost", "final parameter error")):
        ax.set_xticks(range(len(settings)))
        ax.set_xticklabels(settings, rotation=30, ha="right", fontsize=8)
        ax.set_ylabel(label)
        ax.set_yscale("log")
        ax.grid(True, alpha=0.3, which="both")
    axes[0].legend(fontsize=7)
    fig.suptitle(f"sensitivity to {', '.join(names)} ({scenario} initial model)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        grid = parse_grid(args.grid or ["batch_size=1,5,20,50", "lambda_q=1,100"])
        strategies = parse_names(args.strategies, VALID_STRATEGIES, "strategies")
        scenarios = parse_names(args.scenarios, VALID_SCENARIOS, "scenarios")
        if args.seeds < 1:
            raise ValueError(f"--seeds must be a positive integer, got {args.seeds}")
        base = config_from_args(args)
        names = list(grid)
        settings = [dict(zip(names, combo)) for combo in itertools.product(*grid.values())]
        configs = [dataclasses.replace(base, **s) for s in settings]
    except ValueError as exc:
        fail("sensitivity", str(exc))
    out = args.out or os.path.join("runs", "sensitivity-" + time.strftime("%Y%m%d-%H%M%S"))
    if os.path.isdir(out) and os.listdir(out) and not args.overwrite:
        fail("sensitivity", f"--out {out!r} exists and is not empty; pass --overwrite or choose another folder")
    all_rows = []
    for setting, cfg in zip(settings, configs):
        label = ",".join(f"{k}={v}" for k, v in setting.items())
        sys.stderr.write(f"setting {label}\n")
        rows, _, _ = run_study(cfg, strategies, scenarios, args.seeds, os.path.join(out, label.replace(",", "_")),
                               progress=not args.no_progress, workers=args.workers)
        for r in rows:
            all_rows.append(dict(r, setting=label, **setting))
    header = names + CSV_COLUMNS
    lines = [",".join(header)]
    for r in all_rows:
        lines.append(",".join(str(r[c]) if isinstance(r[c], (str, int, np.integer)) else fmt(float(r[c]))
                              for c in header))
    atomic_write_text(os.path.join(out, "sensitivity.csv"), "\n".join(lines) + "\n")
    os.makedirs(os.path.join(out, "figures"), exist_ok=True)
    for sc in scenarios:
        figure(os.path.join(out, "figures", f"sensitivity_{sc}.png"), all_rows, names, sc)
    sys.stderr.write(f"wrote {out} ({len(all_rows)} rows)\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
