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
import hashlib
import json
import math
import os
import sys
import time
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from experiments.figures import lost_steps
from experiments.common import (EXPECTED_ERRORS, MAX_INT, VALID_SCENARIOS, VALID_STRATEGIES, Parser, StudyError,
                                add_config_arguments, atomic_write, atomic_write_text, check_guard_box, check_out,
                                check_study_plan, check_study_size, check_unused_options, check_x0,
                                config_from_args, default_workers, explicit_dests, fail, fill_guard_box,
                                float_value, fmt, int_value, mean_ci95, os_error_text, out_or_default, parse_names,
                                prepare_out, quiet_thread_errors, remove_temp_files, sigterm_as_interrupt)

PROG = "python -m experiments.compare"
DEFAULT_STEPS = 5000
DEFAULT_SEEDS = 10
CSV_COLUMNS = ["scenario", "strategy", "seed", "final_cost_ma100", "final_param_error", "final_td_ma100",
               "solver_failures", "rejected_steps", "rollbacks", "initial_cost_ma100", "initial_param_error", "max_abs_state", "lost_at_step",
               "diverged", "above_start"]
STUDY_FORMAT = 1
"""Version of the study's entry in a checkpoint (``"study"``) and of a step folder's manifest."""
MANIFEST = "manifest.json"
RESUME_MAY_CHANGE = ("steps", "log_every", "checkpoint_every", "out", "overwrite", "no_progress", "resume", "engine",
                     "ray_address")
"""The flags that may be given with --resume (the rest of the study comes from the checkpoint)."""


def build_parser(prog: str = PROG) -> argparse.ArgumentParser:
    from torch_rlmpc.trainer import TrainerConfig
    defaults = TrainerConfig(steps=DEFAULT_STEPS)
    p = Parser(prog=prog, description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int_value, default=DEFAULT_SEEDS, help="number of seeds per scenario and strategy")
    p.add_argument("--strategies", default=",".join(VALID_STRATEGIES),
                   help=f"comma-separated strategies, of: {','.join(VALID_STRATEGIES)}")
    p.add_argument("--scenarios", default=",".join(VALID_SCENARIOS),
                   help=f"comma-separated initial-model scenarios, of: {','.join(VALID_SCENARIOS)}")
    from experiments.cases import CASES
    p.add_argument("--problem", default="paper", help=f"the case study, of: {','.join(CASES)}")
    p.add_argument("--x0", type=float_value, nargs="+", default=None, metavar="V",
                   help="start state of every run (default: the case study's)")
    p.add_argument("--out", default=None, help="output folder (default: runs/compare-<timestamp>)")
    p.add_argument("--overwrite", action="store_true",
                   help="write into an existing study folder: its old files are deleted first")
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
    from experiments.engines import add_engine_arguments
    add_engine_arguments(p)
    add_config_arguments(p, defaults)
    return p


# ---- study checkpoints: shards, manifest, validation -----------------------------------------------
def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _shard_file(shard: int, shards: int) -> str:
    return "trainer.pt" if shards == 1 else f"trainer-{shard}.pt"


def write_manifest(folder: str, step: int, shards: int) -> str:
    """Write ``folder/manifest.json`` once every shard's file of ``step`` is in ``folder``: it makes
    the step folder one consistent, resumable set (the files, their sizes and SHA-256)."""
    files = {}
    for i in range(shards):
        name = _shard_file(i, shards)
        path = os.path.join(folder, name)
        files[name] = {"bytes": os.path.getsize(path), "sha256": _sha256(path)}
    manifest = {"written_by": "torch_rlmpc experiments", "format": STUDY_FORMAT, "step": int(step),
                "shards": int(shards), "files": files}
    path = os.path.join(folder, MANIFEST)
    atomic_write_text(path, json.dumps(manifest, indent=1) + "\n")
    return path


def _step_number(name: str) -> Optional[int]:
    if name.startswith("step") and name[4:].isdigit():
        return int(name[4:])
    return None


def _step_folders(root: str) -> List[Tuple[int, str]]:
    out = []
    for name in os.listdir(root):
        k = _step_number(name)
        if k is not None and os.path.isdir(os.path.join(root, name)):
            out.append((k, os.path.join(root, name)))
    return sorted(out)


def find_step_folder(path: str) -> Tuple[str, Optional[str]]:
    """The complete step folder that ``path`` names: a step folder (or a file in one), or a
    checkpoints folder or study folder (its newest step with a manifest). Returns ``(folder, note)``;
    raises ValueError for a missing or incomplete checkpoint, naming the newest complete one."""
    if not os.path.exists(path):
        raise ValueError(f"no checkpoint at {path!r} (expected a step folder written by --checkpoint-every)")
    folder = os.path.dirname(os.path.abspath(path)) if os.path.isfile(path) else path
    if os.path.isfile(os.path.join(folder, MANIFEST)):
        note = None
        if os.path.isfile(path):
            n = _read_manifest_shards(folder)
            if n != 1:
                note = f"resuming the whole step folder {folder} ({n} shards; {os.path.basename(path)} is one of them)"
        return folder, note
    root = os.path.join(folder, "checkpoints") if os.path.isdir(os.path.join(folder, "checkpoints")) else folder
    steps = _step_folders(root)
    complete = [(k, f) for k, f in steps if os.path.isfile(os.path.join(f, MANIFEST))]
    if _step_number(os.path.basename(os.path.normpath(folder))) is not None or any(
            n.startswith("trainer") and n.endswith(".pt") for n in os.listdir(folder)):
        parent = os.path.dirname(os.path.abspath(folder))
        newest = [f for k, f in _step_folders(parent) if os.path.isfile(os.path.join(f, MANIFEST))]
        shards = sorted(n for n in os.listdir(folder) if n.startswith("trainer") and n.endswith(".pt"))
        hint = f"; resume from the newest complete one, {newest[-1]!r}" if newest else "; no step of it is complete"
        raise ValueError(f"incomplete checkpoint {folder!r}: it holds {', '.join(shards) or 'no shard files'} but no "
                         f"{MANIFEST} (the study stopped before every shard had written this step){hint}")
    if not complete:
        raise ValueError(f"no complete checkpoint under {path!r} (no step folder with a {MANIFEST})")
    k, f = complete[-1]
    newer = [str(s) for s, _ in steps if s > k]
    note = (f"resuming from {f} (step {k}, the newest complete checkpoint"
            + (f"; incomplete and skipped: step {', '.join(newer)})" if newer else ")"))
    return f, note


def _read_manifest_shards(folder: str) -> Optional[int]:
    try:
        with open(os.path.join(folder, MANIFEST)) as fh:
            n = json.load(fh).get("shards")
        return n if type(n) is int else None
    except (OSError, ValueError, AttributeError):
        return None


def _read_manifest(folder: str) -> dict:
    path = os.path.join(folder, MANIFEST)
    try:
        with open(path) as fh:
            m = json.load(fh)
    except (OSError, ValueError) as exc:
        raise ValueError(f"damaged checkpoint manifest {path!r}: {exc}") from None
    ok = (isinstance(m, dict) and m.get("format") == STUDY_FORMAT and type(m.get("step")) is int
          and type(m.get("shards")) is int and m["shards"] >= 1 and isinstance(m.get("files"), dict))
    if not ok:
        raise ValueError(f"{path!r} is not a study checkpoint manifest of format {STUDY_FORMAT}")
    names = [_shard_file(i, m["shards"]) for i in range(m["shards"])]
    if sorted(m["files"]) != sorted(names):
        raise ValueError(f"{path!r} lists {sorted(m['files'])}, expected {names}")
    for name in names:
        f, info = os.path.join(folder, name), m["files"][name]
        if not os.path.isfile(f):
            raise ValueError(f"incomplete checkpoint {folder!r}: {name} is missing (the manifest lists it)")
        if not isinstance(info, dict) or os.path.getsize(f) != info.get("bytes") or _sha256(f) != info.get("sha256"):
            raise ValueError(f"{f!r} is not the file the study wrote (its size or SHA-256 differs from {MANIFEST}): "
                             f"damaged, or replaced by another step's or another study's shard")
    return m


def load_study_checkpoint(path: str) -> Tuple[list, Optional[str]]:
    """The checkpoints of one complete study step, one per shard in shard order, validated (each
    file, then the set: one step, one study, every run once); returns ``(checkpoints, note)``."""
    from torch_rlmpc.trainer import load_checkpoint
    folder, note = find_step_folder(path)
    manifest = _read_manifest(folder)
    n = manifest["shards"]
    ckpts = [load_checkpoint(os.path.join(folder, _shard_file(i, n))) for i in range(n)]
    _check_study(ckpts, folder, manifest)
    return ckpts, note


def _check_study(ckpts: list, path: str, manifest: dict) -> None:
    from experiments.cases import get_case
    from torch_rlmpc.problem import LinearMPCProblem
    n = len(ckpts)
    for i, ck in enumerate(ckpts):
        st = ck.get("study")
        where = f"{os.path.join(path, _shard_file(i, n))!r}"
        if not isinstance(st, dict) or not {"format", "case", "runs", "x0", "shard", "shards"} <= set(st):
            raise ValueError(f"the checkpoint {where} was not written by this version of the study "
                             f"(no complete 'study' entry)")
        if st["format"] != STUDY_FORMAT:
            raise ValueError(f"the checkpoint {where} has study format {st['format']!r}, not {STUDY_FORMAT}")
        if st["shard"] != i or st["shards"] != n:
            raise ValueError(f"the checkpoint {where} says it is shard {st['shard']!r} of {st['shards']!r}, "
                             f"not shard {i} of {n}")
        if ck["t"] != manifest["step"]:
            raise ValueError(f"the checkpoint {where} is at step {ck['t']}, its manifest says {manifest['step']}")
        for key in ("case", "x0"):
            if st[key] != ckpts[0]["study"][key]:
                raise ValueError(f"the shards in {path!r} are of different studies (their {key!r} differ)")
        if ck["config"] != ckpts[0]["config"]:
            raise ValueError(f"the shards in {path!r} are of different studies (their configs differ)")
        if not isinstance(st["runs"], list) or len(st["runs"]) != len(ck["strategies"]):
            raise ValueError(f"the checkpoint {where} lists {len(st['runs']) if isinstance(st['runs'], list) else 0} "
                             f"runs in its study entry and {len(ck['strategies'])} in its trainer state")
    st = ckpts[0]["study"]
    case = get_case(st["case"])
    if LinearMPCProblem.from_dict(ckpts[0]["problem"]) != case.problem:
        raise ValueError(f"the checkpoint in {path!r} holds another MPC problem than the case study {st['case']!r}")
    x0 = st["x0"]
    if not (isinstance(x0, list) and len(x0) == case.problem.nx and all(
            isinstance(v, (int, float)) and np.isfinite(v) for v in x0)):
        raise ValueError(f"the checkpoint in {path!r} has a bad x0 {x0!r}")
    total = sum(len(ck["strategies"]) for ck in ckpts)
    bounds = _shard_bounds(total, n)
    runs = [None] * total
    for ck, idx in zip(ckpts, bounds):
        if len(idx) != len(ck["strategies"]):
            raise ValueError(f"the shards in {path!r} do not split {total} runs round-robin into {n}")
        for k, r, strat, seed in zip(idx, ck["study"]["runs"], ck["strategies"], ck["seeds"]):
            if not (isinstance(r, list) and len(r) == 3 and r[0] in case.scenarios and r[1] == strat and r[2] == seed):
                raise ValueError(f"the checkpoint in {path!r} lists a run {r!r} that its trainer state does not hold")
            runs[k] = tuple(r)
    scenarios = list(dict.fromkeys(r[0] for r in runs))
    strategies = list(dict.fromkeys(r[1] for r in runs))
    seed0 = int(ckpts[0]["config"]["seed"])
    seeds = total // max(1, len(scenarios) * len(strategies))
    grid = [(sc, stg, seed0 + k) for sc in scenarios for stg in strategies for k in range(seeds)]
    if runs != grid:
        raise ValueError(f"the runs of the checkpoint in {path!r} are not a study's scenarios x strategies x seeds")


def _checkpoint_trial(ckpts: list) -> None:
    """Load every shard into a trainer of its runs (no logging), as the workers will: what a plant or a
    trainer refuses is reported now, before any work."""
    import torch
    from experiments.cases import get_case
    from torch_rlmpc.trainer import Trainer, TrainerConfig
    rng = torch.get_rng_state()
    try:
        for ck in ckpts:
            case = get_case(ck["study"]["case"])
            cfg = TrainerConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in ck["config"].items()})
            theta = torch.stack([case.initial_theta(r[0]) for r in ck["study"]["runs"]])
            tr = Trainer(case.problem, theta, [case.make_env(tuple(ck["study"]["x0"])) for _ in ck["strategies"]],
                         ck["strategies"], ck["seeds"], cfg, true_model=case.true_model,
                         backend=case.backend if cfg.backend == "active" else None)
            try:
                tr.load_state_dict(ck)
            except ValueError as exc:
                raise ValueError(f"the checkpoint of shard {ck['study']['shard']} does not load: {exc}") from None
    finally:
        torch.set_rng_state(rng)


def _resume_plan(args, given: set, ckpts: list):
    """The study a resumed command runs: the checkpoint's, with the flags that may change applied.
    Returns ``(config, strategies, scenarios, seeds, notes)``; raises ValueError for a flag that
    conflicts with the checkpoint."""
    from torch_rlmpc.trainer import TrainerConfig
    ck = ckpts[0]
    st = ck["study"]
    runs = [tuple(r) for c in ckpts for r in c["study"]["runs"]]
    scenarios = list(dict.fromkeys(r[0] for r in runs if r))
    strategies = list(dict.fromkeys(r[1] for r in runs if r))
    seeds = len(runs) // (len(scenarios) * len(strategies))
    saved = {k: tuple(v) if isinstance(v, list) else v for k, v in ck["config"].items()}
    conflicts = []

    def norm(v):
        if isinstance(v, (list, tuple)):
            return tuple(float(x) for x in v)
        return v
    for dest in sorted(given - set(RESUME_MAY_CHANGE)):
        mine = getattr(args, dest)
        if dest == "strategies":
            same, theirs = set(parse_names(mine, VALID_STRATEGIES, "strategies")) == set(strategies), ",".join(strategies)
        elif dest == "scenarios":
            same, theirs = set(parse_names(mine, VALID_SCENARIOS, "scenarios")) == set(scenarios), ",".join(scenarios)
        elif dest == "seeds":
            same, theirs = mine == seeds, seeds
        elif dest == "problem":
            same, theirs = mine == st["case"], st["case"]
        elif dest == "x0":
            same, theirs = norm(mine) == norm(st["x0"]), " ".join(str(v) for v in st["x0"])
        elif dest == "workers":
            same, theirs = mine == len(ckpts), f"{len(ckpts)} (its shards; results depend on the split)"
        elif dest in saved:
            same, theirs = norm(mine) == norm(saved[dest]), saved[dest]
        else:
            continue
        if not same:
            shown = " ".join(str(v) for v in mine) if isinstance(mine, (list, tuple)) else mine
            if isinstance(theirs, tuple):
                theirs = " ".join(str(v) for v in theirs)
            conflicts.append(f"--{dest.replace('_', '-')} {shown} (checkpoint: {theirs})")
    if conflicts:
        allowed = ", ".join("--" + d.replace("_", "-") for d in RESUME_MAY_CHANGE if d != "resume")
        raise ValueError("--resume continues the checkpoint's own study, and these flags differ from it: "
                         + "; ".join(conflicts) + f". Drop them (only {allowed} may be given with --resume)")
    notes = []
    t = int(ck["t"])
    if "steps" in given:
        saved["steps"] = args.steps
        if args.steps != ck["config"]["steps"]:
            notes.append(f"resuming to step {args.steps} (--steps), the checkpoint's study was of "
                         f"{ck['config']['steps']} steps")
    else:
        notes.append(f"resuming from step {t} to the checkpoint's own {saved['steps']} steps")
    if "log_every" in given and args.log_every != saved["log_every"]:
        notes.append(f"logging every {args.log_every} steps (--log-every; the checkpoint's study logged every "
                     f"{saved['log_every']})")
        saved["log_every"] = args.log_every
    config = TrainerConfig(**saved)
    if t > config.steps:
        raise ValueError(f"--steps {config.steps} is before the checkpoint's step {t}")
    return config, strategies, scenarios, seeds, notes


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
        from experiments.engines import engine_from_args
        args.study_engine = engine_from_args(args)
        from experiments.cases import get_case
        args.checkpoint = None
        if args.resume:
            ckpts, note = load_study_checkpoint(args.resume)
            notes += [note] if note else []
            config, strategies, scenarios, seeds, more = _resume_plan(args, given, ckpts)
            notes += more
            args.problem, args.x0, args.seeds = ckpts[0]["study"]["case"], tuple(ckpts[0]["study"]["x0"]), seeds
            case = get_case(args.problem)
            check_study_size(config, len(scenarios) * len(strategies) * seeds, len(ckpts), case.problem.nx,
                             case.problem.nu, case.problem.rows(False).m)
            _checkpoint_trial(ckpts)
            args.checkpoint = ckpts
        else:
            strategies = parse_names(args.strategies, VALID_STRATEGIES, "strategies")
            scenarios = parse_names(args.scenarios, VALID_SCENARIOS, "scenarios")
            if args.seeds < 1 or args.seeds > MAX_INT:
                raise ValueError(f"--seeds must be a positive integer, got {args.seeds}")
            case = get_case(args.problem)
            safety_box = getattr(case.make_env(case.x0).unwrapped, "safety_box", None)
            if args.x0 is not None:
                check_x0(args.x0, case.problem.nx, safety_box, args.problem)
            args.x0 = tuple(args.x0) if args.x0 is not None else case.x0
            check_guard_box(args.guard_low, args.guard_high, case.problem.nx)
            fill_guard_box(args, safety_box)
            config = config_from_args(args)
            check_unused_options(given, config, strategies)
            runs = len(scenarios) * len(strategies) * args.seeds
            check_study_size(config, runs, min(args.workers, runs), case.problem.nx, case.problem.nu,
                             case.problem.rows(False).m)
            check_study_plan(case, config, strategies, scenarios, args.x0)
    except (ValueError, TypeError) as exc:
        fail(name, str(exc))
    out = out_or_default(name, args.out, "compare")
    args.keep = [args.resume] if args.resume else []
    check_out(name, out, args.overwrite, "compare", args.keep)
    args.notes = notes
    return args, config, strategies, scenarios, out


def summary_rows(runs, history, divergence_cost: float = math.inf) -> List[dict]:
    """One row per run (the columns of summary.csv). ``diverged`` (0/1): the last 100 steps' mean
    cost is at least ``divergence_cost`` (the case study's) or more than twice the first 100 steps';
    ``above_start`` (0/1): it is above the first 100 steps' (torch_rlmpc.history.divergence). A run
    that is not lost and has a NaN or infinite stage cost in its last 100 steps counts as diverged."""
    from torch_rlmpc.history import divergence, moving_average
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
            + f" | param error t={T} | \\|TD\\| ma100 t={times[0]} | lost |")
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
            div = sum(int(r.get("diverged", 0)) for r in sel)
            above = sum(int(r.get("above_start", 0)) for r in sel)
            out.append(f"| {st} | {len(sel)} | " + " | ".join(cells) + f" | {med:.4g} | {lost} | {div} | {above} |")
        out.append("")
    return "\n".join(out) + "\n"


def _shard_bounds(n_runs: int, workers: int) -> List[List[int]]:
    """The run indices of each worker, dealt round-robin (run k to worker k mod workers), so that
    every worker gets a similar mix of scenarios and strategies (the slowest worker sets the pace)."""
    workers = max(1, min(workers, n_runs))
    return [list(range(i, n_runs, workers)) for i in range(workers)]


def _checkpoint_path(out: str, step: int, shard: int, shards: int) -> str:
    return os.path.join(out, "checkpoints", f"step{step}", _shard_file(shard, shards))


def _train_shard(shard, shards, case_name, x0, runs, config, logdirs, checkpoint_every, out, checkpoint, threads,
                 on_step=None, on_checkpoint=None):
    """Advance one shard of the study's runs to ``config.steps``; returns its History.

    Runs in a worker process (or in-process for one shard); ``on_step(t)`` reports the steps done,
    for the progress bar; ``on_checkpoint(t, path)`` each checkpoint written.
    """
    import torch
    from torch_rlmpc.trainer import Trainer
    from experiments.cases import get_case
    if threads:
        torch.set_num_threads(threads)
    case = get_case(case_name)
    theta = torch.stack([case.initial_theta(r.scenario) for r in runs])
    trainer = Trainer(case.problem, theta, [case.make_env(x0) for _ in runs], [r.strategy for r in runs],
                      [r.seed for r in runs], config, logdirs=logdirs, true_model=case.true_model,
                      backend=case.backend if config.backend == "active" else None)
    try:
        if checkpoint is not None:
            trainer.load_state_dict(checkpoint)
        study = {"format": STUDY_FORMAT, "case": case_name, "x0": [float(v) for v in x0],
                 "runs": [[r.scenario, r.strategy, r.seed] for r in runs], "shard": shard, "shards": shards}

        def after_step(tr):
            if on_step is not None:
                on_step(tr.t)
            if checkpoint_every and tr.t % checkpoint_every == 0:
                path = tr.save_checkpoint(_checkpoint_path(out, tr.t, shard, shards), extra={"study": study})
                if on_checkpoint is not None:
                    on_checkpoint(tr.t, path)

        history = trainer.run(callback=after_step)
        rows = summary_rows(runs, history, case.divergence_cost)
        trainer.loggers.hparams(run_hparams(config, runs, case_name), {k: np.array([r[k] for r in rows], dtype=float) for k in
                                     ("final_cost_ma100", "final_param_error", "final_td_ma100")},
                                step=trainer.t)
    finally:
        trainer.close()
    return history


def _die_with_parent(parent_pid: int) -> None:
    """Make this worker exit when the study's process dies: the kernel's parent-death signal on Linux
    (SIGTERM, prctl PR_SET_PDEATHSIG), and a watchdog thread that sees the parent change anywhere and
    sends SIGTERM again every 0.5 s (a SIGTERM that lands in a finaliser is swallowed there). SIGTERM
    raises SystemExit, which cleans up (a checkpoint being written is removed) and exits; the
    watchdog exits hard 3 s after the parent died if that did not happen."""
    import signal
    import threading

    def on_term(signum, frame):
        raise SystemExit(143)
    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C goes to the parent, which stops the workers
    if sys.platform.startswith("linux"):
        try:
            import ctypes
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, int(signal.SIGTERM), 0, 0, 0)     # PR_SET_PDEATHSIG = 1
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:      # the parent died before the line above
        os._exit(143)

    def watch():
        while os.getppid() == parent_pid:
            time.sleep(0.5)
        for _ in range(6):
            try:
                os.kill(os.getpid(), signal.SIGTERM)
            except OSError:
                pass
            time.sleep(0.5)
        os._exit(143)
    threading.Thread(target=watch, daemon=True, name="parent-watchdog").start()


def _worker_main(queue, parent_pid, shard, *args):
    """A worker process: train one shard and report to the parent through ``queue`` as messages
    ``("checkpoint", shard, t)``, ``("done", shard, history)`` or ``("error", shard, one_line_or_traceback)``."""
    *args, counter = args
    _die_with_parent(parent_pid)
    quiet_thread_errors()

    def on_step(t):
        counter.value = t
    try:
        hist = _train_shard(shard, *args, on_step=on_step,
                            on_checkpoint=lambda t, path: queue.put(("checkpoint", shard, t)))
        queue.put(("done", shard, hist))
    except SystemExit:
        os._exit(143)
    except OSError as exc:
        queue.put(("error", shard, os_error_text(exc, args[7])))      # args[7]: the study's folder
    except ValueError as exc:
        queue.put(("error", shard, str(exc)))
    except BaseException:  # a bug: the parent shows its traceback
        import traceback
        queue.put(("error", shard, "study worker failed:\n" + traceback.format_exc()))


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


def _train_in_workers(shards, shard_args, counters_start, bar, out, checkpoint_every):
    """Train the shards in worker processes; the parent writes each step's manifest once every shard
    has written its file, and stops the workers on any failure or interrupt. Returns the histories."""
    import multiprocessing as mp
    import queue as queue_mod
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    counters = [ctx.Value("i", counters_start) for _ in range(shards)]
    procs = [ctx.Process(target=_worker_main, args=(q, os.getpid(), i, *shard_args(i), counters[i]), daemon=True,
                         name=f"study-shard-{i}") for i in range(shards)]
    results: Dict[int, object] = {}
    written: Dict[int, set] = {}
    exited_at: Dict[int, float] = {}
    try:
        from experiments.engines import one_thread_env
        with one_thread_env():       # the workers' BLAS threads, as the Ray engine's tasks
            for pr in procs:
                pr.start()
        while len(results) < shards:
            kind = None
            try:
                kind, i, payload = q.get(timeout=0.5)
            except queue_mod.Empty:
                pass
            for k, pr in enumerate(procs):
                if k in results or pr.exitcode is None:
                    continue
                # a worker that exits normally has sent its result or its error before; one killed
                # (or stopped by SIGTERM) has not
                exited_at.setdefault(k, time.monotonic())
                if pr.exitcode != 0 or time.monotonic() - exited_at[k] > 10.0:
                    if kind in ("done", "error") and i == k:
                        break
                    raise StudyError(f"study worker {k} died without a result (exit code {pr.exitcode})")
            if kind == "done":
                results[i] = payload
            elif kind == "error":
                raise StudyError(payload)
            elif kind == "checkpoint":
                written.setdefault(payload, set()).add(i)
                if len(written[payload]) == shards:
                    write_manifest(os.path.dirname(_checkpoint_path(out, payload, 0, shards)), payload, shards)
                    del written[payload]
            bar.update(min(c.value for c in counters) - bar.n)
        for pr in procs:
            pr.join(timeout=30)
    finally:
        for pr in procs:
            if pr.is_alive():
                pr.terminate()
        for pr in procs:
            if pr.pid is not None:
                pr.join(timeout=10)
                if pr.is_alive():
                    pr.kill()
                    pr.join(timeout=5)
        q.close()
        q.cancel_join_thread()
        # a worker killed while writing its checkpoint leaves its temporary file: never a checkpoint
        remove_temp_files(os.path.join(out, "checkpoints"))
    return [results[i] for i in range(shards)]


def run_hparams(config, runs, problem: str) -> List[dict]:
    """The hyperparameters of each run for TensorBoard's HPARAMS tab: the config, then the run's
    strategy, seed and scenario, and the case study's name."""
    import dataclasses
    base = {k: (v if isinstance(v, (int, float, str, bool)) else str(v)) for k, v in dataclasses.asdict(config).items()}
    return [dict(base, strategy=r.strategy, seed=r.seed, scenario=r.scenario, problem=problem) for r in runs]


def write_results(out, runs, history, case, config, scenarios, strategies, seeds, extra_header="",
                  hparams_experiment=True) -> List[dict]:
    """Every output of a finished study, each written atomically as soon as it is known: the summaries
    first (summary.csv, summary.md, convergence.md, and claims.md for the paper's case), then
    history.npz, then the figures. Returns the
    summary rows. With ``hparams_experiment`` the run ``figures`` also holds the study's one hparams
    experiment (every run's hyperparameters and their domains; see RunLoggers.experiment). Raises
    OSError (with the path) when a file cannot be written."""
    from experiments.figures import DESCRIPTIONS as FIGURE_DESCRIPTIONS, paper_figures, read_png
    rows = summary_rows(runs, history, case.divergence_cost)
    atomic_write_text(os.path.join(out, "summary.csv"), csv_text(rows))
    header = (f"# Study summary: {case.description}\n\n{len(runs)} runs ({', '.join(scenarios)} x "
              f"{', '.join(strategies)} x {seeds} seeds), {config.steps} steps each. {extra_header}")
    atomic_write_text(os.path.join(out, "summary.md"), markdown_summary(rows, header))
    atomic_write_text(os.path.join(out, "convergence.md"), convergence_table(runs, history))
    if case.name == "paper":      # the paper's section-4 claims, with 95% CIs over the seeds
        from experiments.claims import evaluate, markdown
        atomic_write_text(os.path.join(out, "claims.md"), markdown(evaluate(
            [(r.scenario, r.strategy, r.seed) for r in runs], history)))
    arrays = {k: v for k, v in vars(history).items() if v is not None}
    arrays["runs"] = np.array([f"{r.scenario},{r.strategy},{r.seed}" for r in runs])
    atomic_write(os.path.join(out, "history.npz"), lambda fh: np.savez_compressed(fh, **arrays))
    figs = paper_figures(os.path.join(out, "figures"), runs, history, case)
    from torch_rlmpc.logger import RunLoggers
    fig_logger = RunLoggers([os.path.join(out, "figures")])
    try:
        for name, path in figs.items():
            fig_logger.image(f"figures/{name}", read_png(path), step=config.steps, description=FIGURE_DESCRIPTIONS[name])
        if hparams_experiment:
            fig_logger.experiment(run_hparams(config, runs, case.name))
    finally:
        fig_logger.close()
    return rows


def run_study(config, strategies, scenarios, seeds, out, progress=True, extra_header="", checkpoint_every=0,
              checkpoint=None, workers=1, problem="paper", x0=None, engine=None, hparams_experiment=True):
    """Run the study and write every output; returns (rows, history, wall seconds).

    The runs are dealt round-robin into ``workers`` shards, each advanced by its own Trainer in its
    own process (one torch thread each), which uses several cores: on 2 cores two shards of 70 runs
    took 7.2 s for 300 steps where one process with all 140 runs took 12.3 s. A run's numbers depend
    on its shard's batch only through rounding (tested to 1e-9 per step), which long runs amplify:
    results are reproducible for a given ``workers``. With ``checkpoint`` (a list of loaded
    checkpoints, one per shard) the runs come from it and learning continues from its step.

    With ``checkpoint_every`` K, every K steps each shard writes its checkpoint into
    ``<out>/checkpoints/step<k>/`` and, once all have, ``manifest.json`` marks the step complete.
    Worker processes exit when this process dies. ``engine`` (``experiments.engines``, entered;
    default: local worker processes) runs the shards, e.g. as Ray tasks. Raises OSError for a file
    that cannot be written and :class:`StudyError` when a worker fails. ``hparams_experiment``: see
    :func:`write_results` (a sweep of several studies writes one for all of them instead).
    """
    from tqdm import tqdm
    from experiments.cases import RunSpec, get_case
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
    quiet_thread_errors()
    t0 = time.perf_counter()
    bar = tqdm(total=config.steps, initial=t_start, desc=f"{len(runs)} runs", unit="step", disable=not progress,
               file=sys.stderr)

    def shard_args(i):
        b = bounds[i]
        return (shards, problem, x0, [runs[k] for k in b], config, [logdirs[k] for k in b], checkpoint_every, out,
                None if checkpoint is None else checkpoint[i], 1 if shards > 1 else 0)

    if engine is None:
        from experiments.engines import LocalEngine
        engine = LocalEngine()
    try:
        if shards == 1 and engine.in_process_single_shard:
            def on_checkpoint(t, path):
                write_manifest(os.path.dirname(path), t, 1)
            parts = [_train_shard(0, *shard_args(0), on_step=lambda t: bar.update(t - bar.n),
                                  on_checkpoint=on_checkpoint)]
        else:
            parts = engine.train(shards, shard_args, t_start, bar, out, checkpoint_every)
        history = _merge_histories(parts, bounds)
        bar.update(config.steps - bar.n)
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    rows = write_results(out, runs, history, case, config, scenarios, strategies, seeds, extra_header,
                         hparams_experiment)
    return rows, history, wall


def newest_complete_checkpoint(out: str) -> Optional[str]:
    root = os.path.join(out, "checkpoints")
    if not os.path.isdir(root):
        return None
    done = [f for _, f in _step_folders(root) if os.path.isfile(os.path.join(f, MANIFEST))]
    return done[-1] if done else None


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


def main(argv: Optional[Sequence[str]] = None) -> int:
    name = PROG.split()[-1]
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
