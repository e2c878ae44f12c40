"""How a study's runs are dealt to shards, what one shard's job is, and how the shards' histories
are merged back into the study's order."""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import numpy as np

from experiments.cases import RunSpec
from torch_rlmpc.learning.combine import BUILTIN_STRATEGIES, STRATEGIES, Strategy, register_strategy
from torch_rlmpc.learning.history import History
from torch_rlmpc.solvers.registry import BACKENDS, BUILTIN_BACKENDS, register_backend
from torch_rlmpc.learning.trainer import TrainerConfig


@dataclass(frozen=True)
class ShardJob:
    """What one shard of a study trains (a worker process or a Ray task receives it pickled)."""

    shard: int                       # this shard's index
    shards: int                      # the study's number of shards
    case: str                        # the case study's name (experiments.cases)
    x0: Tuple[float, ...]            # every run's start state
    runs: List[RunSpec]              # this shard's runs
    config: TrainerConfig
    logdirs: List[str]               # one TensorBoard folder per run
    checkpoint_every: int            # 0: never
    out: str                         # the study's folder
    checkpoint: Optional[dict] = None  # this shard's loaded checkpoint, to continue from
    threads: int = 0                 # torch threads to set (0: leave as is)
    extensions: tuple = ()           # the strategies and backend of a script's own that the runs use


def extensions(strategies: Sequence[str], backend: str) -> tuple:
    """The registry entries that runs of ``strategies`` on ``backend`` need beyond the built-in ones (a
    script's own :class:`~torch_rlmpc.learning.combine.Strategy` objects and backend class). They travel
    with a :class:`ShardJob` (pickled by reference: a worker process imports the module that defines
    them) and :func:`register_extensions` registers them where the shard runs."""
    own = tuple(STRATEGIES[n] for n in dict.fromkeys(strategies) if n not in BUILTIN_STRATEGIES)
    return own + ((BACKENDS[backend],) if backend not in BUILTIN_BACKENDS else ())


def register_extensions(items: tuple) -> None:
    """Register what :func:`extensions` gave, in this process (again: no change)."""
    for item in items:
        if isinstance(item, Strategy):
            register_strategy(item.name, item.fn, item.options, replace=True)
        else:
            register_backend(item, replace=True)


def shard_bounds(n_runs: int, workers: int) -> List[List[int]]:
    """The run indices of each worker, dealt round-robin (run k to worker k mod workers), so that
    every worker gets a similar mix of scenarios and strategies (the slowest worker sets the pace)."""
    workers = max(1, min(workers, n_runs))
    return [list(range(i, n_runs, workers)) for i in range(workers)]


def merge_histories(parts, bounds=None):
    """One History from the shards' histories; ``bounds`` (each shard's run indices) puts the runs
    back in their original order (default: the shards' order)."""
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
