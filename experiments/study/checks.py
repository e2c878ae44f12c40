"""Checks of a study before any work and any file: its size against this machine, the device, the
guard box, --x0, options it would not use, and what the library checks only once a study runs."""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
from typing import Iterable, List, Optional, Sequence

import torch

from experiments.study.cli import MAX_INT
from torch_rlmpc.learning.combine import STRATEGIES as STRATEGY_FNS, strategies_with_option
from torch_rlmpc.learning.trainer import Trainer, TrainerConfig


def _memory_bytes() -> Optional[int]:
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return None


def check_study_size(config: TrainerConfig, runs: int, shards: int, nx: int, nu: int, rows: int) -> None:
    """Refuse (ValueError) what no machine runs: integers past :data:`MAX_INT`, negative seeds,
    records or a replay buffer larger than this machine's memory, more TensorBoard files open than
    the process may hold."""
    check_device(config.device)
    for f in dataclasses.fields(TrainerConfig):
        v = getattr(config, f.name)
        if isinstance(v, int) and not isinstance(v, bool) and abs(v) > MAX_INT:
            raise ValueError(f"--{f.name.replace('_', '-')} {v} is too large (at most {MAX_INT})")
    if config.seed < 0:
        raise ValueError(f"--seed must be >= 0 (numpy and gymnasium seeds are non-negative), got {config.seed}")
    # records: 7 numbers per run and step, the action and the state; the shards' copies, the merged
    # history and a checkpoint's serialised copy hold them about four times over
    need = 4 * 8 * runs * (config.steps + 1) * (7 + nu + nx)
    need += runs * config.batch_size * (8 * (2 * nx + nu + 1) + rows) * 3
    mem = _memory_bytes()
    if mem is not None and need > 0.8 * mem:
        raise ValueError(f"a study of {runs} runs x {config.steps} steps (batch {config.batch_size}) needs about "
                         f"{need / 2 ** 30:.3g} GiB of memory for its records, more than this machine's "
                         f"{mem / 2 ** 30:.3g} GiB; lower --steps, --seeds or --batch-size")
    if config.seed + runs - 1 > MAX_INT:
        raise ValueError(f"--seed {config.seed} plus the study's {runs} runs passes {MAX_INT}; choose a smaller --seed")
    try:
        import resource
        soft = resource.getrlimit(resource.RLIMIT_NOFILE)[0]
        unlimited = soft == resource.RLIM_INFINITY or soft < 0
    except (ImportError, ValueError, OSError):
        soft, unlimited = 0, True
    per_shard = -(-runs // max(1, shards))
    if not unlimited and per_shard + 64 > soft:
        raise ValueError(f"a shard of {per_shard} runs keeps {per_shard} TensorBoard files open, more than this "
                         f"process may ({soft}, ulimit -n); use more --workers or fewer --seeds")


def check_device(text: str, flag: str = "--device") -> str:
    """A torch device this machine has: ``cpu`` or ``cuda[:k]``; raises ValueError otherwise."""
    try:
        dev = torch.device(text)
    except (RuntimeError, TypeError, ValueError):
        raise ValueError(f"{flag} must be cpu or cuda[:k], got {text!r}") from None
    if dev.type not in ("cpu", "cuda") or (dev.type == "cpu" and dev.index not in (None, 0)):
        raise ValueError(f"{flag} must be cpu or cuda[:k], got {text!r}")
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"{flag} {text} but torch sees no CUDA device; use cpu")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(f"{flag} {text}: torch sees {torch.cuda.device_count()} CUDA device(s)")
    return text


def check_guard_box(low, high, nx: int) -> None:
    """--guard-low / --guard-high: ``nx`` numbers each (or neither given)."""
    for flag, v in (("--guard-low", low), ("--guard-high", high)):
        if v is not None and len(v) != nx:
            raise ValueError(f"{flag} must give {nx} numbers (one per state of the problem), got "
                             f"{' '.join(str(x) for x in v)}")


def fill_guard_box(args: argparse.Namespace, safety_box) -> None:
    """Only one of --guard-low / --guard-high given: the other corner is the plant's own safety box."""
    lo, hi = getattr(args, "guard_low", None), getattr(args, "guard_high", None)
    if (lo is None) == (hi is None):
        return
    if safety_box is None:
        raise ValueError("--guard-low and --guard-high must be given together (the plant has no safety box "
                         "to take the other corner from)")
    if lo is None:
        args.guard_low = list(safety_box[0])
    else:
        args.guard_high = list(safety_box[1])


X0_LIMIT_FACTOR = 100.0
"""--x0 may lie at most this many times the largest finite corner of the case's safety box from 0 in
each state (paper: |x_i| <= 170). A start far beyond it is no experiment: from 1e6 or 1e200 the
costs overflow to inf and NaN and the solves fail; a start just outside the box (e.g. 100 100, a run
lost at once) is still one."""


def check_x0(x0, nx: int, safety_box, problem: str) -> None:
    """--x0: ``nx`` finite numbers of a sane magnitude for the case (see :data:`X0_LIMIT_FACTOR`)."""
    shown = " ".join(str(v) for v in x0)
    if len(x0) != nx or not all(math.isfinite(v) for v in x0):
        raise ValueError(f"--x0 must be {nx} finite numbers for --problem {problem}, got {shown}")
    corners = [abs(v) for c in (safety_box or ()) for v in c if math.isfinite(v)]
    limit = X0_LIMIT_FACTOR * (max(corners) if corners else 1.0)
    if any(abs(v) > limit for v in x0):
        raise ValueError(f"--x0 {shown} is far outside what --problem {problem} handles: each entry must lie "
                         f"within +-{limit:g} ({X0_LIMIT_FACTOR:g} x the largest corner of its safety box)")


def unused_options(given: Iterable[str], config: TrainerConfig, strategies: Sequence[str]) -> List[tuple]:
    """The options among ``given`` (argparse destinations) that the study would not use, as
    ``(dest, reason)``: the CLIs refuse them (as --ray-address without --engine ray), so that no
    flag is silently ignored."""
    given = set(given)
    out = []

    def flag(dest):
        v = getattr(config, dest)
        return f"--{dest.replace('_', '-')} {' '.join(map(str, v)) if isinstance(v, tuple) else v}"
    if "exploration_scale" in given and config.exploration == "none":
        out.append(("exploration_scale", f"{flag('exploration_scale')} is unused with --exploration none "
                                         f"(drop it, or choose --exploration gaussian or uniform)"))
    if "exploration" in given and config.exploration != "none" and config.exploration_scale == 0:
        out.append(("exploration", f"{flag('exploration')} adds no noise with --exploration-scale 0 "
                                   f"(give --exploration-scale > 0)"))
    for dest in sorted(set(given) & set(config.strategy_options())):
        users = strategies_with_option(dest)       # the registered strategies that declare it
        if not set(users) & set(strategies):
            which = (f"the {users[0]} strategy, which" if len(users) == 1 else
                     f"the {', '.join(users[:-1])} and {users[-1]} strategies, which")
            out.append((dest, f"{flag(dest)} is used only by {which} --strategies {','.join(strategies)} "
                              f"does not run (drop it{f', or add {users[0]}' if len(users) == 1 else ''})"))
    if "svd_rtol" in given and "svd" in strategies and config.svd_k >= 0:
        out.append(("svd_rtol", f"{flag('svd_rtol')} is unused when --svd-k is given (svd_k >= 0 keeps "
                                f"that many directions; drop one of them)"))
    if "consistency_tol" in given and config.safeguard == "none":
        out.append(("consistency_tol", f"{flag('consistency_tol')} is unused with --safeguard none (it sets the "
                                       f"data-consistency safeguard's tolerance; drop it)"))
    if "pem_memory" in given and config.pem_data == "batch":
        out.append(("pem_memory", f"{flag('pem_memory')} is unused with --pem-data batch (it sets the "
                                  f"window's memory; drop it)"))
    return out


def check_unused_options(given: Iterable[str], config: TrainerConfig, strategies: Sequence[str]) -> None:
    """Raise ValueError (one line, the first) for an option the study would not use."""
    found = unused_options(given, config, strategies)
    if found:
        raise ValueError(found[0][1])


def check_checkpoint_every(every: int, steps: int) -> None:
    """--checkpoint-every K past the study's last step would write no checkpoint: refused (ValueError),
    as the options a study would not use are (K = 0 means never and is fine)."""
    if every > steps:
        raise ValueError(f"--checkpoint-every {every} is past the study's last step (--steps {steps}): no "
                         f"checkpoint would be written; give at most {steps} (or 0: never)")


def check_study_plan(case, config: TrainerConfig, strategies: Sequence[str], scenarios: Sequence[str],
                     x0) -> None:
    """What the library checks only once a study runs, checked now (ValueError, one line), so that no
    file is written for a study that would stop: each strategy's options on a QP of the case's size
    (e.g. --svd-k beyond the parameter count), and a trainer of one run per scenario and strategy
    (no logging) built as the shards build theirs. Leaves torch's random state as it was."""
    rng = torch.get_rng_state()
    try:
        p, m = case.problem.num_params, max(1, config.batch_size)
        g = torch.Generator().manual_seed(0)
        J_Q, delta = torch.randn(1, m, p, generator=g, dtype=torch.float64), torch.randn(1, m, dtype=torch.float64)
        J_f, e = torch.randn(1, m, p, generator=g, dtype=torch.float64), torch.randn(1, m, dtype=torch.float64)
        for name in strategies:
            try:
                STRATEGY_FNS[name](J_Q, delta, J_f, e, alpha=config.alpha, beta=config.beta, lambda_q=config.lambda_q,
                          lambda_f=config.lambda_f, **config.strategy_options())
            except (ValueError, TypeError) as exc:
                raise ValueError(f"--strategies {name} on --problem {case.name} ({p} parameters): {exc}") from None
        runs = [(sc, st) for sc in scenarios for st in strategies]
        theta = torch.stack([case.initial_theta(sc) for sc, _ in runs])
        tr = Trainer(case.learner, theta, [case.make_env(tuple(x0)) for _ in runs], [st for _, st in runs],
                     list(range(len(runs))), config, true_model=case.true_model,
                     backend=case.backend if config.backend == "active" else None)
        tr.close()
    finally:
        torch.set_rng_state(rng)
