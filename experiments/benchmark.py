"""Benchmark: the MPC against a compiled solver, from one controller solve to the whole study.

    python -m experiments.benchmark            # every table (several minutes)
    python -m experiments.benchmark --quick    # under about a minute
    python -m experiments.benchmark --json bench.json

Prints, on this machine, for the paper's problem and the point-mass problem (4 states, 2 inputs,
N = 20): the policy latency (V(s) and pi(s), no autograd, warm-started along closed-loop
trajectories) at batch 1, 16 and 256, side by side with the batched torch path, DAQP's C solver
looped over the same QPs, and cvxpylayers when it is installed (an optional dependency of the
benchmark only); the milliseconds per run-step of learning for R = 1, 14, 140 (and 1400) runs;
per backend and batch size the cold forward and forward + J_Q times; the solvers side by side on
the study's own QPs; the milliseconds per run-step of a short block of the default study (its 14
scenario x strategy runs, one seed, run by the study's own code: ``study_ms_per_run_step`` in the
JSON); and the projected time of the full study. Ratios are measured interleaved in
one process (the machine's load moves absolute times); the main process uses one torch thread.
"""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import platform
import statistics
import tempfile
import time
from typing import Dict, List, Optional

import numpy as np
import torch

from experiments import peer
from experiments.cases import RunSpec, get_case
from experiments.compare import DEFAULT_SEEDS, DEFAULT_STEPS
from experiments.study.checks import check_device
from experiments.study.cli import (Parser, default_workers, fail, os_error_text, parse_names,
                                   sigterm_as_interrupt)
from experiments.study.outdir import atomic_write_text
from experiments.study.runner import run_study
from experiments.study.shards import shard_bounds
from torch_rlmpc import ParametricMPC
from torch_rlmpc.qp import small
from torch_rlmpc.solvers.registry import BACKENDS, solve
from torch_rlmpc.learning.combine import BUILTIN_STRATEGIES, STRATEGIES
from torch_rlmpc.learning.envs import PlantBatch
from torch_rlmpc.qp.condensed import build_qp
from torch_rlmpc.learning.trainer import Trainer, TrainerConfig

FULL_STUDY_RUN_STEPS = 2 * 7 * 10 * 5000


def _time(fn, reps: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _problems(n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    s = torch.rand(n, 2, generator=g, dtype=torch.float64) * torch.tensor([1.2, 2.2], dtype=torch.float64) \
        - torch.tensor([0.1, 1.1], dtype=torch.float64)
    a = torch.rand(n, 1, generator=g, dtype=torch.float64) * 2 - 1
    return s, a


def backend_rows(batches: List[int], backends: List[str], reps: int, device: str) -> List[Dict]:
    rows = []
    for backend in backends:
        mpc = ParametricMPC(backend=backend).to(device)
        for n in batches:
            if backend == "qpth" and n > 256 and reps > 1:
                r = 1
            else:
                r = reps
            s, a = _problems(n)
            s, a = s.to(device), a.to(device)
            with torch.no_grad():
                fwd = _time(lambda: mpc(s), r)
            jac = _time(lambda: mpc.jacobian(s, a), r)
            with torch.no_grad():
                res = mpc(s)
            ok = float((res.status == 0).double().mean())
            rows.append({"backend": backend, "batch": n, "fwd_ms": fwd * 1e3, "fwd_jac_ms": jac * 1e3,
                         "us_per_qp": fwd / n * 1e6, "ok_fraction": ok})
    return rows


def _daqp_loop(qp) -> float:
    """Seconds for DAQP's C solver called once per QP of ``qp`` (dense form, no polishing)."""
    import daqp
    Hd, qd, Gd, hd = (t.detach().cpu().numpy() for t in qp.dense())
    lower = np.full(hd.shape[1], -1e30)
    t0 = time.perf_counter()
    for i in range(hd.shape[0]):
        daqp.solve(Hd[i], qd[i], Gd[i], hd[i], lower)
    return time.perf_counter() - t0


def daqp_reference(n: int, reps: int) -> float:
    """Microseconds per QP of DAQP's C solver called once per QP on the backend table's QPs."""
    mpc = ParametricMPC()
    s, _ = _problems(n)
    qp = build_qp(mpc.theta().detach().expand(n, -1), s, None, mpc.problem)
    _daqp_loop(qp)
    return statistics.median(_daqp_loop(qp) for _ in range(reps)) / n * 1e6


def _study_runs(runs_count: int):
    names = list(BUILTIN_STRATEGIES)
    return [RunSpec(("nominal", "poor")[k % 2], names[(k // 2) % len(names)], k // 14) for k in range(runs_count)]


def _study_trainer(runs, config):
    """A trainer of the paper's study for the given RunSpecs (as experiments.compare builds it)."""
    case = get_case("paper")
    theta = torch.stack([case.initial_theta(r.scenario) for r in runs])
    return Trainer(case.problem, theta, [case.make_env(case.x0) for _ in runs], [r.strategy for r in runs],
                   [r.seed for r in runs], config, true_model=case.true_model)


def study_qp_rows(runs_count: int, warm_steps: int, reps: int, device: str, with_ipm: bool = True) -> List[Dict]:
    """Solvers side by side on the study's own QPs: the problems of one step of R runs after
    ``warm_steps`` steps of learning (R policy solves, R x batch Q(s, a) and V(s') solves)."""
    tr = _study_trainer(_study_runs(runs_count), TrainerConfig(steps=10_000, device=device))
    tr.run(warm_steps)
    rows = []
    for name, (th, s, a, warm) in tr.problems().items():
        qp = build_qp(th.to(device), s.to(device), None if a is None else a.to(device), tr.problem)
        warm = None if warm is None else warm.to(device)
        row = {"problems": name, "n": qp.n}
        row["active_warm_ms"] = _time(lambda: solve(qp, "active", warm_start=warm), reps) * 1e3
        row["active_cold_ms"] = _time(lambda: solve(qp, "active"), reps) * 1e3
        row["ipm_ms"] = _time(lambda: solve(qp, "ipm"), reps) * 1e3 if with_ipm else float("nan")
        _daqp_loop(qp)
        row["daqp_loop_ms"] = statistics.median(_daqp_loop(qp) for _ in range(reps)) * 1e3
        sol = solve(qp, "active", warm_start=warm)
        row["fallback_fraction"] = float(sol.fallback.double().mean())
        rows.append(row)
    per = tr.config.update_every
    # per learning step of the R runs: one policy batch, and an update batch every update_every steps
    weights = {"policy": 1.0, "q": 1.0 / per, "v": 1.0 / per}
    total = {"problems": "per step (amortised)", "n": sum(weights[r["problems"]] * r["n"] for r in rows)}
    for k in ("active_warm_ms", "active_cold_ms", "ipm_ms", "daqp_loop_ms"):
        total[k] = sum(weights[r["problems"]] * r[k] for r in rows)
    total["fallback_fraction"] = sum(weights[r["problems"]] * r["n"] * r["fallback_fraction"] for r in rows) / total["n"]
    rows.append(total)
    return rows


def learning_step(runs_count: int, steps: int, device: str, backend: str, threads: int = 0,
                  indices=None) -> float:
    """Milliseconds of wall time per learning step of ``runs_count`` runs, divided by runs_count.

    ``indices``: time these runs of the study's list (a worker's shard); ``threads``: torch threads
    (0 keeps the default).
    """
    if threads:
        torch.set_num_threads(threads)
    cfg = TrainerConfig(steps=10_000, device=device, backend=backend)
    runs = _study_runs(runs_count) if indices is None else [_study_runs(max(indices) + 1)[k] for k in indices]
    tr = _study_trainer(runs, cfg)
    warm = 100
    tr.run(warm)
    k = max(cfg.update_every, (steps // cfg.update_every) * cfg.update_every)
    t0 = time.perf_counter()
    tr.run(warm + k)
    return (time.perf_counter() - t0) / k / runs_count * 1e3


def _shard_step(args):
    idx, steps, device, backend, threads = args
    return learning_step(len(idx), steps, device, backend, threads=threads, indices=idx)


def learning_step_workers(runs_count: int, workers: int, steps: int, device: str, backend: str) -> float:
    """Like :func:`learning_step`, with the runs split over ``workers`` processes run at the same
    time (one torch thread each), as ``experiments.compare --workers`` does: wall per step / runs."""
    bounds = shard_bounds(runs_count, workers)
    jobs = [(idx, steps, device, backend, 1) for idx in bounds]
    with mp.get_context("spawn").Pool(len(jobs)) as pool:
        per_run = pool.map(_shard_step, jobs)
    # each shard's ms per run-step times its runs is its ms per step; the slowest shard sets the pace
    return max(ms * len(idx) for ms, idx in zip(per_run, bounds)) / runs_count


def _default_study(steps: int, seeds: int, device: str):
    """The default study (experiments.compare's scenarios, strategies and workers) for ``steps`` steps
    and ``seeds`` seeds, into a temp folder; returns (its rows, its learning wall seconds, the whole
    call's wall seconds)."""
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        rows, _, wall = run_study(TrainerConfig(steps=steps, device=device), list(BUILTIN_STRATEGIES),
                                  list(get_case("paper").scenarios), seeds, out, progress=False,
                                  workers=default_workers())
        return rows, wall, time.perf_counter() - t0


def full_study_seconds(device: str) -> float:
    """Wall seconds of the full default study (experiments.compare on its defaults, into a temp folder)."""
    return _default_study(DEFAULT_STEPS, DEFAULT_SEEDS, device)[2]


def study_block_ms(steps: int, device: str) -> float:
    """Milliseconds of wall time per run-step of a short block of the default study: its scenarios x
    strategies, one seed each (14 runs), ``steps`` steps, run by the study's own code with its default
    workers. The time is run_study's learning wall (its worker processes' start included, the summary
    and figures written after it not), so short blocks read high: compare equal blocks only."""
    rows, wall, _ = _default_study(steps, 1, device)
    return wall / (steps * len(rows)) * 1e3


# ---- the small end: one controller, one run ---------------------------------------------------------

PEER_MS = 7.0
"""The peer implementation's (CasADi + fatrop) milliseconds per learning step of one run, measured
once (6.1-7.1): the figure used when the peer is not installed here (:mod:`experiments.peer`)."""


class PeerClock:
    """The peer's milliseconds per step (:func:`experiments.peer.peer_timing`), timed between the
    library's R = 1 blocks (the machine's speed drifts within a run: a ratio of paired blocks, not of
    blocks a minute apart) where the peer is installed; else :data:`PEER_MS`."""

    def __init__(self, smoke: bool):
        self.available = peer.available()
        self.live = not smoke and self.available
        self.times: List[float] = []
        self.failed = 0

    def time(self) -> float:
        """Time the peer once; returns its ms per step."""
        t = peer.peer_timing()
        self.times.append(t.ms_per_step)
        self.failed += t.failed
        return t.ms_per_step

    @property
    def ms(self) -> float:
        """The median of the timings (none, or a failed solve among them: :data:`PEER_MS`)."""
        return statistics.median(self.times) if self.times and not self.failed else PEER_MS

    def text(self) -> str:
        if not self.times:
            why = "not timed in a smoke run" if self.available else "not installed here"
            return f"{why}: its figure measured once, {PEER_MS} ms"
        text = f"timed in this run between the R = 1 blocks: {', '.join(f'{t:.2f}' for t in self.times)} ms per step"
        if self.failed:
            text += f", {self.failed} failed solves: not a healthy step; its figure measured once, {PEER_MS} ms"
        return text


class torch_path_only:
    """Within the block every solve takes the batched torch path (the small-batch path is off)."""

    def __enter__(self):
        self._saved, small.SMALL_BATCH_MAX = small.SMALL_BATCH_MAX, 0

    def __exit__(self, *exc):
        small.SMALL_BATCH_MAX = self._saved


def _case_mpc(case):
    kw = {} if case.backend is None else {"backend": case.backend}
    return ParametricMPC(case.problem, **case.scenarios["nominal"], **kw)


def trajectories(case, batch: int, steps: int, device: str = "cpu"):
    """States ``(steps, batch, nx)`` of ``batch`` closed loops of the case's plant under its nominal
    MPC (plant seeds 0..batch-1), no learning."""
    mpc = _case_mpc(case).to(device)
    plants = PlantBatch([case.make_env(case.x0) for _ in range(batch)], case.problem.nx, case.problem.nu)
    x = plants.reset(list(range(batch)))
    alive = np.ones(batch, dtype=bool)
    out, ws = [], None
    with torch.no_grad():
        for _ in range(steps):
            out.append(x.clone())
            res = mpc(x.to(device), warm_start=ws)
            ws = res.active
            u = torch.where(res.ok.unsqueeze(-1), res.action, torch.zeros_like(res.action)).cpu()
            x, _, _ = plants.step(u, alive)
    return torch.stack(out), mpc


def _closed_loop_ms(mpc, states) -> float:
    """Milliseconds per solve of the batch along the trajectory, each warm-started from the previous."""
    ws = None
    with torch.no_grad():
        t0 = time.perf_counter()
        for s in states:
            ws = mpc(s, warm_start=ws).active
        return (time.perf_counter() - t0) / len(states) * 1e3


def _dense_qps(mpc, states):
    th = mpc.theta().detach()
    qps = []
    for s in states:
        Hd, qd, Gd, hd = (t.cpu().numpy() for t in build_qp(th.expand(s.shape[0], -1), s, None, mpc.problem).dense())
        qps.append((Hd, qd, Gd, hd))
    return qps


def _daqp_ms(qps) -> float:
    """Milliseconds per batch of DAQP's C solver called once per QP (dense form, cold, no polishing)."""
    import daqp
    lower = np.full(qps[0][3].shape[1], -1e30)
    t0 = time.perf_counter()
    for Hd, qd, Gd, hd in qps:
        for i in range(hd.shape[0]):
            daqp.solve(Hd[i], qd[i], Gd[i], hd[i], lower)
    return (time.perf_counter() - t0) / len(qps) * 1e3


def _cvxpylayers_ms(qps, reps: int) -> Optional[float]:
    """Milliseconds per batch of cvxpylayers (its default solver) on the same dense QPs, or None when
    cvxpylayers is not installed (it is no dependency of the library)."""
    try:
        import cvxpy as cp
        from cvxpylayers.torch import CvxpyLayer
    except Exception:
        return None
    Hd, qd, Gd, hd = qps[0]
    nz, m = Hd.shape[-1], hd.shape[-1]
    L = cp.Parameter((nz, nz))
    q, G, h = cp.Parameter(nz), cp.Parameter((m, nz)), cp.Parameter(m)
    z = cp.Variable(nz)
    prob = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(L.T @ z) + q @ z), [G @ z <= h])
    layer = CvxpyLayer(prob, parameters=[L, q, G, h], variables=[z])
    data = [tuple(torch.as_tensor(a) for a in (np.linalg.cholesky(Hd), qd, Gd, hd)) for Hd, qd, Gd, hd in qps]
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        for args in data:
            layer(*args)
        times.append((time.perf_counter() - t0) / len(data) * 1e3)
    return statistics.median(times)


def policy_rows(case, batches: List[int], steps: int, reps: int, cvx_batches=(1, 256)) -> List[Dict]:
    """Policy latency per batch: the library (its automatic path), the batched torch path, DAQP looped over
    the same QPs, interleaved ``reps`` times (medians; the ratio: of the pairs'); cvxpylayers where installed."""
    rows = []
    for B in batches:
        # batch 1: at least 60 steps and 5 repetitions (a block of 10 solves is a millisecond: timer noise,
        # and its cold first solve a tenth of it)
        n_steps = max(steps, 60) if B == 1 else (steps if B <= 16 else max(3, steps // 4))
        states, mpc = trajectories(case, B, n_steps)
        qps = _dense_qps(mpc, states)
        lib, tor, dq = [], [], []
        _closed_loop_ms(mpc, states)
        for _ in range(max(reps, 5) if B == 1 else reps):
            lib.append(_closed_loop_ms(mpc, states))
            dq.append(_daqp_ms(qps))
            with torch_path_only():
                tor.append(_closed_loop_ms(mpc, states))
        with torch.no_grad():
            ok = float(np.mean([float(mpc(s).ok.double().mean()) for s in states[:3]]))
        med = {k: statistics.median(v) for k, v in (("lib", lib), ("torch", tor), ("daqp", dq))}
        cvx = _cvxpylayers_ms(qps[:3], 1) if B in cvx_batches else None
        rows.append({"problem": case.name, "batch": B, "library_ms": med["lib"], "torch_path_ms": med["torch"],
                     "daqp_ms": med["daqp"], "ratio_vs_daqp": statistics.median(a / b for a, b in zip(lib, dq)),
                     "torch_ratio_vs_daqp": med["torch"] / med["daqp"], "cvxpylayers_ms": cvx, "ok_fraction": ok})
    return rows


def case_runs(case, R: int):
    """R runs of a case's study: scenarios x strategies x seeds in the study's order (R = 1: nominal, svd)."""
    if R == 1:
        return [RunSpec("nominal", "svd", 0)]
    names = list(BUILTIN_STRATEGIES)
    return [RunSpec(("nominal", "poor")[k % 2], names[(k // 2) % len(names)], k // 14) for k in range(R)]


def case_trainer(case, runs, config):
    theta = torch.stack([case.initial_theta(r.scenario) for r in runs])
    return Trainer(case.problem, theta, [case.make_env(case.x0) for _ in runs], [r.strategy for r in runs],
                   [r.seed for r in runs], config, true_model=case.true_model, backend=case.backend)


def run_step_rows(case, Rs: List[int], warm: int, steps: int, reps: int, clock: Optional[PeerClock] = None) -> List[Dict]:
    """Milliseconds per run-step of learning (wall per step / R) after ``warm`` steps, per R; for
    R <= 16 also with every solve on the torch path, interleaved (medians of ``reps`` blocks).
    ``clock``: the peer, timed after each R = 1 block (5 at least) of the paper's problem where live;
    ``x_faster_than_peer`` is then the median of the paired ratios there, and the peer's median over
    the other rows (without a clock: :data:`PEER_MS`)."""
    cfg = TrainerConfig(steps=10_000)         # an upper bound of the steps run here (the records are sized by it)
    k_steps = max(cfg.update_every, (steps // cfg.update_every) * cfg.update_every)
    rows = []
    for R in Rs:
        runs = case_runs(case, R)
        tr = case_trainer(case, runs, cfg)
        tr.run(warm if R <= 140 else min(warm, 2 * cfg.batch_size))
        tr_t = None
        if R <= 16:
            tr_t = case_trainer(case, runs, cfg)
            with torch_path_only():
                tr_t.run(warm)
        lib, tor, paired = [], [], []
        k = k_steps
        if R > 140:                    # one block of the least steps: the whole batch is one solve per kind
            k = cfg.update_every
        elif R == 1:                   # at least 100 steps a block: a block of 10 is 10-20 ms, timer noise
            k = max(k, 100 // cfg.update_every * cfg.update_every)
        paired_peer = clock is not None and clock.live and R == 1 and case.name == "paper"
        for _ in range(max(reps, 5) if paired_peer else (reps if R <= 140 else 1)):
            t0 = time.perf_counter()
            for _ in range(k):          # steps (run() would add its history, made from every record, per block)
                tr.step()
            lib.append((time.perf_counter() - t0) / k / R * 1e3)
            if paired_peer:
                paired.append(clock.time() / lib[-1])
            if tr_t is not None:
                with torch_path_only():
                    t0 = time.perf_counter()
                    for _ in range(k):
                        tr_t.step()
                    tor.append((time.perf_counter() - t0) / k / R * 1e3)
        ms = statistics.median(lib)
        rows.append({"problem": case.name, "R": R, "ms_per_run_step": ms,
                     "torch_path_ms_per_run_step": statistics.median(tor) if tor else None,
                     "x_faster_than_peer": statistics.median(paired) if paired else
                     (clock.ms if clock is not None else PEER_MS) / ms})
    return rows


def load_average() -> str:
    try:
        return " / ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        return "unknown"


def check_json_path(path: str) -> None:
    """--json must name a file in an existing, writable folder (checked with a probe file, before the
    benchmark runs); raises ValueError."""
    if not path.strip():
        raise ValueError(f"--json {path!r} names no file; give a file name (or leave --json out)")
    if os.path.isdir(path):
        raise ValueError(f"--json {path!r} is a folder; give a file name")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise ValueError(f"--json {path!r}: the folder {folder!r} does not exist")
    try:
        fd, probe = tempfile.mkstemp(prefix=".tmp-probe-", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ValueError(f"--json {path!r}: " + os_error_text(exc, folder)) from None


def main(argv=None) -> int:
    name = "experiments.benchmark"
    sigterm_as_interrupt()
    p = Parser(prog="python -m experiments.benchmark", description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="smaller batches and fewer repetitions (under a minute)")
    p.add_argument("--json", default=None, help="write the headline numbers to this JSON file")
    p.add_argument("--device", default="cpu",
                   help="torch device for the torch backends (cpu, or cuda: untested, no GPU was available)")
    p.add_argument("--backends", default="active,ipm,qpth,daqp", help="comma-separated backends to time")
    p.add_argument("--smoke", action="store_true",
                   help="a seconds-long run with tiny sizes, for the tests (its numbers mean nothing)")
    p.add_argument("--full-study", action="store_true",
                   help="also run the full default study once and report its measured wall time (~4 min)")
    args = p.parse_args(argv)
    try:
        backends = parse_names(args.backends, list(BACKENDS), "backends")
        check_device(args.device)
        if args.json is not None:
            check_json_path(args.json)
    except (ValueError, TypeError) as exc:
        fail(name, str(exc))
    try:
        return _run(args, backends)
    except OSError as exc:
        fail(name, os_error_text(exc))
    except KeyboardInterrupt:
        fail(name, "interrupted")


def _fmt(v, spec=".3f"):
    return "-" if v is None else format(v, spec)


def _print_policy(prows) -> None:
    print("Policy latency: V(s) and pi(s), no autograd, warm-started along closed-loop trajectories (ms per call of "
          "the batch; library = its automatic path; torch path = every solve batched in torch; DAQP = its C solver "
          "called once per QP on the same QPs, cold, no polishing):\n")
    print("| problem | batch | library ms | torch path ms | DAQP looped ms | library / DAQP | torch path / DAQP | "
          "cvxpylayers ms | OK fraction |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in prows:
        print(f"| {r['problem']} | {r['batch']} | {r['library_ms']:.3f} | {r['torch_path_ms']:.3f} | {r['daqp_ms']:.3f} | "
              f"{r['ratio_vs_daqp']:.2f} | {r['torch_ratio_vs_daqp']:.1f} | {_fmt(r['cvxpylayers_ms'])} | "
              f"{r['ok_fraction']:.3f} |")
    if all(r["cvxpylayers_ms"] is None for r in prows):
        print("\n(cvxpylayers is not installed: its column is empty)")


def _run(args, backends) -> int:
    torch.set_num_threads(1)          # small LAPACK calls under load: a second thread makes them very slow
    smoke, quick = args.smoke, args.quick or args.smoke
    batches = [1, 256] if quick else [1, 16, 256, 1024]
    reps = 1 if smoke else (2 if quick else 5)
    load0 = load_average()
    machine = f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, {torch.get_num_threads()} thread"
    device_name = torch.cuda.get_device_name(0) if args.device.startswith("cuda") else "cpu"
    print(f"# benchmark on {machine}, device {device_name}, float64; load average at start {load0}\n")
    cases = [get_case("paper"), get_case("pointmass")]

    # 1. policy latency and run-steps, both problems, side by side
    pol_batches = [1, 16] if smoke else [1, 16, 256]
    traj = 4 if smoke else (10 if quick else 40)
    prows = [r for c in cases for r in policy_rows(c, pol_batches, traj, 1 if smoke else (2 if quick else 5))]
    _print_policy(prows)
    Rs = {"paper": [1, 14] if smoke else [1, 14, 140, 1400],
          "pointmass": [1] if smoke else ([1, 14] if quick else [1, 14, 140, 1400])}
    warm, steps = (12, 5) if smoke else ((20, 10) if quick else (100, 40))
    clock = PeerClock(smoke)
    srows = [r for c in cases for r in run_step_rows(c, Rs[c.name], warm, steps, 1 if smoke else 3, clock)]
    peer_ms = clock.ms
    print(f"\nLearning: ms per run-step (wall per step of R runs / R, after {warm} steps; torch path = every solve "
          f"batched in torch, interleaved; the peer implementation, mpcrl with CasADi + fatrop, one run of the paper's "
          f"problem: {peer_ms:.2f} ms per step, {clock.text()}{'; paper R = 1: the median of the paired ratios' if clock.times else ''}):\n")
    print("| problem | runs R | ms per run-step | torch path ms per run-step | x faster than the peer |")
    print("|---|---|---|---|---|")
    for r in srows:
        print(f"| {r['problem']} | {r['R']} | {r['ms_per_run_step']:.3f} | {_fmt(r['torch_path_ms_per_run_step'])} | "
              f"{r['x_faster_than_peer']:.1f} |")

    # 2. the backends, cold, and the study's own QPs
    rows = backend_rows(batches, backends, reps, args.device)
    ref_n = 256
    ref = daqp_reference(ref_n, 1 if quick else 3)
    print("\nBackends, cold on random states (paper problem): forward = V(s); forward+J_Q = Q(s, a) and its Jacobian\n")
    print("| backend | batch | forward ms | forward+J_Q ms | us per QP (forward) | OK fraction |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['backend']} | {r['batch']} | {r['fwd_ms']:.2f} | {r['fwd_jac_ms']:.2f} | {r['us_per_qp']:.1f} | {r['ok_fraction']:.3f} |")
    print(f"| DAQP C solver looped (reference, no polish) | {ref_n} | {ref * ref_n / 1e3:.2f} | - | {ref:.1f} | - |")
    study_backend = TrainerConfig().backend
    R_best = 14 if smoke else 140
    qrows = study_qp_rows(R_best, 20 if quick else 100, reps, args.device, with_ipm=not quick)
    print(f"\nThe study's own QPs (one step of R = {R_best} runs), solvers side by side "
          "(ms per batch; active warm = warm-started as the trainer does; DAQP = its C solver looped, no polish):\n")
    print("| problems | QPs | active warm ms | active cold ms | ipm ms | DAQP looped ms | warm: fraction left to the ipm |")
    print("|---|---|---|---|---|---|---|")
    for r in qrows:
        print(f"| {r['problems']} | {r['n']:.0f} | {r['active_warm_ms']:.2f} | {r['active_cold_ms']:.2f} | "
              f"{r['ipm_ms']:.2f} | {r['daqp_loop_ms']:.2f} | {r['fallback_fraction']:.3f} |")
    tot = qrows[-1]
    us_warm = tot["active_warm_ms"] / tot["n"] * 1e3
    us_daqp = tot["daqp_loop_ms"] / tot["n"] * 1e3
    workers = default_workers()
    per_run_workers = None
    if not quick and workers > 1:
        per_run_workers = learning_step_workers(R_best, workers, 40, args.device, study_backend)
        print(f"\nR = {R_best} in {workers} worker processes (the study's default): "
              f"{per_run_workers:.3f} ms per run-step ({peer_ms / per_run_workers:.1f}x faster than the peer)")
    block_steps = 10 if smoke else (100 if quick else 400)
    study_ms = study_block_ms(block_steps, args.device)
    print(f"\nA default-study block (14 runs: its scenarios x strategies, 1 seed, {block_steps} steps, {workers} "
          f"workers; run_study's learning wall, its workers' start included): {study_ms:.3f} ms per run-step")
    measured = full_study_seconds(args.device) if args.full_study else None
    if measured is not None:
        print(f"\nfull default study measured: {measured:.0f} s wall ({measured / 60:.1f} min), "
              f"{measured / FULL_STUDY_RUN_STEPS * 1e3:.3f} ms per run-step")
    p1 = next(r for r in prows if r["problem"] == "paper" and r["batch"] == 1)
    r1 = next(r for r in srows if r["problem"] == "paper" and r["R"] == 1)
    rb = next((r for r in srows if r["problem"] == "paper" and r["R"] == R_best), srows[-1])
    load1 = load_average()
    print(f"\nheadline (paper problem, one run of this benchmark): policy at batch 1 {p1['library_ms']:.3f} ms = "
          f"{p1['ratio_vs_daqp']:.2f}x DAQP looped on the same QPs (torch path {p1['torch_ratio_vs_daqp']:.1f}x); "
          f"one learning run {r1['ms_per_run_step']:.3f} ms per step ({r1['x_faster_than_peer']:.1f}x faster than the "
          f"peer's {peer_ms:.2f} ms); R = {rb['R']}: {rb['ms_per_run_step']:.3f} ms per run-step; study QPs: active warm "
          f"{us_warm:.1f} us per QP vs DAQP looped {us_daqp:.1f} ({us_warm / us_daqp:.2f}x); default-study block "
          f"{study_ms:.3f} ms per run-step; load average at the end {load1}")
    if args.json is not None:
        headline = per_run_workers if per_run_workers is not None else rb["ms_per_run_step"]
        payload = {"policy_ms_batch1": p1["library_ms"], "policy_ms_batch1_torch_path": p1["torch_path_ms"],
                   "policy_daqp_ms_batch1": p1["daqp_ms"], "policy_ratio_vs_daqp_batch1": p1["ratio_vs_daqp"],
                   "ms_per_step_R1": r1["ms_per_run_step"], "ms_per_step_R1_torch_path": r1["torch_path_ms_per_run_step"],
                   f"ms_per_run_step_R{rb['R']}": rb["ms_per_run_step"], "ms_per_run_step": headline,
                   "ms_per_run_step_workers": per_run_workers, "workers": workers, "runs": rb["R"],
                   "us_per_qp": us_warm, "peer_ms_per_step": peer_ms, "peer": clock.text(),
                   "study_ms_per_run_step": study_ms, "study_block_steps": block_steps,
                   "daqp_us_per_qp": us_daqp, "backend": study_backend, "device": device_name,
                   "cold_daqp_us_per_qp": ref, "measured_full_study_s": measured, "machine": machine,
                   "load_average": {"start": load0, "end": load1}, "policy": prows, "run_steps": srows,
                   "table": rows, "study_qps": qrows, "cuda_tested": False}
        atomic_write_text(args.json, json.dumps(payload, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
