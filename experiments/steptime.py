"""Per-step time of one study shard against the step count (is it flat?).

    OMP_NUM_THREADS=1 python -m experiments.steptime --steps 5000 --seeds 1 --block 500
    python -m experiments.steptime --seeds 10 --shards 2 --steps 2500 --checkpoint-at 2500 --out /tmp/st
    python -m experiments.steptime --seeds 10 --shards 2 --resume /tmp/st/checkpoints/step2500/trainer.pt
    python -m experiments.steptime --steps 3000 --profile 0:500 --profile 2500:3000

Trains one shard exactly as the study's worker does (``experiments.study.training.train_shard``: the default config
of ``compare``, TensorBoard logs into a temporary folder) on one thread, and prints the ms per step
of every block of ``--block`` steps. ``--profile a:b`` (repeatable) prints cProfile's top entries of
steps a..b. ``--save FILE`` writes the History arrays (npz) for byte-identity checks. To time commits
before ``experiments/study`` (e.g. to bisect), use this script as committed in e15cf9d, which
calls their ``experiments.compare._train_shard``.
"""
from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import sys
import tempfile
import time

import numpy as np


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=5000)
    p.add_argument("--seeds", type=int, default=1, help="seeds per scenario and strategy (runs = 14 x seeds)")
    p.add_argument("--shards", type=int, default=1,
                   help="train one shard (--shard) of this many (the study's round-robin split; --seeds 10 --shards 2: the default study's shard)")
    p.add_argument("--shard", type=int, default=0, help="which shard of --shards to train")
    p.add_argument("--block", type=int, default=500)
    p.add_argument("--profile", action="append", default=[], metavar="A:B")
    p.add_argument("--top", type=int, default=25)
    p.add_argument("--sort", default="tottime", help="cProfile sort key (tottime, cumulative, ncalls)")
    p.add_argument("--count", action="store_true",
                   help="also count per block the QPs of the active-set solves, of their iterations, of DAQP and of the interior point")
    p.add_argument("--live", action="store_true", help="also print each block's line as soon as it ends")
    p.add_argument("--save", default=None, help="write the History arrays to this .npz")
    p.add_argument("--checkpoint-at", type=int, default=0, help="write the shard's checkpoint at this step into --out")
    p.add_argument("--out", default=None, help="folder of --checkpoint-at (default: a temporary one)")
    p.add_argument("--resume", default=None, help="start from this trainer checkpoint (trainer.pt)")
    args = p.parse_args(argv)

    import torch
    torch.set_num_threads(1)
    from experiments.cases import RunSpec, get_case
    from experiments.study import shards as study_shards, training as study_training
    from torch_rlmpc.learning.combine import BUILTIN_STRATEGIES
    from torch_rlmpc import TrainerConfig
    VALID_SCENARIOS = list(get_case("paper").scenarios)

    config = TrainerConfig(steps=args.steps)
    runs = [RunSpec(sc, st, config.seed + k) for sc in VALID_SCENARIOS for st in BUILTIN_STRATEGIES
            for k in range(args.seeds)][args.shard::args.shards]
    windows = [tuple(int(v) for v in w.split(":")) for w in args.profile]
    profs = {w: cProfile.Profile() for w in windows}
    marks = [(time.perf_counter(), time.process_time())]
    counts = _install_counters() if args.count else None
    tallies = []

    def on_step(t):
        for (a, b), pr in profs.items():
            if t == a:
                pr.enable()
            elif t == b:
                pr.disable()
        if t % args.block == 0:
            marks.append((time.perf_counter(), time.process_time()))
            if counts is not None:
                tallies.append(dict(counts))
                counts.clear()
            if args.live:    # one line per block as it ends (survives a run cut short)
                wall, cpu = ((marks[-1][i] - marks[-2][i]) / args.block * 1e3 for i in (0, 1))
                extra = "  ".join(f"{k}={v / args.block:.2f}" for k, v in sorted(tallies[-1].items())) if tallies else ""
                print(f"{t - args.block:5d}-{t:<5d}  wall {wall:8.2f}  cpu {cpu:8.2f} ms/step  {extra}", flush=True)
    def start_profiles(start):
        for (a, b), pr in profs.items():
            if a == start:
                pr.enable()

    checkpoint, start = None, 0
    if args.resume:
        from torch_rlmpc.learning.checkpoint import load_checkpoint
        checkpoint = load_checkpoint(args.resume)
        start = int(checkpoint["t"])
    start_profiles(start)
    marks[0] = (time.perf_counter(), time.process_time())
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or tmp
        logdirs = [f"{out}/{r.scenario}/{r.strategy}/seed{r.seed}" for r in runs]
        job = study_shards.ShardJob(shard=0, shards=1, case="paper", x0=tuple(get_case("paper").x0), runs=runs,
                                    config=config, logdirs=logdirs, checkpoint_every=args.checkpoint_at,
                                    out=out, checkpoint=checkpoint, threads=1)
        hist = study_training.train_shard(job, on_step=on_step)
    print(f"{len(runs)} runs, steps {start}-{args.steps}, one thread")
    print("wall: elapsed time; cpu: this process's CPU time (what a shared machine's load does not add)")
    print("steps        wall ms/step  vs first   cpu ms/step  vs first")
    base = None
    for k in range(1, len(marks)):
        wall, cpu = ((marks[k][i] - marks[k - 1][i]) / args.block * 1e3 for i in (0, 1))
        base = base or (wall, cpu)
        print(f"{start + (k - 1) * args.block:5d}-{start + k * args.block:<5d}  {wall:10.2f}  {wall / base[0]:8.2f}   "
              f"{cpu:10.2f}  {cpu / base[1]:8.2f}")
    if tallies:
        keys = sorted({k for t in tallies for k in t})
        print("\nQPs per step in each block (" + ", ".join(keys) + ")")
        for k, t in enumerate(tallies):
            print(f"{start + k * args.block:5d}-{start + (k + 1) * args.block:<5d}  "
                  + "  ".join(f"{t.get(key, 0) / args.block:9.2f}" for key in keys))
    for (a, b), pr in profs.items():
        s = io.StringIO()
        pstats.Stats(pr, stream=s).sort_stats(args.sort).print_stats(args.top)
        print(f"\n---- profile of steps {a}-{b} ({args.sort}) ----")
        print("\n".join(s.getvalue().splitlines()[:args.top + 12]))
    if args.save:
        np.savez(args.save, **{k: v for k, v in vars(hist).items() if isinstance(v, np.ndarray)})


def _install_counters():
    """Wrap the active-set backend's parts (where this version has them) to count the QPs each gets."""
    from collections import Counter
    import torch_rlmpc.solvers.active_set as act
    counts = Counter()

    def wrap(mod, name, label, size):
        fn = getattr(mod, name, None)
        if fn is None:
            return

        def counted(*a, **kw):
            counts[label] += size(a, kw)
            return fn(*a, **kw)
        setattr(mod, name, counted)
    n_of = lambda a, kw: int(a[0].n) if hasattr(a[0], "n") else 1
    wrap(act, "solve_active", "active", n_of)
    try:
        import torch_rlmpc.solvers.registry as backends
        wrap(backends, "solve_active", "active", n_of)
    except ImportError:
        pass
    wrap(act, "_solve", "as_iter", n_of)
    wrap(act, "solve_on_active_set", "as_iter", n_of)
    wrap(act, "daqp_active_sets", "daqp", n_of)
    wrap(act, "_daqp_masks", "daqp", n_of)
    wrap(act, "solve_ipm", "ipm", n_of)
    try:
        import torch_rlmpc.qp.kkt as kkt
        wrap(kkt, "_exact_near", "cert_slow", n_of)
    except ImportError:
        pass
    return counts


if __name__ == "__main__":
    main(sys.argv[1:])
