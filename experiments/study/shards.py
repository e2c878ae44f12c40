"""How a study's runs are dealt to shards, what one shard's job is, and how the shards' histories
are merged back into the study's order."""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Tuple

import numpy as np

from experiments.cases import RunSpec
from torch_rlmpc.learning.history import History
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
