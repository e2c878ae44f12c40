"""Running a study: its runs dealt into shards, trained on an engine, merged, and written."""
from __future__ import annotations

import os
import sys
import time

from tqdm import tqdm

from experiments.cases import RunSpec, get_case
from experiments.study.checkpoints import write_manifest
from experiments.study.cli import quiet_thread_errors
from experiments.study.engines import LocalEngine
from experiments.study.report import write_results
from experiments.study.shards import ShardJob, extensions, merge_histories, shard_bounds
from experiments.study.training import train_shard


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
    Worker processes exit when this process dies. ``engine`` (``experiments.study.engines``, entered;
    default: local worker processes) runs the shards, e.g. as Ray tasks. Raises OSError for a file
    that cannot be written and :class:`StudyError` when a worker fails. ``hparams_experiment``: see
    :func:`write_results` (a sweep of several studies writes one for all of them instead).
    """
    case = get_case(problem)
    x0 = tuple(case.x0 if x0 is None else x0)
    if checkpoint is not None:
        n_total = sum(len(ck["study"]["runs"]) for ck in checkpoint)
        bounds = shard_bounds(n_total, len(checkpoint))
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
        bounds = shard_bounds(len(runs), workers)
        t_start = 0
    logdirs = [os.path.join(out, r.scenario, r.strategy, f"seed{r.seed}") for r in runs]
    os.makedirs(out, exist_ok=True)
    shards = len(bounds)
    quiet_thread_errors()
    t0 = time.perf_counter()
    bar = tqdm(total=config.steps, initial=t_start, desc=f"{len(runs)} runs", unit="step", disable=not progress,
               file=sys.stderr)

    def job(i) -> ShardJob:
        b = bounds[i]
        return ShardJob(shard=i, shards=shards, case=problem, x0=x0, runs=[runs[k] for k in b], config=config,
                        logdirs=[logdirs[k] for k in b], checkpoint_every=checkpoint_every, out=out,
                        checkpoint=None if checkpoint is None else checkpoint[i], threads=1 if shards > 1 else 0,
                        extensions=extensions([runs[k].strategy for k in b], config.backend))

    if engine is None:
        engine = LocalEngine()
    try:
        if shards == 1 and engine.in_process_single_shard:
            def on_checkpoint(t, path):
                write_manifest(os.path.dirname(path), t, 1)
            parts = [train_shard(job(0), on_step=lambda t: bar.update(t - bar.n), on_checkpoint=on_checkpoint)]
        else:
            parts = engine.train(shards, job, t_start, bar, out, checkpoint_every)
        history = merge_histories(parts, bounds)
        bar.update(config.steps - bar.n)
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    rows = write_results(out, runs, history, case, config, scenarios, strategies, seeds, extra_header,
                         hparams_experiment)
    return rows, history, wall
