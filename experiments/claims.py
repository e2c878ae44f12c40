"""The paper's section-4 claims, read off a study with 95% confidence intervals.

    python -m experiments.claims runs/compare-<timestamp>        # writes <study>/claims.md, prints it

Every claim is a comparison of one metric between two groups of runs that share seeds (a strategy
against the RL baseline, or a run's end against its start). Runs with the same seed see the same
disturbance sequence, so the comparison is paired: the statistic is the mean over seeds of the
per-seed difference, with a Student-t 95% interval. A claim that the difference is negative (e.g.
"ends cheaper than the baseline") *holds* when the whole interval is below 0, *does not hold* when the
whole interval is above 0, and is *inconclusive* otherwise. Each claim is judged on all seeds and on
each half of them (the lower and the upper half of the seed numbers), to show whether a verdict is
stable. Lost runs are left out of both groups of their seed.
"""
from __future__ import annotations

import os
import sys
import warnings
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from experiments.study.cli import HelpFormatter, Parser, fail
from experiments.study.outdir import write_table
from experiments.study.stats import mean_ci95
from torch_rlmpc.learning.history import History, moving_average

PROG = "python -m experiments.claims"
T_EARLY = 500
"""The step at which "initial convergence" is read (the 100-step means ending there)."""
SYSID = ("sum", "hierarchical", "parallel", "orthogonal", "nullspace", "svd")
LABELS = {"rl": "baseline", "sum": "weighted sum", "hierarchical": "hierarchical", "parallel": "parallel",
          "orthogonal": "orthogonal", "nullspace": "nullspace", "svd": "singular value"}


@dataclass(frozen=True)
class Claim:
    """One comparison: ``metric`` of (scenario, strategy) minus that of (scenario, ``against``) (or its
    own start when ``against`` is None), claimed to be negative (``sign = -1``), positive (``+1``),
    or not significantly negative (``sign = 0``: the claim is that there is no clear improvement)."""

    paper: str
    scenario: str
    strategy: str
    metric: str
    against: Optional[str]
    sign: int


def paper_claims() -> List[Claim]:
    """The claims of the paper's section 4, one comparison each."""
    out = [Claim("the baseline learns (its cost falls)", "nominal", "rl", "cost", None, -1)]
    for st in ("hierarchical", "parallel", "svd", "nullspace"):
        out.append(Claim("nominal: ends slightly better than the baseline", "nominal", st, "cost", "rl", -1))
    for st in ("orthogonal", "sum"):
        out.append(Claim("nominal: ends worse than the baseline", "nominal", st, "cost", "rl", +1))
    for st in ("orthogonal", "sum", "parallel"):
        out.append(Claim("nominal: a better model fit than the baseline (at the expense of cost)", "nominal", st,
                         "param_error", "rl", -1))
    for st in SYSID:
        out.append(Claim(f"nominal: faster initial convergence of |TD| (t = {T_EARLY}; 'most methods')", "nominal", st,
                         "td_early", "rl", -1))
    for st in SYSID:
        out.append(Claim(f"poor: better initial convergence of the cost (t = {T_EARLY})", "poor", st, "cost_early",
                         "rl", -1))
    for st in ("parallel", "svd", "nullspace"):
        out.append(Claim("poor: also better final cost than the baseline", "poor", st, "cost", "rl", -1))
    for st in ("sum", "parallel", "orthogonal", "svd"):
        out.append(Claim("poor: a significantly lower parameter error than the baseline", "poor", st, "param_error",
                         "rl", -1))
    for st in ("hierarchical", "nullspace"):
        out.append(Claim("poor: no significant improvement of the parameter error (the exceptions)", "poor", st,
                         "param_error", "rl", 0))
    return out


def run_metrics(runs: Sequence[Tuple[str, str, int]], history) -> Dict[str, np.ndarray]:
    """Per run ``(R,)``: final 100-step mean cost, final parameter error, and the 100-step means of the
    cost and of |TD| ending at step ``T_EARLY``; with the starts (``*_start``) and NaN for lost runs."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        ma_cost = moving_average(history.stage_cost)
        ma_td = moving_average(np.abs(history.td_abs))
    T = ma_cost.shape[1]
    early = min(T_EARLY, T) - 1
    lost = np.asarray(history.terminated_at) >= 0
    m = {"cost": ma_cost[:, -1], "param_error": history.param_error[:, -1], "cost_early": ma_cost[:, early],
         "td_early": ma_td[:, early], "cost_start": ma_cost[:, min(99, T - 1)],
         "param_error_start": history.param_error[:, 0]}
    return {k: np.where(lost, np.nan, v) for k, v in m.items()}


def _differences(claim: Claim, runs, metrics, seeds) -> np.ndarray:
    index = {(sc, st, sd): i for i, (sc, st, sd) in enumerate(runs)}
    out = []
    for sd in seeds:
        a = index.get((claim.scenario, claim.strategy, sd))
        if a is None:
            continue
        x = metrics[claim.metric][a]
        if claim.against is None:
            y = metrics[claim.metric + "_start"][a]
        else:
            b = index.get((claim.scenario, claim.against, sd))
            if b is None:
                continue
            y = metrics[claim.metric][b]
        if np.isfinite(x) and np.isfinite(y):
            out.append(x - y)
    return np.asarray(out)


def verdict(claim: Claim, mean: float, half: float) -> str:
    """holds / does not hold / inconclusive for a difference with its 95% interval ``mean +- half``."""
    if not (np.isfinite(mean) and np.isfinite(half)):
        return "inconclusive"
    lo, hi = mean - half, mean + half
    if claim.sign == 0:
        return "does not hold" if hi < 0 else "holds"
    below, above = hi < 0, lo > 0
    if claim.sign < 0:
        return "holds" if below else "does not hold" if above else "inconclusive"
    return "holds" if above else "does not hold" if below else "inconclusive"


def evaluate(runs: Sequence[Tuple[str, str, int]], history, claims: Optional[List[Claim]] = None) -> List[dict]:
    """Each claim's paired difference (mean, 95% half-width, seeds) and verdict, on all seeds and on
    the two halves of the seeds. Claims whose runs are not in the study are left out."""
    claims = paper_claims() if claims is None else claims
    metrics = run_metrics(runs, history)
    seeds = sorted({sd for _, _, sd in runs})
    halves = (seeds[: len(seeds) // 2], seeds[len(seeds) // 2:])
    rows = []
    for c in claims:
        d = _differences(c, runs, metrics, seeds)
        if d.size == 0:
            continue
        mean, half = mean_ci95(d)
        row = {"claim": c, "mean": mean, "half": half, "n": int(d.size), "verdict": verdict(c, mean, half),
               "halves": []}
        for h in halves:
            dh = _differences(c, runs, metrics, h)
            mh, hh = mean_ci95(dh) if dh.size else (float("nan"), float("nan"))
            row["halves"].append((h[0] if h else None, h[-1] if h else None, verdict(c, mh, hh)))
        rows.append(row)
    return rows


METRIC_TEXT = {"cost": "final cost (ma100)", "param_error": "final parameter error",
               "cost_early": f"cost ma100 at t = {T_EARLY}", "td_early": f"|TD| ma100 at t = {T_EARLY}"}


def markdown(rows: List[dict]) -> str:
    """The claims table (one line per comparison)."""
    if not rows:
        return "No claim of the paper can be read off this study (it lacks the baseline or the paper's scenarios).\n"
    h = rows[0]["halves"]
    names = [f"seeds {a}-{b}" if a is not None else "no seeds (one seed: no halves)" for a, b, _ in h]
    out = ["| paper's claim | strategy | metric | difference (mean ± 95% CI) | seeds | verdict | "
           + " | ".join(names) + " |", "|---|---|---|---|---|---|" + "---|" * len(names)]
    for r in rows:
        c = r["claim"]
        vs = "its start" if c.against is None else LABELS[c.against]
        ci = f"{r['mean']:+.3g}" + ("" if not np.isfinite(r["half"]) else f" ± {r['half']:.2g}")
        cells = [c.paper, LABELS[c.strategy], f"{METRIC_TEXT[c.metric]} vs {vs}", ci, str(r["n"]),
                 f"**{r['verdict']}**"] + [v for _, _, v in r["halves"]]
        out.append("| " + " | ".join(x.replace("|", "\\|") for x in cells) + " |")
    stable = sum(all(v == r["verdict"] for _, _, v in r["halves"]) for r in rows)
    out += ["", f"{stable} of {len(rows)} verdicts are the same on both halves of the seeds as on all of them."]
    return "\n".join(out) + "\n"


def read_study(folder: str):
    """The runs ``[(scenario, strategy, seed)]`` and History of a finished study's ``history.npz``."""
    path = os.path.join(folder, "history.npz")
    if not os.path.isfile(path):
        raise ValueError(f"{folder!r} is not a finished study: it has no history.npz")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as exc:  # a damaged archive raises zipfile, OS or value errors
        raise ValueError(f"{path!r} is not a readable study history ({type(exc).__name__}: {exc})") from None
    import dataclasses
    fields = [f.name for f in dataclasses.fields(History)]
    required = [f.name for f in dataclasses.fields(History) if f.default is dataclasses.MISSING]
    missing = [k for k in required + ["runs"] if k not in data]     # an older study lacks the optional ones
    if missing:
        raise ValueError(f"{path!r} lacks the arrays {missing}: not a history written by experiments.compare")
    runs = []
    for text in data["runs"]:
        sc, st, sd = str(text).split(",")
        runs.append((sc, st, int(sd)))
    return runs, History(**{k: data[k] for k in fields if k in data})


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = Parser(prog=PROG, description=__doc__.splitlines()[0], formatter_class=HelpFormatter)
    parser.add_argument("study", help="a finished study folder of experiments.compare (with history.npz)")
    parser.add_argument("--out", default=None, help="where to write the table (default: <study>/claims.md)")
    args = parser.parse_args(argv)
    try:
        runs, history = read_study(args.study)
    except ValueError as exc:
        fail(PROG, str(exc))
    text = markdown(evaluate(runs, history))
    return write_table(PROG, args.out or os.path.join(args.study, "claims.md"), text)


if __name__ == "__main__":
    sys.exit(main())
