"""Training one shard of a study (in this process, a worker process or a Ray task), and the local
worker processes that train all shards at once."""
from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import queue as queue_mod
import signal
import sys
import threading
import time
import traceback
from typing import Callable, Dict

import numpy as np
import torch

from experiments.cases import get_case
from experiments.study.checkpoints import STUDY_FORMAT, checkpoint_path, write_manifest
from experiments.study.cli import StudyError, os_error_text, quiet_thread_errors
from experiments.study.outdir import remove_temp_files
from experiments.study.report import run_hparams, summary_rows
from experiments.study.shards import ShardJob, register_extensions
from torch_rlmpc.learning.trainer import Trainer


ONE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
"""The environment of every shard's process on either engine: one BLAS/OpenMP thread, as one torch
thread. Results depend on it in the last digits (a BLAS reduction over 2 threads rounds differently),
so both engines pin it."""


@contextlib.contextmanager
def one_thread_env():
    """``os.environ`` holds ONE_THREAD_ENV inside the block (for the worker processes started there)."""
    before = {k: os.environ.get(k) for k in ONE_THREAD_ENV}
    os.environ.update(ONE_THREAD_ENV)
    try:
        yield
    finally:
        for k, v in before.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def train_shard(job: ShardJob, on_step=None, on_checkpoint=None):
    """Advance one shard of the study's runs to ``job.config.steps``; returns its History.

    Runs in a worker process (or in-process for one shard); ``on_step(t)`` reports the steps done,
    for the progress bar; ``on_checkpoint(t, path)`` each checkpoint written.
    """
    shard, shards, runs, config, out = job.shard, job.shards, job.runs, job.config, job.out
    if job.threads:
        torch.set_num_threads(job.threads)
    register_extensions(job.extensions)
    case = get_case(job.case)
    theta = torch.stack([case.initial_theta(r.scenario) for r in runs])
    trainer = Trainer(case.learner, theta, [case.make_env(job.x0) for _ in runs], [r.strategy for r in runs],
                      [r.seed for r in runs], config, logdirs=job.logdirs, true_model=case.true_model,
                      backend=case.backend if config.backend == "active" else None)
    try:
        if job.checkpoint is not None:
            trainer.load_state_dict(job.checkpoint)
        study = {"format": STUDY_FORMAT, "case": job.case, "x0": [float(v) for v in job.x0],
                 "runs": [[r.scenario, r.strategy, r.seed] for r in runs], "shard": shard, "shards": shards}

        def after_step(tr):
            if on_step is not None:
                on_step(tr.t)
            if job.checkpoint_every and tr.t % job.checkpoint_every == 0:
                path = tr.save_checkpoint(checkpoint_path(out, tr.t, shard, shards), extra={"study": study})
                if on_checkpoint is not None:
                    on_checkpoint(tr.t, path)

        history = trainer.run(callback=after_step)
        rows = summary_rows(runs, history, case.divergence_cost)
        finals = {k: np.array([r[k] for r in rows], dtype=float)
                  for k in ("final_cost_ma100", "final_param_error", "final_td_ma100")}
        trainer.loggers.hparams(run_hparams(config, runs, job.case), finals, step=trainer.t)
    finally:
        trainer.close()
    return history


def _die_with_parent(parent_pid: int) -> None:
    """Make this worker exit when the study's process dies: the kernel's parent-death signal on Linux
    (SIGTERM, prctl PR_SET_PDEATHSIG), and a watchdog thread that sees the parent change anywhere and
    sends SIGTERM again every 0.5 s (a SIGTERM that lands in a finaliser is swallowed there). SIGTERM
    raises SystemExit, which cleans up (a checkpoint being written is removed) and exits; the
    watchdog exits hard 3 s after the parent died if that did not happen."""

    def on_term(signum, frame):
        raise SystemExit(143)
    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C goes to the parent, which stops the workers
    if sys.platform.startswith("linux"):
        try:
            import ctypes
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, int(signal.SIGTERM), 0, 0, 0)     # PR_SET_PDEATHSIG = 1
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:      # the parent died before the line above
        os._exit(143)

    def watch():
        while os.getppid() == parent_pid:
            time.sleep(0.5)
        for _ in range(6):
            try:
                os.kill(os.getpid(), signal.SIGTERM)
            except OSError:
                pass
            time.sleep(0.5)
        os._exit(143)
    threading.Thread(target=watch, daemon=True, name="parent-watchdog").start()


def _worker_main(queue, parent_pid, job: ShardJob, counter):
    """A worker process: train one shard and report to the parent through ``queue`` as messages
    ``("checkpoint", shard, t)``, ``("done", shard, history)`` or ``("error", shard, one_line_or_traceback)``;
    ``counter`` (a shared integer) holds the steps done."""
    shard = job.shard
    _die_with_parent(parent_pid)
    quiet_thread_errors()

    def on_step(t):
        counter.value = t
    try:
        hist = train_shard(job, on_step=on_step, on_checkpoint=lambda t, path: queue.put(("checkpoint", shard, t)))
        queue.put(("done", shard, hist))
    except SystemExit:
        os._exit(143)
    except OSError as exc:
        queue.put(("error", shard, os_error_text(exc, job.out)))
    except ValueError as exc:
        queue.put(("error", shard, str(exc)))
    except BaseException:  # a bug: the parent shows its traceback
        queue.put(("error", shard, "study worker failed:\n" + traceback.format_exc()))


def train_in_workers(shards: int, job: Callable[[int], ShardJob], counters_start: int, bar, out: str,
                     checkpoint_every: int) -> list:
    """Train the shards in worker processes; the parent writes each step's manifest once every shard
    has written its file, and stops the workers on any failure or interrupt. Returns the histories."""
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    counters = [ctx.Value("i", counters_start) for _ in range(shards)]
    procs = [ctx.Process(target=_worker_main, args=(q, os.getpid(), job(i), counters[i]), daemon=True,
                         name=f"study-shard-{i}") for i in range(shards)]
    results: Dict[int, object] = {}
    written: Dict[int, set] = {}
    exited_at: Dict[int, float] = {}
    try:
        with one_thread_env():       # the workers' BLAS threads, as the Ray engine's tasks
            for pr in procs:
                pr.start()
        while len(results) < shards:
            kind = None
            try:
                kind, i, payload = q.get(timeout=0.5)
            except queue_mod.Empty:
                pass
            for k, pr in enumerate(procs):
                if k in results or pr.exitcode is None:
                    continue
                # a worker that exits normally has sent its result or its error before; one killed
                # (or stopped by SIGTERM) has not
                exited_at.setdefault(k, time.monotonic())
                if pr.exitcode != 0 or time.monotonic() - exited_at[k] > 10.0:
                    if kind in ("done", "error") and i == k:
                        break
                    raise StudyError(f"study worker {k} died without a result (exit code {pr.exitcode})")
            if kind == "done":
                results[i] = payload
            elif kind == "error":
                raise StudyError(payload)
            elif kind == "checkpoint":
                written.setdefault(payload, set()).add(i)
                if len(written[payload]) == shards:
                    write_manifest(os.path.dirname(checkpoint_path(out, payload, 0, shards)), payload, shards)
                    del written[payload]
            bar.update(min(c.value for c in counters) - bar.n)
        for pr in procs:
            pr.join(timeout=30)
    finally:
        for pr in procs:
            if pr.is_alive():
                pr.terminate()
        for pr in procs:
            if pr.pid is not None:
                pr.join(timeout=10)
                if pr.is_alive():
                    pr.kill()
                    pr.join(timeout=5)
        q.close()
        q.cancel_join_thread()
        # a worker killed while writing its checkpoint leaves its temporary file: never a checkpoint
        remove_temp_files(os.path.join(out, "checkpoints"))
    return [results[i] for i in range(shards)]
