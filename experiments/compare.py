"""The paper's study: scenarios x strategies x seeds as one batched set of learning runs.

    python -m experiments.compare                 # the paper's study on its defaults (see README)
    python -m experiments.compare --problem pointmass   # the point-mass case study
    python -m experiments.compare --steps 300 --seeds 1 --strategies rl,nullspace --out runs/try

Writes into --out (default runs/compare-<timestamp>/): TensorBoard runs at
<out>/<scenario>/<strategy>/seed<k>/, the figures under <out>/figures/ (also as TensorBoard images
in the run <out>/figures/), summary.csv (one row per run) and summary.md (mean and 95% CI over seeds).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from typing import List, Optional, Sequence

import numpy as np

from experiments.figures import lost_steps
from experiments.common import (VALID_SCENARIOS, VALID_STRATEGIES, add_config_arguments, atomic_write_text,
                                config_from_args, fail, fmt, mean_ci95, parse_names)

DEFAULT_STEPS = 5000
DEFAULT_SEEDS = 10
CSV_COLUMNS = ["scenario", "strategy", "seed", "final_cost_ma100", "final_param_error", "final_td_ma100",
               "solver_failures", "rejected_steps", "rollbacks", "initial_cost_ma100", "initial_param_error", "max_abs_state", "lost_at_step"]


def default_workers() -> int:
    """The number of cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


def build_parser(prog: str = "python -m experiments.compare") -> argparse.ArgumentParser:
    from torch_rlmpc.trainer import TrainerConfig
    defaults = TrainerConfig(steps=DEFAULT_STEPS)
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--seeds", type=int, default=DEFAULT_SEEDS, help="number of seeds per scenario and strategy")
    p.add_argument("--strategies", default=",".join(VALID_STRATEGIES),
                   help=f"comma-separated strategies, of: {','.join(VALID_STRATEGIES)}")
    p.add_argument("--scenarios", default=",".join(VALID_SCENARIOS),
                   help=f"comma-separated initial-model scenarios, of: {','.join(VALID_SCENARIOS)}")
    from experiments.cases import CASES
    p.add_argument("--problem", default="paper", help=f"the case study, of: {','.join(CASES)}")
    p.add_argument("--x0", type=float, nargs="+", default=None, metavar="V",
                   help="start state of every run (default: the case study's)")
    p.add_argument("--out", default=None, help="output folder (default: runs/compare-<timestamp>)")
    p.add_argument("--overwrite", action="store_true", help="allow writing into an existing non-empty --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--workers", type=int, default=default_workers(),
                   help="processes that share the runs (one shard of runs each); the default is the number "
                        "of usable cores")
    p.add_argument("--checkpoint-every", type=int, default=0,
                   help="write <out>/checkpoints/step<k>/trainer[-<shard>].pt every K steps (0: never)")
    p.add_argument("--resume", default=None,
                   help="continue a study from a checkpoint (its runs and hyperparameters) up to --steps, into --out")
    add_config_arguments(p, defaults)
    return p


def load_study_checkpoint(path: str) -> list:
    """The checkpoints of a study step: ``trainer.pt``, or one ``trainer-<i>.pt`` per shard; each holds
    the trainer's state and the study's ``"study"`` entry (case, runs, x0)."""
    import glob
    from torch_rlmpc.trainer import load_checkpoint
    if os.path.isdir(path):
        shards = sorted(glob.glob(os.path.join(path, "trainer-*.pt")),
                        key=lambda f: int(os.path.basename(f)[len("trainer-"):-3]))
        if shards:
            ckpts = [load_checkpoint(f) for f in shards]
            if len({int(c["t"]) for c in ckpts}) != 1:
                raise ValueError(f"the shard checkpoints in {path!r} are from different steps")
            return _check_study(ckpts, path)
    return _check_study([load_checkpoint(path)], path)


def _check_study(ckpts: list, path: str) -> list:
    for ck in ckpts:
        st = ck.get("study")
        if not isinstance(st, dict) or not {"case", "runs", "x0"} <= set(st):
            raise ValueError(f"the checkpoint in {path!r} was not written by the study (no 'study' entry)")
    return ckpts


def parse(argv: Optional[Sequence[str]], prog: str = "python -m experiments.compare"):
    """Parse and validate; on a bad argument print one line and exit 2."""
    parser = build_parser(prog)
    args = parser.parse_args(argv)
    try:
        strategies = parse_names(args.strategies, VALID_STRATEGIES, "strategies")
        scenarios = parse_names(args.scenarios, VALID_SCENARIOS, "scenarios")
        if args.seeds < 1:
            raise ValueError(f"--seeds must be a positive integer, got {args.seeds}")
        if args.checkpoint_every < 0:
            raise ValueError(f"--checkpoint-every must be >= 0, got {args.checkpoint_every}")
        config = config_from_args(args)
        args.checkpoint = None
        from experiments.cases import get_case
        case = get_case(args.problem)
        if args.x0 is not None and (len(args.x0) != case.problem.nx or not all(np.isfinite(args.x0))):
            raise ValueError(f"--x0 must be {case.problem.nx} finite numbers for --problem {args.problem}, got {args.x0}")
        args.x0 = tuple(args.x0) if args.x0 is not None else case.x0
        if args.workers < 1:
            raise ValueError(f"--workers must be a positive integer, got {args.workers}")
        if args.resume:
            from torch_rlmpc.trainer import TrainerConfig
            ckpts = load_study_checkpoint(args.resume)
            ckpt = ckpts[0]
            args.problem, args.x0 = ckpt["study"]["case"], tuple(ckpt["study"]["x0"])
            saved = dict(ckpt["config"], steps=args.steps)
            for k, v in saved.items():
                if isinstance(v, list):
                    saved[k] = tuple(v)
            config = TrainerConfig(**saved)
            if ckpt["t"] > config.steps:
                raise ValueError(f"--steps {config.steps} is before the checkpoint's step {ckpt['t']}")
            args.checkpoint = ckpts
    except ValueError as exc:
        fail(prog.split()[-1], str(exc))
    out = args.out or os.path.join("runs", "compare-" + time.strftime("%Y%m%d-%H%M%S"))
    if os.path.isdir(out) and os.listdir(out) and not args.overwrite:
        fail(prog.split()[-1], f"--out {out!r} exists and is not empty; pass --overwrite or choose another folder")
    if os.path.exists(out) and not os.path.isdir(out):
        fail(prog.split()[-1], f"--out {out!r} exists and is not a folder")
    return args, config, strategies, scenarios, out


def summary_rows(runs, history) -> List[dict]:
    from torch_rlmpc.history import moving_average
    ma_cost = moving_average(history.stage_cost)
    ma_td = moving_average(np.abs(history.td_abs))
    rows = []
    for i, r in enumerate(runs):
        rows.append({
            "scenario": r.scenario, "strategy": r.strategy, "seed": r.seed,
            "final_cost_ma100": ma_cost[i, -1], "final_param_error": history.param_error[i, -1],
            "final_td_ma100": ma_td[i, -1], "solver_failures": int(history.solver_failures[i]),
            "rejected_steps": int(history.rejected_steps[i]),
            "rollbacks": int(history.rollbacks[i]) if history.rollbacks is not None else 0,
            "initial_cost_ma100": ma_cost[i, min(99, ma_cost.shape[1] - 1)],
            "initial_param_error": history.param_error[i, 0],
            "max_abs_state": float(np.abs(history.states[i]).max()),
            "lost_at_step": int(lost_steps(history)[i]),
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
    import warnings
    from torch_rlmpc.history import moving_average
    T = history.stage_cost.shape[1]
    times = [t for t in times if t <= T] or [T]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        ma_cost = moving_average(history.stage_cost)
        ma_td = moving_average(np.abs(history.td_abs))
    lost = lost_steps(history) >= 0
    head = ("| scenario | strategy | " + " | ".join(f"cost ma100 t={t}" for t in times)
            + f" | param error t={T} | |TD| ma100 t={times[0]} | lost |")
    out = ["Medians over the runs that were not lost:", "", head, "|---|---|" + "---|" * (len(times) + 3)]
    seen = list(dict.fromkeys((r.scenario, r.strategy) for r in runs))
    for sc, st in sorted(seen, key=lambda k: (k[0] != "nominal", k[0], VALID_STRATEGIES.index(k[1]))):
        idx = [i for i, r in enumerate(runs) if r.scenario == sc and r.strategy == st]
        keep = [i for i in idx if not lost[i]]
        med = (lambda a: float(np.nanmedian(a)) if len(keep) else float("nan"))
        cells = [f"{med(ma_cost[keep, t - 1]):.3g}" for t in times]
        cells += [f"{med(history.param_error[keep, T - 1]):.3g}", f"{med(ma_td[keep, times[0] - 1]):.3g}"]
        out.append(f"| {sc} | {st} | " + " | ".join(cells) + f" | {len(idx) - len(keep)} |")
    return "\n".join(out) + "\n"


def markdown_summary(rows: List[dict], header: str) -> str:
    metrics = [("final_cost_ma100", "cost (ma100)"), ("final_param_error", "param error"),
               ("final_td_ma100", "|TD| (ma100)"), ("solver_failures", "solver failures"), ("rollbacks", "rollbacks")]
    out = [header, "", "A run is *lost* when its environment reports `terminated`: the plant's state can no longer be "
           "brought back (for the paper's plant |x_2| > 2: x_2 is the open-loop unstable mode, eigenvalue 1.1, "
           "and |u| <= 1); a lost run stops there. Means, intervals and "
           "medians are over the runs not lost; the last column counts the lost ones.", ""]
    scenarios = sorted({r["scenario"] for r in rows}, key=lambda s: (s != "nominal", s))
    for sc in scenarios:
        out += [f"### {sc} initial model", "",
                "| strategy | seeds | " + " | ".join(m[1] + " (mean ± 95% CI)" for m in metrics)
                + " | median cost | runs lost |",
                "|---|---|" + "---|" * (len(metrics) + 2)]
        strategies = [s for s in VALID_STRATEGIES if any(r["strategy"] == s and r["scenario"] == sc for r in rows)]
        for st in strategies:
            sel = [r for r in rows if r["scenario"] == sc and r["strategy"] == st]
            kept = [r for r in sel if int(r["lost_at_step"]) < 0]
            cells = []
            for key, _ in metrics:
                m, h = mean_ci95([float(r[key]) for r in kept]) if kept else (float("nan"), float("nan"))
                cells.append(f"{m:.4g}" + ("" if not np.isfinite(h) else f" ± {h:.2g}"))
            med = float(np.median([float(r["final_cost_ma100"]) for r in kept])) if kept else float("nan")
            lost = len(sel) - len(kept)
            out.append(f"| {st} | {len(sel)} | " + " | ".join(cells) + f" | {med:.4g} | {lost} |")
        out.append("")
    return "\n".join(out) + "\n"


def _shard_bounds(n_runs: int, workers: int) -> List[List[int]]:
    """The run indices of each worker, dealt round-robin (run k to worker k mod workers), so that
    every worker gets a similar mix of scenarios and strategies (the slowest worker sets the pace)."""
    workers = max(1, min(workers, n_runs))
    return [list(range(i, n_runs, workers)) for i in range(workers)]


def _checkpoint_path(out: str, step: int, shard: int, shards: int) -> str:
    name = "trainer.pt" if shards == 1 else f"trainer-{shard}.pt"
    return os.path.join(out, "checkpoints", f"step{step}", name)


def _train_shard(shard, shards, case_name, x0, runs, config, logdirs, checkpoint_every, out, checkpoint, threads,
                 on_step=None):
    """Advance one shard of the study's runs to ``config.steps``; returns its History.

    Runs in a worker process (or in-process for one shard); ``on_step(t)`` reports the steps done,
    for the progress bar.
    """
    import torch
    from torch_rlmpc.trainer import Trainer
    from experiments.cases import get_case
    if threads:
        torch.set_num_threads(threads)
    case = get_case(case_name)
    theta = torch.stack([case.initial_theta(r.scenario) for r in runs])
    trainer = Trainer(case.problem, theta, [case.make_env(x0) for _ in runs], [r.strategy for r in runs],
                      [r.seed for r in runs], config, logdirs=logdirs, true_model=case.true_model)
    if checkpoint is not None:
        trainer.load_state_dict(checkpoint)
    study = {"case": case_name, "x0": list(x0), "runs": [[r.scenario, r.strategy, r.seed] for r in runs]}

    def after_step(tr):
        if on_step is not None:
            on_step(tr.t)
        if checkpoint_every and tr.t % checkpoint_every == 0:
            tr.save_checkpoint(_checkpoint_path(out, tr.t, shard, shards), extra={"study": study})

    history = trainer.run(callback=after_step)
    rows = summary_rows(runs, history)
    hp = [dict(h, scenario=r.scenario, problem=case_name) for h, r in zip(trainer.hparams(), runs)]
    trainer.loggers.hparams(hp, {k: np.array([r[k] for r in rows], dtype=float) for k in
                                                ("final_cost_ma100", "final_param_error", "final_td_ma100")})
    trainer.close()
    return history


def _worker_main(queue, shard, *args):
    *args, counter = args

    def on_step(t):
        counter.value = t
    try:
        queue.put((shard, _train_shard(shard, *args, on_step=on_step), None))
    except BaseException:  # report any failure to the parent, which raises it
        import traceback
        queue.put((shard, None, traceback.format_exc()))


def _merge_histories(parts, bounds=None):
    """One History from the shards' histories; ``bounds`` (each shard's run indices) puts the runs
    back in their original order (default: the shards' order)."""
    from torch_rlmpc.history import History
    order = None
    if bounds is not None:
        flat = [k for idx in bounds for k in idx]
        order = np.argsort(np.asarray(flat))
    fields = {}
    for name in History.__dataclass_fields__:
        vals = [getattr(h, name) for h in parts]
        if any(v is None for v in vals):
            fields[name] = None
            continue
        merged = np.concatenate(vals, axis=0)
        fields[name] = merged if order is None else merged[order]
    return History(**fields)


def run_study(config, strategies, scenarios, seeds, out, progress=True, extra_header="", checkpoint_every=0,
              checkpoint=None, workers=1, problem="paper", x0=None):
    """Run the study and write every output; returns (rows, history, wall seconds).

    The runs are dealt round-robin into ``workers`` shards, each advanced by its own Trainer in its
    own process (one torch thread each), which uses several cores: on 2 cores two shards of 70 runs
    took 7.2 s for 300 steps where one process with all 140 runs took 12.3 s. A run's numbers depend
    on its shard's batch only through rounding (tested to 1e-9 per step), which long runs amplify:
    results are reproducible for a given ``workers``. With ``checkpoint`` (a list of loaded
    checkpoints, one per shard) the runs come from it and learning continues from its step.
    """
    import multiprocessing as mp
    from tqdm import tqdm
    from experiments.cases import RunSpec, get_case
    from experiments.figures import paper_figures, read_png
    case = get_case(problem)
    x0 = tuple(case.x0 if x0 is None else x0)
    if checkpoint is not None:
        n_total = sum(len(ck["study"]["runs"]) for ck in checkpoint)
        bounds = _shard_bounds(n_total, len(checkpoint))
        runs = [None] * n_total
        for ck, idx in zip(checkpoint, bounds):
            if len(idx) != len(ck["study"]["runs"]):
                raise ValueError("the checkpoint's shards do not match a round-robin split of its runs")
            for k, r in zip(idx, ck["study"]["runs"]):
                runs[k] = RunSpec(*r)
        scenarios = list(dict.fromkeys(r.scenario for r in runs))
        strategies = list(dict.fromkeys(r.strategy for r in runs))
        seeds = len({r.seed for r in runs})
        t_start = int(checkpoint[0]["t"])
    else:
        runs = [RunSpec(sc, st, config.seed + k) for sc in scenarios for st in strategies for k in range(seeds)]
        bounds = _shard_bounds(len(runs), workers)
        t_start = 0
    logdirs = [os.path.join(out, r.scenario, r.strategy, f"seed{r.seed}") for r in runs]
    os.makedirs(out, exist_ok=True)
    shards = len(bounds)
    t0 = time.perf_counter()
    bar = tqdm(total=config.steps, initial=t_start, desc=f"{len(runs)} runs", unit="step", disable=not progress,
               file=sys.stderr)

    def shard_args(i):
        b = bounds[i]
        return (shards, problem, x0, [runs[k] for k in b], config, [logdirs[k] for k in b], checkpoint_every, out,
                None if checkpoint is None else checkpoint[i], 1 if shards > 1 else 0)

    if shards == 1:
        parts = [_train_shard(0, *shard_args(0), on_step=lambda t: bar.update(t - bar.n))]
    else:
        ctx = mp.get_context("spawn")
        queue = ctx.Queue()
        counters = [ctx.Value("i", t_start) for _ in range(shards)]
        procs = [ctx.Process(target=_worker_main, args=(queue, i, *shard_args(i), counters[i]), daemon=True)
                 for i in range(shards)]
        for pr in procs:
            pr.start()
        results, errors = {}, []
        import queue as queue_mod
        while len(results) + len(errors) < shards:
            try:
                i, hist, err = queue.get(timeout=0.5)
                if err is None:
                    results[i] = hist
                else:
                    errors.append(err)
            except queue_mod.Empty:
                if not any(pr.is_alive() for pr in procs) and queue.empty():
                    errors.append("a worker process died without a result")
            done = min(c.value for c in counters)
            bar.update(done - bar.n)
        for pr in procs:
            pr.join(timeout=10)
        if errors:
            raise RuntimeError("study worker failed:\n" + errors[0])
        parts = [results[i] for i in range(shards)]
    history = _merge_histories(parts, bounds)
    bar.update(config.steps - bar.n)
    bar.close()
    wall = time.perf_counter() - t0
    rows = summary_rows(runs, history)
    np.savez_compressed(os.path.join(out, "history.npz"), **{k: v for k, v in vars(history).items() if v is not None},
                        runs=np.array([f"{r.scenario},{r.strategy},{r.seed}" for r in runs]))
    figs = paper_figures(os.path.join(out, "figures"), runs, history, case)
    from torch_rlmpc.logger import RunLoggers
    fig_logger = RunLoggers([os.path.join(out, "figures")])
    for name, path in figs.items():
        fig_logger.image(f"figures/{name}", read_png(path), step=config.steps)
    fig_logger.close()
    atomic_write_text(os.path.join(out, "summary.csv"), csv_text(rows))
    header = (f"# Study summary: {case.description}\n\n{len(runs)} runs ({', '.join(scenarios)} x {', '.join(strategies)} x {seeds} seeds), "
              f"{config.steps} steps each. {extra_header}")
    atomic_write_text(os.path.join(out, "summary.md"), markdown_summary(rows, header))
    atomic_write_text(os.path.join(out, "convergence.md"), convergence_table(runs, history))
    return rows, history, wall


def main(argv: Optional[Sequence[str]] = None) -> int:
    args, config, strategies, scenarios, out = parse(argv)
    rows, _, wall = run_study(config, strategies, scenarios, args.seeds, out, progress=not args.no_progress,
                              checkpoint_every=args.checkpoint_every, checkpoint=args.checkpoint,
                              workers=args.workers, problem=args.problem, x0=args.x0)
    sys.stderr.write(f"wrote {out} ({len(rows)} runs, {wall:.1f} s of learning)\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
