"""Benchmark: QP backends against a compiled solver, and the cost of one learning step of the study.

    python -m experiments.benchmark            # full table (a few minutes)
    python -m experiments.benchmark --quick    # under a minute
    python -m experiments.benchmark --json bench.json

Prints, on this machine: per backend and batch size, the forward solve time (V(s)) and forward plus
J_Q (Q(s, a) and its Lagrangian Jacobian); the compiled reference (DAQP, one QP at a time, no
polishing) on the same QPs; the wall time of whole learning steps of the study's batch of runs;
and the projected time of the full study (2 scenarios x 7 strategies x 10 seeds x 5000 steps).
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


def daqp_reference(n: int, reps: int) -> float:
    """Microseconds per QP of DAQP's C solver called once per QP on the same (dense) QPs."""
    import daqp
    from torch_rlmpc import ParametricMPC
    from torch_rlmpc.qp import build_qp
    mpc = ParametricMPC()
    s, _ = _problems(n)
    qp = build_qp(mpc.theta().detach().expand(n, -1), s, None, mpc.config)
    Hd, qd, Gd, hd = (t.numpy() for t in qp.dense())
    lower = np.full(hd.shape[1], -1e30)

    def loop():
        for i in range(n):
            daqp.solve(Hd[i], qd[i], Gd[i], hd[i], lower)
    return _time(loop, reps) / n * 1e6


def learning_step(runs_count: int, steps: int, device: str, backend: str) -> float:
    """Milliseconds of wall time per learning step of ``runs_count`` runs, divided by runs_count."""
    from torch_rlmpc.combine import STRATEGIES
    from torch_rlmpc.trainer import RunSpec, Trainer, TrainerConfig
    names = list(STRATEGIES)
    runs = [RunSpec(("nominal", "poor")[k % 2], names[(k // 2) % len(names)], k // 14) for k in range(runs_count)]
    cfg = TrainerConfig(steps=10_000, device=device, backend=backend)
    tr = Trainer(runs, cfg)
    warm = cfg.batch_size + cfg.update_every
    tr.run(warm)
    k = max(cfg.update_every, (steps // cfg.update_every) * cfg.update_every)
    t0 = time.perf_counter()
    tr.run(warm + k)
    return (time.perf_counter() - t0) / k / runs_count * 1e3


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.benchmark", description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="smaller batches and fewer repetitions (under a minute)")
    p.add_argument("--json", default=None, help="write the headline numbers to this JSON file")
    p.add_argument("--device", default="cpu", help="torch device for the torch backends (cpu or cuda)")
    p.add_argument("--backends", default="ipm,qpth,daqp", help="comma-separated backends to time")
    args = p.parse_args(argv)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        sys.stderr.write("benchmark: error: --device cuda but torch sees no CUDA device\n")
        return 2
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    from torch_rlmpc.solvers import BACKENDS
    for b in backends:
        if b not in BACKENDS:
            sys.stderr.write(f"benchmark: error: unknown backend {b!r}; valid backends: {','.join(BACKENDS)}\n")
            return 2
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
    study_backend = "ipm" if "ipm" in backends else backends[0]
    R_list = [14] if args.quick else [14, 140]
    steps = 10 if args.quick else 20
    per_run = {R: learning_step(R, steps, args.device, study_backend) for R in R_list}
    best = min((r for r in rows if r["backend"] == study_backend), key=lambda r: r["us_per_qp"])
    print("\n| runs R | ms per learning step (whole batch) | ms per run-step | projected full study (700 000 run-steps) |")
    print("|---|---|---|---|")
    for R, ms in per_run.items():
        print(f"| {R} | {ms * R:.1f} | {ms:.3f} | {ms * FULL_STUDY_RUN_STEPS / 1e3 / 60:.1f} min |")
    peer_ms = 7.0
    R_best = max(per_run)
    print(f"\nratios: ms per run-step at R={R_best}: {per_run[R_best]:.3f} (peer CasADi+fatrop: {peer_ms} ms, "
          f"{peer_ms / per_run[R_best]:.1f}x faster); best {study_backend} us per QP {best['us_per_qp']:.1f} at batch "
          f"{best['batch']} vs DAQP looped {ref:.1f} ({best['us_per_qp'] / ref:.2f}x)")
    if args.json:
        payload = {"ms_per_run_step": per_run[R_best], "runs": R_best, "us_per_qp": best["us_per_qp"],
                   "us_per_qp_batch": best["batch"], "backend": study_backend, "device": device_name,
                   "daqp_us_per_qp": ref, "machine": machine, "table": rows,
                   "projected_full_study_s": per_run[R_best] * FULL_STUDY_RUN_STEPS / 1e3}
        with open(args.json, "w") as fh:
            json.dump(payload, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
