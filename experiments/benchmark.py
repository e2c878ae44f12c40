"""Benchmark: QP backends against a compiled solver, and the cost of one learning step of the study.

    python -m experiments.benchmark            # full table (a few minutes)
    python -m experiments.benchmark --quick    # under a minute
    python -m experiments.benchmark --json bench.json

Prints, on this machine: per backend and batch size, the forward solve time (V(s), cold, random
states) and forward plus J_Q (Q(s, a) and its Lagrangian Jacobian); the compiled reference (DAQP, one
QP at a time, no polishing) on the same QPs; the solvers side by side on the study's own QPs (one
step of the study's runs, warm starts as the trainer uses them); the wall time of whole learning
steps of the study's batch of runs; and the projected time of the full study (2 scenarios x 7
strategies x 10 seeds x 5000 steps).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from typing import Dict, List

import numpy as np
import torch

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
    from torch_rlmpc import ParametricMPC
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
    from torch_rlmpc import ParametricMPC
    from torch_rlmpc.qp import build_qp
    mpc = ParametricMPC()
    s, _ = _problems(n)
    qp = build_qp(mpc.theta().detach().expand(n, -1), s, None, mpc.problem)
    _daqp_loop(qp)
    return statistics.median(_daqp_loop(qp) for _ in range(reps)) / n * 1e6


def _study_runs(runs_count: int):
    from torch_rlmpc.combine import STRATEGIES
    from experiments.cases import RunSpec
    names = list(STRATEGIES)
    return [RunSpec(("nominal", "poor")[k % 2], names[(k // 2) % len(names)], k // 14) for k in range(runs_count)]


def _study_trainer(runs, config):
    """A trainer of the paper's study for the given RunSpecs (as experiments.compare builds it)."""
    from torch_rlmpc.trainer import Trainer
    from experiments.cases import get_case
    case = get_case("paper")
    theta = torch.stack([case.initial_theta(r.scenario) for r in runs])
    return Trainer(case.problem, theta, [case.make_env(case.x0) for _ in runs], [r.strategy for r in runs],
                   [r.seed for r in runs], config, true_model=case.true_model)


def study_qp_rows(runs_count: int, warm_steps: int, reps: int, device: str) -> List[Dict]:
    """Solvers side by side on the study's own QPs: the problems of one step of R runs after
    ``warm_steps`` steps of learning (R policy solves, R x batch Q(s, a) and V(s') solves)."""
    from torch_rlmpc.qp import build_qp
    from torch_rlmpc.backends import solve
    from torch_rlmpc.trainer import TrainerConfig
    tr = _study_trainer(_study_runs(runs_count), TrainerConfig(steps=10_000, device=device))
    tr.run(warm_steps)
    rows = []
    for name, (th, s, a, warm) in tr.problems().items():
        qp = build_qp(th.to(device), s.to(device), None if a is None else a.to(device), tr.problem)
        warm = None if warm is None else warm.to(device)
        row = {"problems": name, "n": qp.n}
        row["active_warm_ms"] = _time(lambda: solve(qp, "active", warm_start=warm), reps) * 1e3
        row["active_cold_ms"] = _time(lambda: solve(qp, "active"), reps) * 1e3
        row["ipm_ms"] = _time(lambda: solve(qp, "ipm"), reps) * 1e3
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
    from torch_rlmpc.trainer import TrainerConfig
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
    import multiprocessing as mp
    from experiments.compare import _shard_bounds
    bounds = _shard_bounds(runs_count, workers)
    jobs = [(idx, steps, device, backend, 1) for idx in bounds]
    with mp.get_context("spawn").Pool(len(jobs)) as pool:
        per_run = pool.map(_shard_step, jobs)
    # each shard's ms per run-step times its runs is its ms per step; the slowest shard sets the pace
    return max(ms * len(idx) for ms, idx in zip(per_run, bounds)) / runs_count


def full_study_seconds(device: str) -> float:
    """Wall seconds of the full default study (experiments.compare on its defaults, into a temp folder)."""
    import tempfile
    from experiments.compare import DEFAULT_SEEDS, DEFAULT_STEPS, default_workers, run_study
    from experiments.common import VALID_SCENARIOS, VALID_STRATEGIES
    from torch_rlmpc.trainer import TrainerConfig
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        run_study(TrainerConfig(steps=DEFAULT_STEPS, device=device), list(VALID_STRATEGIES), list(VALID_SCENARIOS),
                  DEFAULT_SEEDS, out, progress=False, workers=default_workers())
        return time.perf_counter() - t0


def check_json_path(path: str) -> None:
    """--json must name a file in an existing, writable folder (checked with a probe file, before the
    benchmark runs); raises ValueError."""
    import tempfile
    from experiments.common import os_error_text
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
    from experiments.common import Parser, check_device, fail, os_error_text, parse_names, sigterm_as_interrupt
    name = "experiments.benchmark"
    sigterm_as_interrupt()
    p = Parser(prog="python -m experiments.benchmark", description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="smaller batches and fewer repetitions (under a minute)")
    p.add_argument("--json", default=None, help="write the headline numbers to this JSON file")
    p.add_argument("--device", default="cpu", help="torch device for the torch backends (cpu or cuda)")
    p.add_argument("--backends", default="active,ipm,qpth,daqp", help="comma-separated backends to time")
    p.add_argument("--full-study", action="store_true",
                   help="also run the full default study once and report its measured wall time (~4 min)")
    args = p.parse_args(argv)
    from torch_rlmpc.backends import BACKENDS
    try:
        backends = parse_names(args.backends, list(BACKENDS), "backends")
        check_device(args.device)
        if args.json:
            check_json_path(args.json)
    except ValueError as exc:
        fail(name, str(exc))
    try:
        return _run(args, backends)
    except OSError as exc:
        fail(name, os_error_text(exc))
    except KeyboardInterrupt:
        fail(name, "interrupted")


def _run(args, backends) -> int:
    from experiments.common import atomic_write_text
    batches = [1, 16, 256] if args.quick else [1, 16, 256, 1024]
    reps = 2 if args.quick else 5
    machine = f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, {torch.get_num_threads()} threads"
    device_name = torch.cuda.get_device_name(0) if args.device.startswith("cuda") else "cpu"
    print(f"# benchmark on {machine}, device {device_name}, float64, N = 10\n")
    rows = backend_rows(batches, backends, reps, args.device)
    ref_n = 256
    ref = daqp_reference(ref_n, 1 if args.quick else 3)
    print("| backend | batch | forward ms | forward+J_Q ms | us per QP (forward) | OK fraction |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['backend']} | {r['batch']} | {r['fwd_ms']:.2f} | {r['fwd_jac_ms']:.2f} | {r['us_per_qp']:.1f} | {r['ok_fraction']:.3f} |")
    print(f"| DAQP C solver looped (reference, no polish) | {ref_n} | {ref * ref_n / 1e3:.2f} | - | {ref:.1f} | - |")
    from torch_rlmpc.trainer import TrainerConfig
    study_backend = TrainerConfig().backend
    R_list = [14] if args.quick else [14, 140]
    steps = 10 if args.quick else 40
    R_best = max(R_list)
    qrows = study_qp_rows(R_best, 100, reps, args.device)
    print(f"\nThe study's own QPs (one step of R = {R_best} runs after 100 learning steps), solvers side by side "
          "(ms per batch; active warm = warm-started as the trainer does; DAQP = its C solver looped, no polish):\n")
    print("| problems | QPs | active warm ms | active cold ms | ipm ms | DAQP looped ms | warm: fraction left to the ipm |")
    print("|---|---|---|---|---|---|---|")
    for r in qrows:
        print(f"| {r['problems']} | {r['n']:.0f} | {r['active_warm_ms']:.2f} | {r['active_cold_ms']:.2f} | "
              f"{r['ipm_ms']:.2f} | {r['daqp_loop_ms']:.2f} | {r['fallback_fraction']:.3f} |")
    tot = qrows[-1]
    us_warm = tot["active_warm_ms"] / tot["n"] * 1e3
    us_daqp = tot["daqp_loop_ms"] / tot["n"] * 1e3
    per_run = {R: learning_step(R, steps, args.device, study_backend) for R in R_list}
    from experiments.compare import default_workers
    workers = default_workers()
    per_run_workers = learning_step_workers(R_best, workers, steps, args.device, study_backend) if workers > 1 else None
    best = min((r for r in rows if r["backend"] == study_backend), key=lambda r: r["us_per_qp"]) \
        if any(r["backend"] == study_backend for r in rows) else min(rows, key=lambda r: r["us_per_qp"])
    print(f"\n| runs R | ms per learning step (whole batch, backend {study_backend}) | ms per run-step | "
          "projected full study (700 000 run-steps) |")
    print("|---|---|---|---|")
    for R, ms in per_run.items():
        print(f"| {R} | {ms * R:.1f} | {ms:.3f} | {ms * FULL_STUDY_RUN_STEPS / 1e3 / 60:.1f} min |")
    if per_run_workers is not None:
        ms = per_run_workers
        print(f"| {R_best} in {workers} worker processes (the study's default) | {ms * R_best:.1f} | {ms:.3f} | "
              f"{ms * FULL_STUDY_RUN_STEPS / 1e3 / 60:.1f} min |")
    measured = full_study_seconds(args.device) if args.full_study else None
    if measured is not None:
        print(f"\nfull default study measured: {measured:.0f} s wall ({measured / 60:.1f} min), "
              f"{measured / FULL_STUDY_RUN_STEPS * 1e3:.3f} ms per run-step")
    peer_ms = 7.0
    headline = per_run_workers if per_run_workers is not None else per_run[R_best]
    print(f"\nratios (one run, this machine): ms per run-step at R={R_best}: {headline:.3f} "
          f"(peer CasADi+fatrop: {peer_ms} ms, {peer_ms / headline:.1f}x faster); "
          f"study QPs: active warm {us_warm:.1f} us per QP vs DAQP looped {us_daqp:.1f} ({us_warm / us_daqp:.2f}x); "
          f"best {best['backend']} forward (cold, random states) {best['us_per_qp']:.1f} us per QP at batch "
          f"{best['batch']} vs DAQP looped {ref:.1f} ({best['us_per_qp'] / ref:.2f}x)")
    if args.json:
        payload = {"ms_per_run_step": headline, "ms_per_run_step_one_process": per_run[R_best],
                   "workers": workers, "measured_full_study_s": measured, "runs": R_best, "us_per_qp": best["us_per_qp"],
                   "us_per_qp_batch": best["batch"], "backend": study_backend, "device": device_name,
                   "daqp_us_per_qp": ref, "study_us_per_qp_active_warm": us_warm,
                   "study_us_per_qp_daqp_looped": us_daqp, "machine": machine, "table": rows,
                   "study_qps": qrows, "projected_full_study_s": headline * FULL_STUDY_RUN_STEPS / 1e3}
        atomic_write_text(args.json, json.dumps(payload, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
