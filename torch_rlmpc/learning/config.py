"""TrainerConfig: the hyperparameters of the online loop, and their validation.

Every field is checked when a config is made (and again when a :class:`~torch_rlmpc.learning.trainer.Trainer`
or :func:`~torch_rlmpc.learning.learn.learn` takes it, so a field changed after construction is caught too):
a bad value raises ``ValueError`` naming the field, its valid range and the value given, whatever its
type (a string for a number, None, NaN, a bool for an integer). Integers may be Python or numpy
integers, reals any real number (ints included); they are stored as ``int`` / ``float`` (plain data,
for checkpoints). The limits that need the problem or the run count are checked where those are
known, by :meth:`TrainerConfig.check_for` and the trainer: the guard box's size against nx,
``steps <= 2**31 - 1`` (:data:`~torch_rlmpc.validation.MAX_STEPS`), ``seed >= 0``, the records' memory of
``steps x runs``, the memory of an update's ``runs x batch_size`` solves, and ``seed + runs`` in range.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields as _fields
from typing import Dict, Optional, Tuple

import numpy as np
import torch

from torch_rlmpc.learning.bounds import normalise_bounds
from torch_rlmpc.learning.combine import check_options
from torch_rlmpc.solvers.registry import BACKENDS
from torch_rlmpc.validation import MAX_STEPS, describe

EXPLORATION_KINDS = ("none", "gaussian", "uniform")
SAFEGUARDS = ("consistent", "none")
"""The step safeguards: ``consistent`` (a model step may not make the model inconsistent with the data,
:mod:`torch_rlmpc.learning.consistency`) and ``none`` (the strategies' steps as the paper prints them,
with only the trust regions and the rollback guard)."""
PEM_DATA = ("window", "batch")
MAX_SEED = 2 ** 63 - 1
"""The largest seed :class:`~torch_rlmpc.learning.trainer.Trainer` and :func:`~torch_rlmpc.learning.learn.learn` take."""


@dataclass
class TrainerConfig:
    """Hyperparameters of the online learning loop (one line of help each)."""

    steps: int = 3000
    """Number of closed-loop steps of every run."""
    alpha: float = 0.05
    """Step length of the RL (Q-learning) Gauss-Newton step dQ."""
    beta: float = 0.2
    """Step length of the SYSID (PEM) Gauss-Newton step df."""
    lambda_q: float = 100.0
    """Regulariser lambda_Q of the RL Gauss-Newton Hessian J_Q^T J_Q."""
    lambda_f: float = 0.01
    """Regulariser lambda_f of the PEM Gauss-Newton Hessian J_f^T J_f."""
    batch_size: int = 10
    """Transitions in each update's batch (the most recent ones)."""
    pem_data: str = "window"
    """Data of the PEM step: window (every transition so far, exponentially forgotten with memory
    pem_memory; see pem.py) or batch (the RL update's batch, the paper's setting)."""
    pem_memory: float = 2000.0
    """PEM window: effective number of transitions remembered (forgetting factor 1 - 1/pem_memory; inf: none)."""
    update_every: int = 5
    """Update period in steps."""
    exploration: str = "none"
    """Exploration noise on the policy's action: none, gaussian or uniform (actions are clipped to the bounds)."""
    exploration_scale: float = 0.0
    """Standard deviation (gaussian) or half-width (uniform) of the exploration noise."""
    max_step_norm: float = 0.5
    """Trust region: a total parameter step longer than this is scaled down to it (inf disables)."""
    max_model_step_norm: float = 0.05
    """Trust region of the model part: the (A, B, b) entries of a step are scaled to at most this norm first."""
    safeguard: str = "consistent"
    """Step safeguard: consistent (the model part of every step's RL part, alpha dQ, is shortened so
    that the model stays consistent with the PEM window's data, SYSID's part is taken whole, see
    consistency.py; and a rollback target's cost is measured for itself, see guard.py) or none (the
    paper's steps as printed)."""
    consistency_tol: float = 1.0
    """Safeguard consistent: a step's RL part may raise the window's PEM loss to at most
    (1 + consistency_tol) times the least-squares fit's (a model above that may not be moved further
    out by RL)."""
    bounds: Optional[Dict[str, Tuple[Optional[float], Optional[float]]]] = None
    """Parameter bounds by name or entry, e.g. {"B": (0.0, None)}: every strategy's step is the bounded
    step (a box QP in the Gauss-Newton metric; see boxqp.py); None: no bounds."""
    guard_low: Optional[Tuple[float, ...]] = None
    """Safety rollback: lower corner of the safety box of the state (None: the envs' safety_box, if any)."""
    guard_high: Optional[Tuple[float, ...]] = None
    """Safety rollback: upper corner of the safety box (None: the envs' safety_box; all corners infinite: no box)."""
    guard_window: int = 500
    """Safety rollback: a theta is certified after a window of this many steps inside the box; after a
    rollback the run does not learn for half a window."""
    guard_cost_factor: float = 3.0
    """Safety rollback: also roll back when the last 100 steps' mean stage cost exceeds this factor
    times the mean cost of the best certified window (inf disables this trigger; 3 catches runs whose
    learned cost drifts, e.g. the paper's poor parallel runs stuck near 1.0, which 5 let through)."""
    guard_shrink: float = 0.5
    """Safety rollback: factor applied to the run's step lengths (alpha and beta) at each rollback."""
    null_rtol: float = 1e-6
    """Nullspace / hierarchical strategies: relative singular value tolerance of null(J_Q)."""
    hier_lambda: float = 1.0
    """Hierarchical strategy: regulariser of the PEM Hessian restricted to null(J_Q) (see combine.py)."""
    svd_k: int = -1
    """Singular-value strategy: number of smallest singular directions kept (-1: use svd_rtol)."""
    svd_rtol: float = 1e-2
    """Singular-value strategy: keep directions with singular value of J_Q^T J_Q below svd_rtol x the largest."""
    extra_options: Optional[Dict[str, object]] = None
    """Values of the options of registered strategies that have no field here, by option name
    (see torch_rlmpc.register_strategy; None: their declared defaults)."""
    seed: int = 0
    """Base seed: run k of a study uses seed + k for its plant and exploration."""
    backend: str = "active"
    """QP backend (a key of torch_rlmpc.BACKENDS): active (exact active set, warm-started from the
    previous solves; the fastest here), ipm (batched structured interior point), qpth, daqp."""
    log_every: int = 10
    """TensorBoard logging period in steps."""
    fault_rate: float = 0.0
    """Fault drill: probability that any one solve is declared failed on purpose (0 disables)."""
    device: str = "cpu"
    """Torch device for the solves (cpu, or cuda when present)."""

    def __post_init__(self):
        self.validate()

    def validate(self) -> "TrainerConfig":
        """Check (and normalise to int / float) every field; raises ValueError naming the first bad one.
        Returns self."""
        def integer(name, low, high=None):
            v = getattr(self, name)
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) or v < low or (
                    high is not None and v > high):
                rng = f">= {low}" if high is None else f"in [{low}, {high}]"
                raise ValueError(f"{name} must be an integer {rng}, got {describe(v)}")
            setattr(self, name, int(v))

        def real(name, low=-math.inf, high=math.inf, low_open=False, high_open=False, finite=True, why=""):
            v = getattr(self, name)
            ok = not isinstance(v, (bool, np.bool_)) and isinstance(v, (int, float, np.integer, np.floating))
            x = float(v) if ok else math.nan
            ok = ok and not math.isnan(x) and (math.isfinite(x) or not finite)
            ok = ok and (x > low if low_open else x >= low) and (x < high if high_open else x <= high)
            if not ok:
                rng = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
                kind = "a finite number" if finite else "a number (inf allowed)"
                raise ValueError(f"{name} must be {kind} in {rng}{why}, got {describe(v)}")
            setattr(self, name, x)

        def choice(name, options):
            v = getattr(self, name)
            if not isinstance(v, str) or v not in options:
                raise ValueError(f"{name} must be one of {list(options)}, got {describe(v)}")

        integer("steps", 1)
        real("alpha", 0.0)
        real("beta", 0.0)
        for name in ("lambda_q", "lambda_f"):
            real(name, 0.0, low_open=True, why=" (it keeps the Gauss-Newton Hessian invertible)")
        integer("batch_size", 1)
        choice("pem_data", PEM_DATA)
        real("pem_memory", 1.0, finite=False, why=" transitions (inf: no forgetting)")
        integer("update_every", 1)
        choice("exploration", EXPLORATION_KINDS)
        real("exploration_scale", 0.0)
        for name in ("max_step_norm", "max_model_step_norm"):
            real(name, 0.0, low_open=True, finite=False, why=" (inf disables the cap)")
        choice("safeguard", SAFEGUARDS)
        real("consistency_tol", 0.0)
        self.bounds = normalise_bounds(self.bounds) or None
        self._validate_guard_box()
        integer("guard_window", 1)
        real("guard_cost_factor", 1.0, low_open=True, finite=False, why=" (inf disables it)")
        real("guard_shrink", 0.0, 1.0, low_open=True)
        real("null_rtol", 0.0, low_open=True)
        real("hier_lambda", 0.0, low_open=True)
        integer("svd_k", -1)
        real("svd_rtol", 0.0, low_open=True)
        self._validate_extra_options()
        integer("seed", -(2 ** 63))         # its sign is checked by check_for (the CLIs word their own check)
        if not isinstance(self.backend, str) or self.backend not in BACKENDS:
            raise ValueError(f"backend must be the name of a QP backend; valid backends: {sorted(BACKENDS)}, "
                             f"got {describe(self.backend)}")
        integer("log_every", 1)
        real("fault_rate", 0.0, 1.0, high_open=True)
        self._validate_device()
        return self

    def _validate_guard_box(self) -> None:
        if (self.guard_low is None) != (self.guard_high is None):
            raise ValueError("guard_low and guard_high must be given together (or both None)")
        if self.guard_low is None:
            return
        corners = []
        for name in ("guard_low", "guard_high"):
            v = getattr(self, name)
            if isinstance(v, (str, bytes)) or not hasattr(v, "__iter__"):
                raise ValueError(f"{name} must be a sequence of numbers (+-inf allowed), got {describe(v)}")
            vals = list(v)
            if not vals or not all(not isinstance(a, (bool, np.bool_)) and isinstance(a, (int, float, np.integer, np.floating))
                                   and not math.isnan(float(a)) for a in vals):
                raise ValueError(f"{name} must be a non-empty sequence of real numbers, not NaN (+-inf allowed), "
                                 f"got {describe(v)}")
            corners.append(tuple(float(a) for a in vals))
        lo, hi = corners
        if len(lo) != len(hi) or any(a >= b for a, b in zip(lo, hi)):
            raise ValueError(f"guard_low and guard_high must be numbers of equal count with guard_low < guard_high "
                             f"(+-inf allowed), got {self.guard_low!r}, {self.guard_high!r}")
        self.guard_low, self.guard_high = lo, hi

    def _validate_extra_options(self) -> None:
        if self.extra_options is None:
            return
        if not isinstance(self.extra_options, dict):
            raise ValueError(f"extra_options must be a dict of option name -> value, or None, got "
                             f"{describe(self.extra_options)}")
        own = sorted(set(self.extra_options) & set(CONFIG_FIELDS))
        if own:
            raise ValueError(f"extra_options: {own[0]!r} is a TrainerConfig field; set it there")
        check_options(self.extra_options)
        for k, v in self.extra_options.items():
            if not isinstance(v, (type(None), bool, int, float, str)):
                raise ValueError(f"extra_options[{k!r}] must be None, a bool, int, float or str, got {describe(v)}")

    def _validate_device(self) -> None:
        if not isinstance(self.device, (str, torch.device)):
            raise ValueError(f"device must be 'cpu' or 'cuda[:k]', got {describe(self.device)}")
        try:
            dev = torch.device(self.device)
        except (RuntimeError, TypeError, ValueError):
            raise ValueError(f"device must be 'cpu' or 'cuda[:k]', got {self.device!r}") from None
        if dev.type not in ("cpu", "cuda"):
            raise ValueError(f"device must be 'cpu' or 'cuda[:k]' (the library computes on the CPU, or on CUDA "
                             f"when present), got {self.device!r}")
        if dev.type == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"device {self.device!r} was asked for but torch sees no CUDA device; use 'cpu'")
        self.device = str(self.device)

    def check_for(self, nx: int) -> "TrainerConfig":
        """:meth:`validate`, ``steps <= 2**31 - 1``, ``seed >= 0``, and the guard box against the problem's state size ``nx``."""
        self.validate()
        if self.steps > MAX_STEPS:
            raise ValueError(f"steps must be an integer in [1, {MAX_STEPS}], got {self.steps}")
        if not 0 <= self.seed <= MAX_SEED:
            raise ValueError(f"seed must be an integer in [0, {MAX_SEED}] (numpy and gymnasium seeds are non-negative), "
                             f"got {self.seed}")
        if self.guard_low is not None and len(self.guard_low) != nx:
            raise ValueError(f"guard_low and guard_high must hold {nx} numbers each (the problem's nx), "
                             f"got {len(self.guard_low)}")
        return self

    def strategy_options(self) -> Dict[str, object]:
        """The strategies' options: the fields above, then :attr:`extra_options`."""
        return {"null_rtol": self.null_rtol, "svd_k": None if self.svd_k < 0 else int(self.svd_k),
                "svd_rtol": self.svd_rtol, "hier_lambda": self.hier_lambda, **(self.extra_options or {})}


CONFIG_FIELDS = tuple(f.name for f in _fields(TrainerConfig))
