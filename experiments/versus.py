"""Two studies side by side: per scenario and strategy, the runs lost and failing, the final cost and
the parameter error (mean ± 95% CI over the runs not lost) and the IQM of the final cost.

    python -m experiments.versus BEFORE AFTER [--labels "paper as printed" "safeguarded"]

BEFORE and AFTER are study folders (their summary.csv) or summary.csv files; prints a Markdown table.
"""
from __future__ import annotations

import csv
import os
import sys
from typing import List, Optional, Sequence

from experiments.study.cli import Parser, fail
from experiments.study.robust import failing, final_costs, iqm
from experiments.study.stats import mean_ci95

PROG = "python -m experiments.versus"


def read_rows(path: str) -> List[dict]:
    """The rows of a study's summary.csv (``path``: the study folder or the file)."""
    f = os.path.join(path, "summary.csv") if os.path.isdir(path) else path
    with open(f, newline="") as fh:
        return list(csv.DictReader(fh))


def _cell(rows: Sequence[dict], key: str) -> str:
    kept = [float(r[key]) for r in rows if int(r["lost_at_step"]) < 0]
    m, h = mean_ci95(kept) if kept else (float("nan"), float("nan"))
    return f"{m:.3g}" + (f" ± {h:.2g}" if h == h else "")


def table(before: Sequence[dict], after: Sequence[dict], labels: Sequence[str] = ("before", "after")) -> str:
    """Markdown: one row per scenario, strategy and study."""
    order = list(dict.fromkeys((r["scenario"], r["strategy"]) for r in list(before) + list(after)))
    order.sort(key=lambda k: (k[0] != "nominal", k[0]))
    out = ["| scenario | strategy | study | runs | lost | failing | final cost (mean ± 95% CI) | IQM final cost | "
           "param error (mean ± 95% CI) |", "|---|---|---|---|---|---|---|---|---|"]
    for sc, st in order:
        for label, rows in zip(labels, (before, after)):
            sel = [r for r in rows if r["scenario"] == sc and r["strategy"] == st]
            if not sel:
                continue
            lost = sum(int(r["lost_at_step"]) >= 0 for r in sel)
            out.append(f"| {sc} | {st} | {label} | {len(sel)} | {lost} | {failing(sel)} | "
                       f"{_cell(sel, 'final_cost_ma100')} | {float(iqm(final_costs(sel))):.3g} | "
                       f"{_cell(sel, 'final_param_error')} |")
    totals = [f"{label}: {sum(int(r['lost_at_step']) >= 0 for r in rows)} lost and {failing(rows)} failing of "
              f"{len(rows)}" for label, rows in zip(labels, (before, after))]
    return "\n".join(out) + "\n\n" + "; ".join(totals) + " (failing: lost or diverged).\n"


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = Parser(prog=PROG, description=__doc__.split("\n")[0])
    p.add_argument("before")
    p.add_argument("after")
    p.add_argument("--labels", nargs=2, default=["before", "after"], metavar=("BEFORE", "AFTER"))
    args = p.parse_args(argv)
    try:
        before, after = read_rows(args.before), read_rows(args.after)
    except (OSError, KeyError, ValueError) as exc:
        fail(PROG, f"cannot read a study's summary.csv: {exc}")
    sys.stdout.write(table(before, after, args.labels))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
