"""Shared pieces of the experiment scripts: the dataclass-driven parser, value parsing and limits,
output folders, atomic writes, one-line errors, statistics."""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import re
import shutil
import signal
import sys
import tempfile
from typing import Callable, Dict, Iterable, List, Optional, Sequence

import numpy as np

from torch_rlmpc.combine import STRATEGIES
from torch_rlmpc.trainer import TrainerConfig

# argparse takes "-inf" or "-1e3" after a flag for an option unless it looks like a negative number
NEGATIVE_NUMBER = re.compile(r"^-(\d+\.?\d*|\.\d+|inf|infinity)([eE][-+]?\d+)?$", re.IGNORECASE)

# the largest integer any count, period or seed of the CLI takes (the trainer keeps them in int64
# arrays and numpy seeds them; far above anything that runs on one machine)
MAX_INT = 2 ** 31 - 1

# the marker every study folder holds: what wrote it (so that --overwrite knows what it may delete)
MARKER = "study.json"

# fields with their own flags or not exposed as plain numbers
_SPECIAL: set = set()

_SINGULAR = {"strategies": "strategy", "scenarios": "scenario", "backends": "backend"}


class CliError(ValueError):
    """A bad command-line value (the message is the whole error line)."""


class StudyError(RuntimeError):
    """A study that cannot go on, with a one-line reason (e.g. a worker's OSError)."""


EXPECTED_ERRORS = (OSError, ValueError, TypeError, StudyError, KeyboardInterrupt)
"""What a study CLI's main reports as one line (anything else is a bug and keeps its traceback)."""


def default_workers() -> int:
    """The number of cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


# ---- the parser ---------------------------------------------------------------------------------
class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Adds "(default: ...)" to a help line only when the line does not say its default already."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "(default" in text or "%(default)" in text:
            return text
        return super()._get_help_string(action)


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line (``prog: error: ...``, exit status 2), no usage block."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = NEGATIVE_NUMBER

    def error(self, message):
        fail(self.prog, f"{message} (see --help)")

    def parse_known_args(self, args=None, namespace=None):
        # "--guard-low=-inf -1.1": argparse gives an "=" option one value only; for the options that
        # take several, "--flag=v w" means "--flag v w"
        args = list(sys.argv[1:] if args is None else args)
        multi = {o for a in self._actions if a.nargs == "+" or (isinstance(a.nargs, int) and a.nargs > 1)
                 for o in a.option_strings}
        fixed = []
        for k, tok in enumerate(args):
            if tok == "--":
                fixed += args[k:]
                break
            head = tok.split("=", 1)[0]
            fixed += tok.split("=", 1) if tok.startswith("--") and "=" in tok and head in multi else [tok]
        return super().parse_known_args(fixed, namespace)


def explicit_dests(parser: argparse.ArgumentParser, argv: Optional[Sequence[str]]) -> set:
    """The destinations of the options the command line gives (not those left at their default)."""
    import copy
    quiet = copy.deepcopy(parser)
    for action in quiet._actions:
        if action.dest != "help":
            action.default = argparse.SUPPRESS
    return set(vars(quiet.parse_args(argv)))


def int_value(text: str) -> int:
    """An integer: ``12``, ``-1``, or an integral number written as ``1e3``."""
    s = str(text).strip()
    try:
        return int(s)
    except ValueError:
        pass
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid integer: {text!r}") from None
    if not math.isfinite(v) or v != int(v):
        raise argparse.ArgumentTypeError(f"invalid integer: {text!r} (not a whole finite number)")
    return int(v)


int_value.__name__ = "int"


def float_value(text: str) -> float:
    """A number (``inf``, ``-inf`` and ``1e-3`` included; NaN is refused by the checks that follow)."""
    try:
        return float(str(text).strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid number: {text!r}") from None


float_value.__name__ = "float"

_TRUE = {"true", "1", "yes", "on", "y", "t"}
_FALSE = {"false", "0", "no", "off", "n", "f"}


def bool_value(text: str) -> bool:
    s = str(text).strip().lower()
    if s in _TRUE:
        return True
    if s in _FALSE:
        return False
    raise argparse.ArgumentTypeError(f"invalid boolean: {text!r} (use true or false)")


bool_value.__name__ = "bool"


def field_kind(field: dataclasses.Field) -> Optional[Callable[[str], object]]:
    """The parser of one value of a TrainerConfig field (None for the optional tuples)."""
    if field.default is None or isinstance(field.default, tuple):
        return None
    kind = type(field.default)
    return {bool: bool_value, int: int_value, float: float_value, str: str}[kind]


def field_help(cls) -> Dict[str, str]:
    """Field docstrings of a dataclass (the string literal under each field), by name."""
    import ast
    import inspect
    src = inspect.getsource(cls)
    tree = ast.parse(src)
    out, last = {}, None
    for node in tree.body[0].body:
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            last = node.target.id
        elif (isinstance(node, ast.Expr) and isinstance(getattr(node, "value", None), ast.Constant)
              and isinstance(node.value.value, str) and last):
            out[last] = node.value.value.strip()
            last = None
    return out


def add_config_arguments(parser: argparse.ArgumentParser, defaults: TrainerConfig, skip: Iterable[str] = ()) -> None:
    """One ``--flag`` per TrainerConfig field, with its help line and default."""
    helps = field_help(TrainerConfig)
    skip = set(skip) | _SPECIAL
    parser._negative_number_matcher = NEGATIVE_NUMBER
    for f in dataclasses.fields(TrainerConfig):
        if f.name in skip:
            continue
        default = getattr(defaults, f.name)
        flag = "--" + f.name.replace("_", "-")
        text = helps.get(f.name, "").replace("%", "%%")
        if default is None:   # an optional tuple of numbers, e.g. --guard-low -inf -1.1
            parser.add_argument(flag, dest=f.name, type=float_value, nargs="+", default=None, metavar="V",
                                help=f"{text} (default: None)")
            continue
        if isinstance(default, tuple):   # a fixed count of numbers
            parser.add_argument(flag, dest=f.name, type=float_value, nargs=len(default), default=list(default),
                                metavar=tuple(f"V{i + 1}" for i in range(len(default))),
                                help=f"{text} (default: {' '.join(str(v) for v in default)})")
            continue
        if isinstance(default, bool):
            parser.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, default=default,
                                help=f"{text} (default: {default})")
            continue
        parser.add_argument(flag, dest=f.name, type=field_kind(f), default=default,
                            help=f"{text} (default: {default})")


def config_from_args(args: argparse.Namespace, **overrides) -> TrainerConfig:
    kwargs = {f.name: getattr(args, f.name) for f in dataclasses.fields(TrainerConfig) if hasattr(args, f.name)}
    for f in dataclasses.fields(TrainerConfig):
        if isinstance(kwargs.get(f.name), list):
            kwargs[f.name] = tuple(kwargs[f.name])
    kwargs.update(overrides)
    return TrainerConfig(**kwargs)


def parse_names(text: str, valid: Sequence[str], what: str) -> List[str]:
    names = [t.strip() for t in str(text).split(",") if t.strip()]
    one = _SINGULAR.get(what, what)
    if not names:
        raise ValueError(f"--{what} must name at least one {one}, of: {','.join(valid)}")
    for n in names:
        if n not in valid:
            raise ValueError(f"unknown {one} {n!r} in --{what}; valid choices: {','.join(valid)}")
    if len(set(names)) != len(names):
        twice = sorted({n for n in names if names.count(n) > 1})
        raise ValueError(f"--{what} names {','.join(twice)} twice: {text!r}")
    return names


# ---- checks of a study before any work ------------------------------------------------------------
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
    import torch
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


_NULL_STRATEGIES = ("nullspace", "hierarchical")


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
    for dest in ("svd_k", "svd_rtol"):
        if dest in given and "svd" not in strategies:
            out.append((dest, f"{flag(dest)} is used only by the svd strategy, which --strategies "
                              f"{','.join(strategies)} does not run (drop it, or add svd)"))
    if "svd_rtol" in given and "svd" in strategies and config.svd_k >= 0:
        out.append(("svd_rtol", f"{flag('svd_rtol')} is unused when --svd-k is given (svd_k >= 0 keeps "
                                f"that many directions; drop one of them)"))
    if "null_rtol" in given and not set(_NULL_STRATEGIES) & set(strategies):
        out.append(("null_rtol", f"{flag('null_rtol')} is used only by the nullspace and hierarchical "
                                 f"strategies, which --strategies {','.join(strategies)} does not run (drop it)"))
    if "hier_lambda" in given and "hierarchical" not in strategies:
        out.append(("hier_lambda", f"{flag('hier_lambda')} is used only by the hierarchical strategy, which "
                                   f"--strategies {','.join(strategies)} does not run (drop it)"))
    if "pem_memory" in given and config.pem_data == "batch":
        out.append(("pem_memory", f"{flag('pem_memory')} is unused with --pem-data batch (it sets the "
                                  f"window's memory; drop it)"))
    return out


def check_unused_options(given: Iterable[str], config: TrainerConfig, strategies: Sequence[str]) -> None:
    """Raise ValueError (one line, the first) for an option the study would not use."""
    found = unused_options(given, config, strategies)
    if found:
        raise ValueError(found[0][1])


def check_study_plan(case, config: TrainerConfig, strategies: Sequence[str], scenarios: Sequence[str],
                     x0) -> None:
    """What the library checks only once a study runs, checked now (ValueError, one line), so that no
    file is written for a study that would stop: each strategy's options on a QP of the case's size
    (e.g. --svd-k beyond the parameter count), and a trainer of one run per scenario and strategy
    (no logging) built as the shards build theirs. Leaves torch's random state as it was."""
    import torch
    from torch_rlmpc.combine import STRATEGIES as FNS
    from torch_rlmpc.trainer import Trainer
    rng = torch.get_rng_state()
    try:
        p, m = case.problem.num_params, max(1, config.batch_size)
        g = torch.Generator().manual_seed(0)
        J_Q, delta = torch.randn(1, m, p, generator=g, dtype=torch.float64), torch.randn(1, m, dtype=torch.float64)
        J_f, e = torch.randn(1, m, p, generator=g, dtype=torch.float64), torch.randn(1, m, dtype=torch.float64)
        for name in strategies:
            try:
                FNS[name](J_Q, delta, J_f, e, alpha=config.alpha, beta=config.beta, lambda_q=config.lambda_q,
                          lambda_f=config.lambda_f, **config.strategy_options())
            except (ValueError, TypeError) as exc:
                raise ValueError(f"--strategies {name} on --problem {case.name} ({p} parameters): {exc}") from None
        runs = [(sc, st) for sc in scenarios for st in strategies]
        theta = torch.stack([case.initial_theta(sc) for sc, _ in runs])
        tr = Trainer(case.problem, theta, [case.make_env(tuple(x0)) for _ in runs], [st for _, st in runs],
                     list(range(len(runs))), config, true_model=case.true_model,
                     backend=case.backend if config.backend == "active" else None)
        tr.close()
    finally:
        torch.set_rng_state(rng)


# ---- errors ---------------------------------------------------------------------------------------
def fail(prog: str, message: str) -> None:
    """One line on stderr, exit status 2, no traceback."""
    name = str(prog).split()[-1] if str(prog).strip() else "error"
    text = " ".join(str(message).split())     # one line, whatever the message held
    sys.stderr.write(f"{name}: error: {text}\n")
    sys.stderr.flush()
    raise SystemExit(2)


def os_error_text(exc: OSError, default_path: str = "") -> str:
    """``cannot write PATH: cause`` for an OSError; an error that names no file (e.g. TensorBoard's
    writer thread on a full disk) names the folder being written, ``default_path``."""
    cause = exc.strerror or str(exc) or type(exc).__name__
    if exc.filename is not None:
        extra = f" -> {exc.filename2}" if getattr(exc, "filename2", None) else ""
        return f"cannot write {exc.filename!s}{extra}: {cause}"
    if default_path:
        return f"cannot write under {default_path}: {cause}"
    return f"cannot write the output: {cause}"


def quiet_thread_errors() -> None:
    """Errors in background threads (e.g. TensorBoard's writer on a full disk) are not printed as
    tracebacks: the writer raises them again in the main thread, which reports them in one line."""
    import threading

    def hook(args):
        if issubclass(args.exc_type, (OSError, ValueError)):
            return
        sys.__excepthook__(args.exc_type, args.exc_value, args.exc_traceback)
    threading.excepthook = hook


def sigterm_as_interrupt() -> None:
    """SIGTERM raises KeyboardInterrupt in the main thread (so temporary files are cleaned up and the
    workers stopped), like Ctrl-C."""
    def handler(signum, frame):
        raise KeyboardInterrupt
    try:
        signal.signal(signal.SIGTERM, handler)
    except (ValueError, OSError):   # not the main thread
        pass


# ---- output folders -------------------------------------------------------------------------------
_KNOWN_NAMES = {"compare": {"summary.csv", "summary.md", "convergence.md", "claims.md", "history.npz", "figures",
                             "checkpoints", MARKER, "nominal", "poor"},
                "sensitivity": {"sensitivity.csv", "figures", MARKER}}
"""The names each kind of study writes at the top of its folder (for folders from before the marker)."""


def folder_kind(folder: str) -> Optional[str]:
    """The kind of study (``compare``, ``sensitivity``) that wrote ``folder``: its marker's ``kind``,
    or for a folder from before the marker the kind whose names it holds; None when something in it
    was not written by a study."""
    entries = os.listdir(folder)
    marker = os.path.join(folder, MARKER)
    if os.path.isfile(marker):
        try:
            with open(marker) as fh:
                info = json.load(fh)
        except (OSError, ValueError):
            info = None
        if isinstance(info, dict) and info.get("written_by") == "torch_rlmpc experiments":
            if isinstance(info.get("kind"), str):
                return info["kind"]
            return "sensitivity" if "sensitivity.csv" in entries else "compare"
    names = {e for e in entries if not e.startswith(".tmp-")}
    if "sensitivity.csv" in names and names <= _KNOWN_NAMES["sensitivity"]:
        return "sensitivity"
    if {"summary.csv", "history.npz", "checkpoints"} & names and names <= _KNOWN_NAMES["compare"]:
        return "compare"
    return None


def out_or_default(prog: str, out: Optional[str], kind: str) -> str:
    """--out as given (an empty or blank one is refused), or runs/<kind>-<timestamp>."""
    import time
    if out is None:
        return os.path.join("runs", f"{kind}-" + time.strftime("%Y%m%d-%H%M%S"))
    if not out.strip():
        fail(prog, f"--out {out!r} names no folder; give a folder (or leave --out out for runs/{kind}-<timestamp>)")
    return out


def check_out(prog: str, out: str, overwrite: bool, kind: str, keep: Sequence[str] = ()) -> None:
    """Every check of --out that :func:`prepare_out` makes, and none of its writes: a folder (or a
    path that can become one), empty, or with ``overwrite`` a folder of the same kind of study that
    holds none of ``keep``. A failure is one line (``fail``)."""
    check_out_path(prog, out)
    if not (os.path.isdir(out) and os.listdir(out)):
        return
    if not overwrite:
        fail(prog, f"--out {out!r} exists and is not empty; pass --overwrite (it deletes the old study's "
                   f"files) or choose another folder")
    real = os.path.realpath(out)
    for k in keep:
        rk = os.path.realpath(k)
        if rk == real or rk.startswith(real + os.sep):
            fail(prog, f"--overwrite would delete {k!r}, which this command reads; choose another --out")
    found = folder_kind(out)
    if found is None:
        fail(prog, f"--out {out!r} holds files that no study wrote (no {MARKER}); --overwrite deletes only "
                   f"a study's folder: choose another folder")
    if found != kind:
        fail(prog, f"--out {out!r} holds a {found} study ({MARKER}); --overwrite replaces only a {kind} "
                   f"study's folder: choose another folder")


def prepare_out(prog: str, out: str, overwrite: bool, kind: str, argv: Optional[Sequence[str]],
                keep: Sequence[str] = ()) -> None:
    """Make ``out`` ready for a new study, after every other check has passed.

    The checks are :func:`check_out`'s (an existing non-empty folder needs ``overwrite`` and must be a
    folder of the same ``kind`` of study, holding none of ``keep``); its entries are then removed (so a
    folder never mixes two studies). A probe file checks that the folder is writable. Any failure is
    one line (``fail``) naming the path and the cause. Writes the marker file.
    """
    check_out(prog, out, overwrite, kind, keep)
    if os.path.isdir(out):
        try:
            for e in os.listdir(out):
                p = os.path.join(out, e)
                if os.path.isdir(p) and not os.path.islink(p):
                    shutil.rmtree(p)
                else:
                    os.unlink(p)
        except OSError as exc:
            fail(prog, f"--overwrite could not delete the old study in {out!r}: " + os_error_text(exc))
    try:
        os.makedirs(out, exist_ok=True)
        probe_fd, probe = tempfile.mkstemp(prefix=".tmp-probe-", dir=out)
        os.close(probe_fd)
        os.unlink(probe)
        atomic_write_text(os.path.join(out, MARKER), json.dumps(
            {"written_by": "torch_rlmpc experiments", "kind": kind, "argv": list(argv or sys.argv[1:])}, indent=1) + "\n")
    except OSError as exc:
        fail(prog, os_error_text(exc, out))


def check_out_path(prog: str, out: str) -> None:
    """Checks of --out that need no file: not a file, and under a folder that can hold it."""
    if os.path.lexists(out) and not os.path.isdir(out):
        fail(prog, f"--out {out!r} exists and is not a folder")
    parent = os.path.dirname(os.path.abspath(out))
    while parent and not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if parent and not os.path.isdir(parent):
        fail(prog, f"cannot write --out {out!r}: {parent!r} is a file, not a folder")


# ---- atomic writes: the library's writer (checkpoints use it too) ----------------------------------
from torch_rlmpc.atomic import atomic_write  # noqa: E402


def atomic_write_text(path: str, text: str) -> None:
    """Write ``text`` to ``path`` atomically: a temporary file in the same folder, fsync, rename."""
    atomic_write(path, lambda fh: fh.write(text), binary=False)


def remove_temp_files(folder: str) -> None:
    """Remove the ``.tmp-*`` files that a killed process left in ``folder`` and below."""
    for root, _, files in os.walk(folder):
        for f in files:
            if f.startswith(".tmp-"):
                try:
                    os.unlink(os.path.join(root, f))
                except OSError:
                    pass


# ---- statistics -----------------------------------------------------------------------------------
def mean_ci95(values: Sequence[float]):
    """Mean and half-width of the 95% confidence interval (Student t over seeds); NaN width for one seed."""
    from scipy import stats
    x = np.asarray([v for v in values if np.isfinite(v)], dtype=np.float64)
    if x.size == 0:
        return float("nan"), float("nan")
    m = float(x.mean())
    if x.size < 2:
        return m, float("nan")
    half = float(stats.t.ppf(0.975, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size))
    return m, half


def fmt(x: float) -> str:
    """Deterministic text of a float for the CSV (12 significant digits)."""
    return "nan" if not np.isfinite(x) else f"{x:.12g}"


VALID_STRATEGIES = list(STRATEGIES)
VALID_SCENARIOS = ["nominal", "poor"]
