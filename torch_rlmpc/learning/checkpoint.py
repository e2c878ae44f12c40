"""The trainer checkpoint format: what :meth:`~torch_rlmpc.learning.trainer.Trainer.state_dict` writes, checked
and read back without running code from the file.

A checkpoint is a dict of plain data and tensors (``torch.load(weights_only=True)`` reads it). This
module checks its top-level entries (format, step count, problem, runs, config, parameters, states,
environment and RNG states, counters) and composes the parts, each of which checks its own entry:
:meth:`ReplayBuffer.check_state <torch_rlmpc.learning.buffer.ReplayBuffer.check_state>` (``buffer``),
:meth:`PEMWindow.check_state <torch_rlmpc.learning.pem.PEMWindow.check_state>` (``pem``; a nonlinear
run's: :meth:`ModelWindow.check_state <torch_rlmpc.learning.pem_model.ModelWindow.check_state>`, with
its optional entry ``model``, the model's parameter names and shapes),
:meth:`SafetyGuard.check_state <torch_rlmpc.learning.guard.SafetyGuard.check_state>` (``guard``) and
:meth:`Recorder.check_state <torch_rlmpc.learning.history.Recorder.check_state>` (``records``).
"""
from __future__ import annotations

import errno
import os
import re
import warnings
from dataclasses import fields
from typing import Dict, Tuple

import torch
from torch import Tensor

from torch_rlmpc.learning.buffer import ReplayBuffer
from torch_rlmpc.learning.combine import STRATEGIES
from torch_rlmpc.learning.config import TrainerConfig
from torch_rlmpc.learning.guard import SafetyGuard
from torch_rlmpc.learning.history import Recorder
from torch_rlmpc.learning.pem import PEMWindow
from torch_rlmpc.learning.pem_model import ModelWindow
from torch_rlmpc.problem import LinearMPCProblem
from torch_rlmpc.validation import check_entry_dict, check_entry_integer, check_entry_tensor, entry_error

CHECKPOINT_FORMAT = 4

CHECKPOINT_KEYS = ("format", "t", "problem", "strategies", "seeds", "config", "theta", "state", "plan", "envs",
                   "explore_rng", "fault_rng", "torch_rng", "buffer", "pem", "last_active", "counters", "alive", "guard",
                   "records")


def check_plain(obj, where: str, depth: int = 0) -> None:
    """Raise TypeError unless ``obj`` is plain data that ``torch.load(weights_only=True)`` reads back."""
    if depth > 50:
        raise TypeError(f"{where} is nested too deeply")
    if obj is None or isinstance(obj, (bool, int, float, str, Tensor)):
        return
    if isinstance(obj, dict):
        for k, v in obj.items():
            if not isinstance(k, (str, int)):
                raise TypeError(f"{where} has a key of type {type(k).__name__} (str or int only)")
            check_plain(v, f"{where}[{k!r}]", depth + 1)
        return
    if isinstance(obj, (list, tuple)):
        for k, v in enumerate(obj):
            check_plain(v, f"{where}[{k}]", depth + 1)
        return
    raise TypeError(f"{where} is a {type(obj).__name__}: a checkpoint holds plain data only "
                    f"(dict, list, tuple, str, numbers, bool, None, tensors)")


def _check_format(sd) -> None:
    if not isinstance(sd, dict):
        raise ValueError(f"holds a {type(sd).__name__}, not a trainer checkpoint (a dict)")
    if "format" not in sd:
        raise ValueError(f"has no 'format' entry: not a trainer checkpoint (entries: {sorted(map(str, sd))[:8]})")
    if type(sd["format"]) is not int or sd["format"] != CHECKPOINT_FORMAT:
        shown = sd["format"] if type(sd["format"]) in (int, str) else type(sd["format"]).__name__
        raise ValueError(f"is of format {shown!r}, not this library's trainer checkpoint format {CHECKPOINT_FORMAT}")
    missing = [k for k in CHECKPOINT_KEYS if k not in sd]
    if missing:
        raise ValueError(f"lacks the entries {missing}")


def _check_runs(sd) -> Tuple[LinearMPCProblem, int, TrainerConfig]:
    """The problem, run count and config a checkpoint carries (each checked)."""
    try:
        problem = LinearMPCProblem.from_dict(sd["problem"])
    except (TypeError, ValueError, KeyError) as exc:
        raise entry_error("problem", f"is not a LinearMPCProblem: {exc}") from None
    strategies, seeds = sd["strategies"], sd["seeds"]
    if not isinstance(strategies, list) or not strategies or not all(isinstance(s, str) and s in STRATEGIES
                                                                       for s in strategies):
        raise entry_error("strategies", f"must be a non-empty list of strategy names ({', '.join(STRATEGIES)})")
    R = len(strategies)
    if not isinstance(seeds, list) or len(seeds) != R or not all(type(s) is int and s >= 0 for s in seeds):
        raise entry_error("seeds", f"must be a list of {R} non-negative integers (one per run)")
    cfg = sd["config"]
    names = {f.name for f in fields(TrainerConfig)}
    if not isinstance(cfg, dict) or set(cfg) != names:
        got = sorted(cfg) if isinstance(cfg, dict) else type(cfg).__name__
        raise entry_error("config", f"must hold the TrainerConfig fields, got {got}")
    try:
        config = TrainerConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg.items()})
    except (TypeError, ValueError) as exc:
        raise entry_error("config", f"is not a valid TrainerConfig: {exc}") from None
    return problem, R, config


def _check_rng_state(entry: str, value) -> None:
    if not (isinstance(value, dict) and isinstance(value.get("bit_generator"), str)
            and isinstance(value.get("state"), dict)):
        raise entry_error(entry, "must be a numpy bit_generator.state dict")


def _check_counters(sd, R: int, t: int) -> None:
    c = check_entry_dict("counters", sd["counters"])
    for k, low in (("solver_failures", 0), ("rejected_steps", 0), ("box_fallbacks", 0), ("terminated_at", -1)):
        check_entry_tensor(f"counters.{k}", c.get(k), (R,), torch.int64)
        if bool((c[k] < low).any()) or bool((c[k] > max(t, 0) * (2 if k == "solver_failures" else 1)).any()):
            raise entry_error(f"counters.{k}", f"holds values outside [{low}, {t if k != 'solver_failures' else 2 * t}]")
    check_entry_tensor("alive", sd["alive"], (R,), torch.bool)
    if not torch.equal(sd["alive"], c["terminated_at"] < 0):
        raise entry_error("alive", "does not match counters.terminated_at (a run is alive until its plant terminates)")


def _check_model(sd, pb: LinearMPCProblem) -> int:
    """The length p of theta: the linear problem's, or (entry ``model``: a NonlinearMPC's run) the
    cost parameters' plus the model's parameters' (``{"names": [str], "shapes": [[int]]}``)."""
    if "model" not in sd:
        return pb.num_params
    model = check_entry_dict("model", sd["model"])
    names, shapes = model.get("names"), model.get("shapes")
    if (set(model) != {"names", "shapes"} or not isinstance(names, list) or not isinstance(shapes, list)
            or len(names) != len(shapes) or not all(isinstance(n, str) for n in names)
            or not all(isinstance(sh, list) and all(type(k) is int and k >= 0 for k in sh) for sh in shapes)):
        raise entry_error("model", "must be {'names': [str], 'shapes': [[int]]}, the model's parameters")
    pm = 0
    for sh in shapes:
        size = 1
        for k in sh:
            size *= k
        pm += size
    nx, nu = pb.nx, pb.nu
    return 1 + (nx + nu) + nx * nx + pm + 2 * nx


def check_checkpoint(sd) -> None:
    """Validate a trainer checkpoint's structure (what :meth:`Trainer.state_dict` writes): its format
    version, every entry, each tensor's dtype and shape (from the problem, the run count and the
    config it carries), finite parameters, counters in range, records of ``t`` steps.

    Raises ValueError naming the first entry that is wrong; returns None for a sound checkpoint.
    """
    _check_format(sd)
    t = sd["t"]
    check_entry_integer("t", t)
    pb, R, config = _check_runs(sd)
    B, f64 = config.batch_size, torch.float64
    nx, nu, N, p, m = pb.nx, pb.nu, pb.horizon, _check_model(sd, pb), pb.rows(False).m
    check_entry_tensor("theta", sd["theta"], (R, p), f64, finite=True)
    check_entry_tensor("state", sd["state"], (R, nx), f64)
    check_entry_tensor("plan", sd["plan"], (R, N, nu), f64)
    check_entry_tensor("last_active", sd["last_active"], (R, m), torch.bool)
    if not isinstance(sd["envs"], list) or len(sd["envs"]) != R or not all(isinstance(e, dict) for e in sd["envs"]):
        raise entry_error("envs", f"must be a list of {R} dicts (each plant's get_state())")
    if not isinstance(sd["explore_rng"], list) or len(sd["explore_rng"]) != R:
        raise entry_error("explore_rng", f"must be a list of {R} generator states")
    for k, st in enumerate(sd["explore_rng"]):
        _check_rng_state(f"explore_rng[{k}]", st)
    _check_rng_state("fault_rng", sd["fault_rng"])
    check_entry_tensor("torch_rng", sd["torch_rng"], tuple(torch.get_rng_state().shape), torch.uint8)
    ReplayBuffer.check_state(sd["buffer"], R, B, nx, nu, m, t=t, horizon=N if "model" in sd else None)
    if "model" in sd:
        ModelWindow.check_state(sd["pem"], R, nx, nu, config.pem_memory)
    else:
        PEMWindow.check_state(sd["pem"], R, nx, nu)
    _check_counters(sd, R, t)
    SafetyGuard.check_state(sd["guard"], R, p)
    Recorder.check_state(sd["records"], R, nx, nu, t=t)


def load_error_text(exc: Exception) -> str:
    """The part of a ``torch.load`` error that says what is wrong with the file (its boilerplate about
    ``weights_only=False``, which would run the file's code, left out)."""
    text = str(exc)
    m = re.search(r"unsupported GLOBAL (\S+)", text) or re.search(r"Unsupported global: GLOBAL (\S+)", text)
    if m:
        return (f"it holds a pickled reference to {m.group(1)}, which would run code when loaded; "
                f"refused without running it (a checkpoint holds tensors and plain data only)")
    keep = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.strip().startswith(
        ("Weights only load failed", "Please file an issue", "Check the documentation", "Re-running"))]
    detail = " ".join(keep)[:200] or "no detail"
    detail = detail.replace("WeightsUnpickler error: ", "")
    return f"damaged, truncated or not a torch file ({type(exc).__name__}: {detail})"


def load_checkpoint(path: str) -> Dict[str, object]:
    """Read a checkpoint written by :meth:`Trainer.save_checkpoint`; never runs code from the file.

    The file is read with ``torch.load(weights_only=True)`` (tensors and plain Python data only: a
    pickled object that would run code is refused, not run), then validated by
    :func:`check_checkpoint`. Raises ValueError (one line, naming the path) for a missing, empty,
    truncated, damaged, foreign or malicious file; a folder means its ``trainer.pt``.
    """
    if os.path.isdir(path):
        path = os.path.join(path, "trainer.pt")
    if not os.path.isfile(path):
        raise ValueError(f"no checkpoint at {path!r} (expected a file written by Trainer.save_checkpoint)")
    try:
        size = os.path.getsize(path)
    except OSError as exc:
        raise ValueError(f"cannot read the checkpoint {path!r}: {exc.strerror or exc}") from None
    if size == 0:
        raise ValueError(f"{path!r} is an empty file, not a trainer checkpoint")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sd = torch.load(path, weights_only=True, map_location="cpu")
    except OSError as exc:
        if exc.errno in (errno.EACCES, errno.EPERM, errno.ENOENT, errno.EISDIR, errno.EIO):
            raise ValueError(f"cannot read the checkpoint {path!r}: {exc.strerror or exc}") from None
        raise ValueError(f"{path!r} is not a readable trainer checkpoint: damaged, truncated or not a torch file "
                         f"(the reader: {exc.strerror or exc})") from None
    except Exception as exc:  # the unpickler's errors vary by damage: all mean "not a checkpoint"
        raise ValueError(f"{path!r} is not a readable trainer checkpoint: {load_error_text(exc)}") from None
    try:
        check_checkpoint(sd)
    except ValueError as exc:
        raise ValueError(f"{path!r} is not a valid trainer checkpoint: it {exc}") from None
    return sd
