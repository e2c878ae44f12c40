"""The paper's study: scenarios x strategies x seeds as one batched set of learning runs.

    python -m experiments.compare                 # the paper's study on its defaults (see README)
    python -m experiments.compare --problem pointmass   # the point-mass case study
    python -m experiments.compare --problem pendulum    # the nonlinear case study (a model module, SQP)
    python -m experiments.compare --steps 300 --seeds 1 --strategies rl,nullspace --out runs/try

Writes into --out (default runs/compare-<timestamp>/): TensorBoard runs at
<out>/<scenario>/<strategy>/seed<k>/, the figures under <out>/figures/ (also as TensorBoard images
in the run <out>/figures/), summary.csv (one row per run) and summary.md (mean and 95% CI over seeds).
The study's machinery (checkpoints, shards, engines, summaries) is in experiments.study.
"""
from __future__ import annotations

if __name__ == "__main__":     # Ctrl-C during the imports below (seconds): one line, no traceback
    from experiments.study.interrupts import interrupts_quietly
    interrupts_quietly("experiments.compare")

import argparse
import sys
from typing import Optional, Sequence

from experiments.cases import CASES, get_case
from experiments.study.checkpoints import checkpoint_trial, load_study_checkpoint, resume_plan
from experiments.study.checks import (check_checkpoint_every, check_guard_box, check_study_plan, check_study_size,
                                      check_unused_options, check_x0, fill_guard_box)
from experiments.study.cli import (EXPECTED_ERRORS, MAX_INT, Parser, StudyError, valid_strategies,
                                   add_config_arguments, config_from_args, default_workers, explicit_dests, fail,
                                   float_value, int_value, parse_names, sigterm_as_interrupt)
from experiments.study.engines import add_engine_arguments, engine_from_args
from experiments.study.interrupts import interrupts_as_keyboard_interrupt
from experiments.study.outdir import check_out, out_or_default, prepare_out
from experiments.study.report import report_failure
from experiments.study.runner import run_study
from torch_rlmpc.learning.combine import BUILTIN_STRATEGIES
from torch_rlmpc.learning.trainer import TrainerConfig

__all__ = ["StudyError", "build_parser", "main", "parse", "run_study"]

PROG = "python -m experiments.compare"
DEFAULT_STEPS = 5000
DEFAULT_SEEDS = 10


def build_parser(prog: str = PROG) -> argparse.ArgumentParser:
    defaults = TrainerConfig(steps=DEFAULT_STEPS)
    p = Parser(prog=prog, description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int_value, default=DEFAULT_SEEDS, help="number of seeds per scenario and strategy")
    p.add_argument("--strategies", default=",".join(BUILTIN_STRATEGIES),
                   help=f"comma-separated strategies, of: {','.join(valid_strategies())}")
    p.add_argument("--scenarios", default=None,
                   help="comma-separated initial-model scenarios, of the case study's own (paper, pointmass and "
                        "pendulum: nominal,poor); default: all of them")
    p.add_argument("--problem", default="paper", help=f"the case study, of: {','.join(CASES)}")
    p.add_argument("--x0", type=float_value, nargs="+", default=None, metavar="V",
                   help="start state of every run (default: the case study's)")
    p.add_argument("--out", default=None, help="output folder (default: runs/compare-<timestamp>)")
    p.add_argument("--overwrite", action="store_true",
                   help="write into an existing compare study folder: its old files are deleted first (a folder "
                        "of another kind of study, or of no study, is refused)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--workers", type=int_value, default=default_workers(),
                   help="processes that share the runs (one shard of runs each); the default is the number "
                        "of usable cores")
    p.add_argument("--checkpoint-every", type=int_value, default=0,
                   help="write <out>/checkpoints/step<k>/ (one trainer[-<shard>].pt per shard and, once all "
                        "shards wrote step k, its manifest.json) every K steps (0: never)")
    p.add_argument("--resume", default=None,
                   help="continue a study from a checkpoint (a step folder, or a checkpoints folder or study "
                        "folder: its newest complete step) into a new --out; its runs and hyperparameters come "
                        "from the checkpoint, and it runs to the checkpoint's own --steps unless --steps is given")
    add_engine_arguments(p)
    add_config_arguments(p, defaults)
    return p


def parse(argv: Optional[Sequence[str]], prog: str = PROG):
    """Parse and validate everything before any work or any file; on a bad argument print one line and
    exit 2. Writes nothing: :func:`main` prepares --out (``prepare_out``) once the engine has started.
    Returns ``(args, config, strategies, scenarios, out)``; ``args.checkpoint`` holds the loaded
    checkpoints of --resume (one per shard), else None; ``args.study_engine`` the checked engine;
    ``args.notes`` the lines to print once the study starts; ``args.keep`` what --overwrite must keep."""
    name = prog.split()[-1]
    parser = build_parser(prog)
    args = parser.parse_args(argv)
    given = explicit_dests(parser, argv)
    notes = []
    try:
        if args.workers < 1 or args.workers > MAX_INT:
            raise ValueError(f"--workers must be a positive integer, got {args.workers}")
        if args.checkpoint_every < 0 or args.checkpoint_every > MAX_INT:
            raise ValueError(f"--checkpoint-every must be >= 0 (0: never), got {args.checkpoint_every}")
        if args.resume is not None and not args.resume.strip():
            raise ValueError(f"--resume {args.resume!r} names no checkpoint; give a step folder, a checkpoints "
                             f"folder or a study folder (or leave --resume out for a fresh study)")
        args.study_engine = engine_from_args(args)
        args.checkpoint = None
        if args.resume is not None:
            ckpts, note = load_study_checkpoint(args.resume)
            notes += [note] if note else []
            config, strategies, scenarios, seeds, more = resume_plan(args, given, ckpts)
            notes += more
            args.problem, args.x0, args.seeds = ckpts[0]["study"]["case"], tuple(ckpts[0]["study"]["x0"]), seeds
            case = get_case(args.problem)
            check_study_size(config, len(scenarios) * len(strategies) * seeds, len(ckpts), case.problem.nx,
                             case.problem.nu, case.problem.rows(False).m)
            checkpoint_trial(ckpts)
            args.checkpoint = ckpts
        else:
            strategies = parse_names(args.strategies, valid_strategies(), "strategies")
            case = get_case(args.problem)
            scenarios = parse_names(",".join(case.scenarios) if args.scenarios is None else args.scenarios,
                                    list(case.scenarios), "scenarios")
            if args.seeds < 1 or args.seeds > MAX_INT:
                raise ValueError(f"--seeds must be a positive integer, got {args.seeds}")
            safety_box = getattr(case.make_env(case.x0).unwrapped, "safety_box", None)
            if args.x0 is not None:
                check_x0(args.x0, case.problem.nx, safety_box, args.problem)
            args.x0 = tuple(args.x0) if args.x0 is not None else case.x0
            check_guard_box(args.guard_low, args.guard_high, case.problem.nx)
            fill_guard_box(args, safety_box)
            config = config_from_args(args, case=case)
            check_unused_options(given, config, strategies)
            runs = len(scenarios) * len(strategies) * args.seeds
            check_study_size(config, runs, min(args.workers, runs), case.problem.nx, case.problem.nu,
                             case.problem.rows(False).m)
            check_study_plan(case, config, strategies, scenarios, args.x0)
        check_checkpoint_every(args.checkpoint_every, config.steps)
    except (ValueError, TypeError) as exc:
        fail(name, str(exc))
    out = out_or_default(name, args.out, "compare")
    args.keep = [args.resume] if args.resume else []
    check_out(name, out, args.overwrite, "compare", args.keep)
    args.notes = notes
    return args, config, strategies, scenarios, out


def main(argv: Optional[Sequence[str]] = None) -> int:
    name = PROG.split()[-1]
    interrupts_as_keyboard_interrupt()      # Ctrl-C from here on: KeyboardInterrupt, reported in one line
    sigterm_as_interrupt()
    try:
        args, config, strategies, scenarios, out = parse(argv)
    except KeyboardInterrupt:
        fail(name, "interrupted")
    try:
        with args.study_engine as engine:     # started (a Ray cluster reached) before any file is written
            prepare_out(name, out, args.overwrite, "compare", argv, keep=args.keep)
            for note in args.notes:
                sys.stderr.write(f"{name}: {note}\n")
            rows, _, wall = run_study(config, strategies, scenarios, args.seeds, out, progress=not args.no_progress,
                                      checkpoint_every=args.checkpoint_every, checkpoint=args.checkpoint,
                                      workers=args.workers, problem=args.problem, x0=args.x0, engine=engine)
    except EXPECTED_ERRORS as exc:
        report_failure(name, out, exc)
    sys.stderr.write(f"wrote {out} ({len(rows)} runs, {wall:.1f} s of learning)\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
