"""A study's checkpoints: one trainer file per shard in <out>/checkpoints/step<k>/, and the
manifest.json that marks a step complete; finding, loading and validating them, and the study a
resumed command runs."""
from __future__ import annotations

import hashlib
import json
import os
from typing import List, Optional, Tuple

import numpy as np
import torch

from experiments.cases import get_case
from experiments.study.cli import bounds_text, parse_names, valid_strategies
from experiments.study.outdir import atomic_write_text
from experiments.study.shards import shard_bounds
from torch_rlmpc.learning.bounds import normalise_bounds
from torch_rlmpc.learning.checkpoint import load_checkpoint
from torch_rlmpc.problem import LinearMPCProblem
from torch_rlmpc.learning.trainer import Trainer, TrainerConfig


STUDY_FORMAT = 1
"""Version of the study's entry in a checkpoint (``"study"``) and of a step folder's manifest."""


MANIFEST = "manifest.json"


RESUME_MAY_CHANGE = ("steps", "log_every", "checkpoint_every", "out", "overwrite", "no_progress", "resume", "engine",
                     "ray_address")
"""The flags that may be given with --resume (the rest of the study comes from the checkpoint)."""


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def shard_file(shard: int, shards: int) -> str:
    return "trainer.pt" if shards == 1 else f"trainer-{shard}.pt"


def checkpoint_path(out: str, step: int, shard: int, shards: int) -> str:
    return os.path.join(out, "checkpoints", f"step{step}", shard_file(shard, shards))


def write_manifest(folder: str, step: int, shards: int) -> str:
    """Write ``folder/manifest.json`` once every shard's file of ``step`` is in ``folder``: it makes
    the step folder one consistent, resumable set (the files, their sizes and SHA-256)."""
    files = {}
    for i in range(shards):
        name = shard_file(i, shards)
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
    names = [shard_file(i, m["shards"]) for i in range(m["shards"])]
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
    folder, note = find_step_folder(path)
    manifest = _read_manifest(folder)
    n = manifest["shards"]
    ckpts = [load_checkpoint(os.path.join(folder, shard_file(i, n))) for i in range(n)]
    _check_study(ckpts, folder, manifest)
    return ckpts, note


def _check_study(ckpts: list, path: str, manifest: dict) -> None:
    n = len(ckpts)
    for i, ck in enumerate(ckpts):
        st = ck.get("study")
        where = f"{os.path.join(path, shard_file(i, n))!r}"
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
    bounds = shard_bounds(total, n)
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


def checkpoint_trial(ckpts: list) -> None:
    """Load every shard into a trainer of its runs (no logging), as the workers will: what a plant or a
    trainer refuses is reported now, before any work."""
    rng = torch.get_rng_state()
    try:
        for ck in ckpts:
            case = get_case(ck["study"]["case"])
            cfg = TrainerConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in ck["config"].items()})
            theta = torch.stack([case.initial_theta(r[0]) for r in ck["study"]["runs"]])
            tr = Trainer(case.learner, theta, [case.make_env(tuple(ck["study"]["x0"])) for _ in ck["strategies"]],
                         ck["strategies"], ck["seeds"], cfg, true_model=case.true_model,
                         backend=case.backend if cfg.backend == "active" else None)
            try:
                tr.load_state_dict(ck)
            except ValueError as exc:
                raise ValueError(f"the checkpoint of shard {ck['study']['shard']} does not load: {exc}") from None
    finally:
        torch.set_rng_state(rng)


def resume_plan(args, given: set, ckpts: list):
    """The study a resumed command runs: the checkpoint's, with the flags that may change applied.
    Returns ``(config, strategies, scenarios, seeds, notes)``; raises ValueError for a flag that
    conflicts with the checkpoint."""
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
            same, theirs = set(parse_names(mine, valid_strategies(), "strategies")) == set(strategies), ",".join(strategies)
        elif dest == "scenarios":
            same, theirs = set(parse_names(mine, list(get_case(st["case"]).scenarios), "scenarios")) == set(scenarios), ",".join(scenarios)
        elif dest == "seeds":
            same, theirs = mine == seeds, seeds
        elif dest == "problem":
            same, theirs = mine == st["case"], st["case"]
        elif dest == "x0":
            same, theirs = norm(mine) == norm(st["x0"]), " ".join(str(v) for v in st["x0"])
        elif dest == "workers":
            same, theirs = mine == len(ckpts), f"{len(ckpts)} (its shards; results depend on the split)"
        elif dest == "bounds":        # --bounds none is the checkpoint's None
            if normalise_bounds(mine) != normalise_bounds(saved.get("bounds")):
                conflicts.append(f"--bounds {bounds_text(mine)} (checkpoint: {bounds_text(saved.get('bounds'))})")
            continue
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


def newest_complete_checkpoint(out: str) -> Optional[str]:
    root = os.path.join(out, "checkpoints")
    if not os.path.isdir(root):
        return None
    done = [f for _, f in _step_folders(root) if os.path.isfile(os.path.join(f, MANIFEST))]
    return done[-1] if done else None
