"""Shared pieces of the experiment scripts: the dataclass-driven parser, atomic writes, statistics."""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import re
import sys
import tempfile
from typing import Dict, Iterable, List, Sequence

import numpy as np

from torch_rlmpc.combine import STRATEGIES
from torch_rlmpc.trainer import TrainerConfig

# argparse takes "-inf" or "-1e3" after a flag for an option unless it looks like a negative number
NEGATIVE_NUMBER = re.compile(r"^-(\d+\.?\d*|\.\d+|inf|infinity)([eE][-+]?\d+)?$", re.IGNORECASE)

# fields with their own flags or not exposed as plain numbers
_SPECIAL: set = set()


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
        kind = type(default)
        if default is None:   # an optional tuple of numbers, e.g. --guard-low -inf -1.1
            parser.add_argument(flag, dest=f.name, type=float, nargs="+", default=None, metavar="V",
                                help=f"{helps.get(f.name, '')} (default: None)")
            continue
        if kind is tuple:   # a pair of numbers, e.g. --x0 0 0.15 or --guard-high inf 1.2
            parser.add_argument(flag, dest=f.name, type=float, nargs=len(default), default=list(default),
                                metavar=tuple(f"V{i + 1}" for i in range(len(default))),
                                help=f"{helps.get(f.name, '')} (default: {' '.join(str(v) for v in default)})")
            continue
        if kind is bool:
            parser.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, default=default,
                                help=f"{helps.get(f.name, '')} (default: {default})")
            continue
        parser.add_argument(flag, dest=f.name, type=kind, default=default,
                            help=f"{helps.get(f.name, '')} (default: {default})")


def config_from_args(args: argparse.Namespace, **overrides) -> TrainerConfig:
    kwargs = {f.name: getattr(args, f.name) for f in dataclasses.fields(TrainerConfig) if hasattr(args, f.name)}
    for f in dataclasses.fields(TrainerConfig):
        if isinstance(kwargs.get(f.name), list):
            kwargs[f.name] = tuple(kwargs[f.name])
    kwargs.update(overrides)
    return TrainerConfig(**kwargs)


def parse_names(text: str, valid: Sequence[str], what: str) -> List[str]:
    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise ValueError(f"--{what} must name at least one of: {','.join(valid)}")
    for n in names:
        if n not in valid:
            raise ValueError(f"unknown {what[:-1]} {n!r} in --{what}; valid choices: {','.join(valid)}")
    if len(set(names)) != len(names):
        raise ValueError(f"--{what} names one twice: {text!r}")
    return names


def fail(prog: str, message: str) -> None:
    """One line on stderr, exit status 2, no traceback."""
    sys.stderr.write(f"{prog}: error: {message}\n")
    raise SystemExit(2)


def atomic_write_text(path: str, text: str) -> None:
    """Write ``text`` to ``path`` atomically: a temporary file in the same folder, fsync, rename."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=folder)
    try:
        with os.fdopen(fd, "w", newline="") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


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
