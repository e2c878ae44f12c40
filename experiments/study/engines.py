"""Where a study's shards are trained: local worker processes, or Ray tasks (one task per shard).

Both engines train the same shards with the same code (``experiments.study.training.train_shard``, one
torch thread per shard), so a study's results are the same on either for the same ``--workers``.
The tasks of the Ray engine write their TensorBoard runs and checkpoints straight into the study's
folder, which therefore has to be on a filesystem that every node of the cluster sees at the same
path; the driver (the process that runs the study) writes each checkpoint step's manifest once every
shard has written that step, and every other output once all shards are done.

    engine = make_engine("ray", address="10.0.0.5:6379")   # or make_engine("local")
    with engine:                                           # connects (ray.init), then disconnects
        run_study(..., engine=engine)
"""
from __future__ import annotations

import os
import socket
import tempfile
import time
import traceback
from typing import Callable, Dict, List, Optional

from experiments.study.checkpoints import checkpoint_path, write_manifest
from experiments.study.cli import StudyError, default_workers, os_error_text, quiet_thread_errors
from experiments.study.outdir import remove_temp_files
from experiments.study.shards import ShardJob
from experiments.study.training import ONE_THREAD_ENV, train_in_workers, train_shard


RAY_INSTALL = 'pip install -e ".[ray]"'


CONNECT_TIMEOUT_S = 5.0
"""How long the Ray engine waits for a TCP answer from --ray-address before it gives up."""


def add_engine_arguments(parser) -> None:
    """The ``--engine`` and ``--ray-address`` options of the study commands."""
    parser.add_argument("--engine", default="local", help=f"where the shards run, of: {','.join(ENGINES)} (ray: "
                        f"one Ray task per shard; needs {RAY_INSTALL})")
    parser.add_argument("--ray-address", default=None, metavar="HOST:PORT",
                        help="the head of a running Ray cluster (ray start --head; port 6379 by default), or "
                             "'auto' for the one `ray start` started on this machine; default: a new local "
                             "Ray instance on 127.0.0.1 for this study only. The study folder must be on a "
                             "filesystem that all nodes see at the same path")


def engine_from_args(args) -> "Engine":
    """The engine the parsed options ask for, checked (raises ValueError with one line): a known
    name, Ray importable, and the address answering; nothing is started yet."""
    name = args.engine
    if name not in ENGINES:
        raise ValueError(f"unknown --engine {name!r}; valid engines: {','.join(ENGINES)}")
    if name != "ray" and args.ray_address is not None:
        raise ValueError(f"--ray-address is for --engine ray (got --engine {name})")
    if name == "ray":   # a local Ray instance gets one CPU per shard, as the local engine one process
        engine = make_engine(name, address=args.ray_address,
                             num_cpus=getattr(args, "workers", None) if args.ray_address is None else None)
    else:
        engine = make_engine(name)
    engine.check()
    return engine


def make_engine(name: str, **options) -> "Engine":
    if name not in ENGINES:
        raise ValueError(f"unknown engine {name!r}; valid engines: {','.join(ENGINES)}")
    return ENGINES[name](**options)


class Engine:
    """Trains a study's shards; a context manager that holds whatever the engine needs (a cluster
    connection) for one or more studies."""
    name = ""
    in_process_single_shard = False
    """Whether a study of one shard runs in the calling process (no worker at all)."""

    def check(self) -> None:
        """Raise ValueError (one line) if the engine cannot run here; starts nothing."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def train(self, shards: int, job: Callable[[int], ShardJob], t_start: int, bar, out: str,
              checkpoint_every: int) -> list:
        """Train every shard; ``job(i)`` is shard i's :class:`ShardJob` (what ``train_shard`` takes). Returns the shards' histories in shard order; raises StudyError when a shard fails."""
        raise NotImplementedError


class LocalEngine(Engine):
    """One spawned worker process per shard on this machine (the default)."""
    name = "local"
    in_process_single_shard = True

    def train(self, shards, job, t_start, bar, out, checkpoint_every):
        return train_in_workers(shards, job, t_start, bar, out, checkpoint_every)


class RayEngine(Engine):
    """One Ray task per shard (``num_cpus=1`` each) on a Ray cluster at ``address`` (host:port or
    'auto'), or on a local Ray instance bound to 127.0.0.1 that lives as long as the engine's
    ``with`` block (``address=None``). A Ray session already initialised in this process (e.g. by
    a test) is used as it is and left running."""
    name = "ray"

    def __init__(self, address: Optional[str] = None, num_cpus: Optional[int] = None):
        self.address = address
        self.num_cpus = num_cpus
        self._started = False

    def check(self) -> None:
        hostport = None if self.address in (None, "auto") else _parse_address(self.address)
        _import_ray()
        if hostport is not None:
            _check_reachable(self.address, *hostport)

    def __enter__(self):
        ray = _import_ray()
        if ray.is_initialized():
            return self
        kwargs = dict(include_dashboard=False, log_to_driver=True, logging_level="warning")
        try:
            if self.address is None:
                ray.init(address="local", _node_ip_address="127.0.0.1",
                         num_cpus=self.num_cpus or default_workers(), **kwargs)
            else:
                ray.init(address=self.address, **kwargs)
        except Exception as exc:   # ConnectionError, RuntimeError, ValueError: Ray's own reasons
            where = f"the Ray cluster at {self.address!r}" if self.address else "a local Ray instance"
            raise StudyError(f"could not start or connect to {where}: {_one_line(exc)}") from None
        self._started = True
        return self

    def __exit__(self, *exc):
        if self._started:
            _import_ray().shutdown()
            self._started = False
        return False

    def train(self, shards, job, t_start, bar, out, checkpoint_every):
        ray = _import_ray()
        progress = ray.remote(num_cpus=0)(_Progress).remote(shards, t_start)
        task = ray.remote(num_cpus=1, max_retries=0, runtime_env={"env_vars": ONE_THREAD_ENV})(_ray_shard)
        # a file the tasks must see: the study folder is shared with their nodes
        fd, token = tempfile.mkstemp(prefix=".tmp-ray-", dir=out)
        os.close(fd)
        refs = {task.options(name=f"study-shard-{i}").remote(progress, i, job(i), os.path.basename(token)): i
                for i in range(shards)}
        results: Dict[int, object] = {}
        written: Dict[int, set] = {}

        def poll():
            steps, events = ray.get(progress.poll.remote())
            for i, t in events:
                written.setdefault(t, set()).add(i)
                if len(written[t]) == shards:
                    write_manifest(os.path.dirname(checkpoint_path(out, t, 0, shards)), t, shards)
                    del written[t]
            bar.update(min(steps) - bar.n)
        try:
            while refs:
                ready, _ = ray.wait(list(refs), num_returns=1, timeout=0.5)
                for ref in ready:
                    i = refs.pop(ref)
                    try:
                        kind, payload = ray.get(ref)
                    except ray.exceptions.RayError as exc:
                        raise StudyError(f"the Ray task of shard {i} failed: {_one_line(exc)}") from None
                    if kind == "error":
                        raise StudyError(payload)
                    results[i] = payload
                poll()
        finally:
            for ref in refs:
                ray.cancel(ref, force=True)
            ray.kill(progress)
            os.unlink(token)
            # a task stopped while writing its checkpoint leaves its temporary file: never a checkpoint
            remove_temp_files(os.path.join(out, "checkpoints"))
        return [results[i] for i in range(shards)]


class _Progress:
    """A Ray actor: the steps each shard has done and the checkpoints written since the last poll."""

    def __init__(self, shards: int, t_start: int):
        self.steps = [t_start] * shards
        self.events: List[tuple] = []

    def step(self, shard: int, t: int) -> None:
        self.steps[shard] = max(self.steps[shard], t)

    def checkpoint(self, shard: int, t: int) -> None:
        self.events.append((shard, t))

    def poll(self):
        events, self.events = self.events, []
        return list(self.steps), events


def _ray_shard(progress, shard: int, job: ShardJob, token: str):
    """A Ray task: train one shard (``train_shard(job)``) in the study's folder; returns
    ``("done", history)`` or ``("error", one_line_or_traceback)``, as the local workers report.
    ``token`` is a file the driver made in the study folder (seen: the folder is shared)."""
    import ray
    quiet_thread_errors()
    out = job.out
    if not os.path.isfile(os.path.join(out, token)):
        return ("error", f"the study folder {out!r} is not visible on the Ray node {socket.gethostname()}: "
                         f"--engine ray needs --out on a filesystem that every node sees at the same path")
    last = [0.0]

    def on_step(t):
        now = time.monotonic()
        if now - last[0] >= 0.5:
            last[0] = now
            progress.step.remote(shard, t)
    try:
        hist = train_shard(job, on_step=on_step, on_checkpoint=lambda t, path: progress.checkpoint.remote(shard, t))
        # a call that waits: the actor has then handled every report of this task (calls from one
        # caller are handled in order), so the driver sees the last checkpoints before the result
        ray.get(progress.step.remote(shard, job.config.steps))
        return ("done", hist)
    except OSError as exc:
        return ("error", os_error_text(exc, out))
    except ValueError as exc:
        return ("error", str(exc))
    except Exception:   # a bug: the driver shows its traceback
        return ("error", f"study shard {shard} failed:\n" + traceback.format_exc())


def _import_ray():
    try:
        import ray
    except ImportError:
        raise ValueError(f"--engine ray needs Ray, which is not installed here: {RAY_INSTALL}") from None
    return ray


def _parse_address(address: str):
    """``(host, port)`` of ``host:port`` (a ``ray://`` prefix allowed); ValueError otherwise."""
    text = address[len("ray://"):] if address.startswith("ray://") else address
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--ray-address must be HOST:PORT (e.g. 10.0.0.5:6379) or 'auto', got {address!r}")
    return host, int(port)


def _check_reachable(address: str, host: str, port: int) -> None:
    """A TCP connection to the cluster's head within CONNECT_TIMEOUT_S, so that a wrong address is
    one line now, not minutes of Ray's own retries."""
    try:
        with socket.create_connection((host, port), timeout=CONNECT_TIMEOUT_S):
            pass
    except OSError as exc:
        reason = (f"no answer within {CONNECT_TIMEOUT_S:g} s" if isinstance(exc, socket.timeout)
                  else (exc.strerror or str(exc)).lower())
        raise ValueError(f"no Ray cluster answers at --ray-address {address} ({reason}); start one there with "
                         f"`ray start --head`, or leave --ray-address out for a local Ray instance") from None


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= 400 else text[:400] + " ..."


ENGINES = {"local": LocalEngine, "ray": RayEngine}
