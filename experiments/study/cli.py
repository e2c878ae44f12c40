"""The study commands' shared command line: the dataclass-driven parser, value parsing and limits,
one-line errors, and the process-level helpers every study CLI calls first."""
from __future__ import annotations

import argparse
import ast
import copy
import dataclasses
import inspect
import math
import os
import re
import signal
import sys
import threading
from typing import Callable, Dict, Iterable, List, Optional, Sequence

from torch_rlmpc.learning.bounds import normalise_bounds
from torch_rlmpc.learning.combine import STRATEGIES
from torch_rlmpc.solvers.registry import BACKENDS
from torch_rlmpc.learning.trainer import TrainerConfig


# argparse takes "-inf" or "-1e3" after a flag for an option unless it looks like a negative number
NEGATIVE_NUMBER = re.compile(r"^-(\d+\.?\d*|\.\d+|inf|infinity)([eE][-+]?\d+)?$", re.IGNORECASE)


# the largest integer any count, period or seed of the CLI takes (the trainer keeps them in int64
# arrays and numpy seeds them; far above anything that runs on one machine)
MAX_INT = 2 ** 31 - 1


# fields with their own flags or not exposed as plain numbers (bounds: --bounds; extra_options: the
# options of strategies registered in a script, which the script sets in its TrainerConfig)
_SPECIAL: set = {"bounds", "extra_options"}


_SINGULAR = {"strategies": "strategy", "scenarios": "scenario", "backends": "backend"}


def valid_strategies() -> List[str]:
    """The registered strategies' names, now (a script may have registered its own)."""
    return list(STRATEGIES)


def valid_backends() -> List[str]:
    """The registered QP backends' names, now."""
    return list(BACKENDS)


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


BOUND_ITEM = re.compile(r"^\s*([A-Za-z_][A-Za-z_0-9]*(?:\[\d+(?:,\d+)?\])?)\s*(>=|<=)\s*(\S+)\s*$")


def bounds_value(text: str) -> dict:
    """``--bounds``: comma-separated ``NAME>=LOW`` / ``NAME<=HIGH`` items (a parameter or one entry,
    ``B>=0,b[0]<=0``), or ``none`` for no bounds: a TrainerConfig ``bounds`` dict."""
    s = str(text).strip()
    if s.lower() == "none":
        return {}
    out: dict = {}
    for item in re.split(r",(?![^\[]*\])", s):
        m = BOUND_ITEM.match(item)
        if not m:
            raise argparse.ArgumentTypeError(f"invalid bound {item.strip()!r} in {text!r} (use NAME>=LOW or NAME<=HIGH, "
                                             f"e.g. B>=0 or B[1,0]<=2, comma-separated, or none)")
        try:
            v = float(m.group(3))
        except ValueError:
            raise argparse.ArgumentTypeError(f"invalid number {m.group(3)!r} in the bound {item.strip()!r}") from None
        lo, hi = out.get(m.group(1), (None, None))
        out[m.group(1)] = (v, hi) if m.group(2) == ">=" else (lo, v)
    return out


bounds_value.__name__ = "bounds"


def bounds_text(bounds) -> str:
    """A bounds dict as ``--bounds`` writes it (``B>=0.0,b[1]<=0.5``; ``none`` for None or empty)."""
    items = []
    for key, (lo, hi) in normalise_bounds(bounds).items():
        items += ([f"{key}>={lo:g}"] if lo is not None else []) + ([f"{key}<={hi:g}"] if hi is not None else [])
    return ",".join(items) or "none"


def add_config_arguments(parser: argparse.ArgumentParser, defaults: TrainerConfig, skip: Iterable[str] = ()) -> None:
    """One ``--flag`` per TrainerConfig field, with its help line and default."""
    helps = field_help(TrainerConfig)
    if "bounds" not in skip:
        parser.add_argument("--bounds", type=bounds_value, default=None, metavar="SPEC",
                            help="parameter bounds, comma-separated NAME>=LOW / NAME<=HIGH items (a parameter "
                                 "or one entry: B>=0, B[1,0]<=2), respected by every strategy's step (a box QP "
                                 "in the Gauss-Newton metric); none: no bounds (default: the case study's own)")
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


def config_from_args(args: argparse.Namespace, case=None, **overrides) -> TrainerConfig:
    """The TrainerConfig of the parsed flags; ``--bounds`` not given: the case study's own bounds."""
    kwargs = {f.name: getattr(args, f.name) for f in dataclasses.fields(TrainerConfig) if hasattr(args, f.name)}
    if kwargs.get("bounds", 0) is None and case is not None:
        kwargs["bounds"] = case.bounds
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
