"""A hostile probe of the study CLIs (not collected by pytest: run it by hand).

    python tests/probe_cli.py                # every case, one line each, then the counts
    python tests/probe_cli.py --only x0      # the cases whose name contains "x0"
    python tests/probe_cli.py --root DIR     # probe another checkout (e.g. `git archive main` unpacked)

Each case runs ``python -m <module> <argv>`` in a fresh temporary folder (so a default --out lands
there) with a timeout, and is classified:

- clear: the command refused with exit status 2 and exactly one ``...: error: ...`` line on stderr,
  and wrote nothing into its --out (a fresh one) nor into runs/;
- traceback: stderr holds a Python traceback;
- silent: it exited 0 (the hostile input was taken), or refused only after writing files, or
  refused with more than one line of stderr;
- hang: it ran past its timeout.

Cases that should run (a tiny study that is fine) are marked ``ok`` and count as clear when they
exit 0. The cases stay small: the ones that run a study use 50 steps, one seed, one strategy.
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ["--steps", "50", "--seeds", "1", "--strategies", "rl", "--scenarios", "nominal", "--workers", "1",
        "--no-progress", "--log-every", "50"]
C, S, B = "experiments.compare", "experiments.sensitivity", "experiments.benchmark"


def cases():
    """(name, module, argv, expect, setup) with {out} and {tmp} placeholders; expect is 'refuse' or 'ok'."""
    out = ["--out", "{out}"]
    r = []

    def add(name, module, argv, expect="refuse", setup=None, timeout=40):
        r.append((name, module, argv, expect, setup, timeout))
    # --- the cases
    add("ray-auto-no-cluster", C, ["--engine", "ray", "--ray-address", "auto", *TINY, *out], timeout=60)
    add("ray-unreachable", C, ["--engine", "ray", "--ray-address", "127.0.0.1:1", *TINY, *out])
    add("ray-nonsense", C, ["--engine", "ray", "--ray-address", "nonsense", *TINY, *out])
    add("x0-1e200", C, [*TINY, "--x0", "1e200", "0", *out], timeout=60)
    add("x0-inf", C, [*TINY, "--x0", "inf", "0", *out])
    add("x0-nan", C, [*TINY, "--x0", "nan", "0", *out])
    add("x0-1e6", C, [*TINY, "--x0", "1e6", "0", *out], timeout=60)
    add("x0-x2-1e3", C, [*TINY, "--x0", "0", "1e3", *out], timeout=60)
    add("x0-three-values", C, [*TINY, "--x0", "0", "0", "0", *out])
    add("x0-pointmass-2-values", C, [*TINY, "--problem", "pointmass", "--x0", "0", "0", *out])
    add("x0-pointmass-huge", C, [*TINY, "--problem", "pointmass", "--x0", "0", "0", "1e9", "0", *out], timeout=60)
    add("out-empty", C, [*TINY, "--out", ""])
    add("out-blank", C, [*TINY, "--out", "   "])
    add("out-is-file", C, [*TINY, "--out", "{tmp}/afile"], setup="file")
    add("out-under-file", C, [*TINY, "--out", "{tmp}/afile/sub"], setup="file")
    add("out-dev-null", C, [*TINY, "--out", "/dev/null"])
    add("out-foreign-overwrite", C, [*TINY, "--out", "{tmp}/foreign", "--overwrite"], setup="foreign")
    add("out-nonempty", C, [*TINY, "--out", "{tmp}/foreign"], setup="foreign")
    add("sens-overwrite-compare", S, ["--grid", "batch_size=5", *TINY, "--out", "{tmp}/cmp", "--overwrite"],
        setup="compare-study")
    add("compare-overwrite-sens", C, [*TINY, "--out", "{tmp}/sens", "--overwrite"], setup="sens-study")
    add("sens-out-empty", S, ["--grid", "batch_size=5", *TINY, "--out", ""])
    add("svd-k-1000", C, [*TINY, "--strategies", "svd", "--svd-k", "1000", *out], timeout=60)
    add("svd-k-21", C, [*TINY, "--strategies", "svd", "--svd-k", "21", *out], timeout=60)
    add("svd-k-no-svd", C, [*TINY, "--svd-k", "3", *out], timeout=60)
    add("svd-rtol-no-svd", C, [*TINY, "--svd-rtol", "0.1", *out], timeout=60)
    add("exploration-none-scale", C, [*TINY, "--exploration", "none", "--exploration-scale", "0.5", *out], timeout=60)
    add("exploration-gauss-no-scale", C, [*TINY, "--exploration", "gaussian", *out], timeout=60)
    add("null-rtol-no-nullspace", C, [*TINY, "--null-rtol", "1e-3", *out], timeout=60)
    add("hier-lambda-no-hier", C, [*TINY, "--hier-lambda", "2", *out], timeout=60)
    add("pem-memory-batch", C, [*TINY, "--pem-data", "batch", "--pem-memory", "100", *out], timeout=60)
    add("sens-svd-k-1000", S, ["--grid", "batch_size=5", *TINY, "--strategies", "svd", "--svd-k", "1000", *out],
        timeout=60)
    add("sens-grid-svd-k-1000", S, ["--grid", "svd_k=1,1000", *TINY, "--strategies", "svd", *out], timeout=60)
    add("sens-exploration-none-scale", S, ["--grid", "exploration_scale=0.1,0.2", *TINY, *out], timeout=60)
    # --- values the parser or the config refuses
    add("steps-0", C, [*TINY, "--steps", "0", *out])
    add("steps-negative", C, [*TINY, "--steps", "-5", *out])
    add("steps-huge", C, [*TINY, "--steps", "1e12", *out])
    add("seeds-0", C, [*TINY, "--seeds", "0", *out])
    add("seeds-text", C, [*TINY, "--seeds", "many", *out])
    add("workers-0", C, [*TINY, "--workers", "0", *out])
    add("alpha-nan", C, [*TINY, "--alpha", "nan", *out])
    add("alpha-negative", C, [*TINY, "--alpha", "-1", *out])
    add("batch-size-0", C, [*TINY, "--batch-size", "0", *out])
    add("exploration-bogus", C, [*TINY, "--exploration", "laplace", "--exploration-scale", "0.1", *out])
    add("backend-bogus", C, [*TINY, "--backend", "gurobi", *out])
    add("device-bogus", C, [*TINY, "--device", "tpu", *out])
    add("strategy-unknown", C, [*TINY, "--strategies", "magic", *out])
    add("strategy-twice", C, [*TINY, "--strategies", "rl,rl", *out])
    add("scenario-unknown", C, [*TINY, "--scenarios", "perfect", *out])
    add("problem-unknown", C, [*TINY, "--problem", "cartpole", *out])
    add("guard-low-wrong-count", C, [*TINY, "--guard-low", "0", *out])
    add("guard-low-above-high", C, [*TINY, "--guard-low", "1", "1", "--guard-high", "0", "0", *out])
    add("checkpoint-every-negative", C, [*TINY, "--checkpoint-every", "-1", *out])
    add("resume-missing", C, ["--resume", "{tmp}/nothing", *out])
    add("resume-a-file", C, ["--resume", "{tmp}/afile", *out], setup="file")
    add("seed-negative", C, [*TINY, "--seed", "-1", *out])
    add("fault-rate-1", C, [*TINY, "--fault-rate", "1", *out])
    add("engine-bogus", C, [*TINY, "--engine", "spark", *out])
    add("ray-address-local-engine", C, [*TINY, "--ray-address", "10.0.0.5:6379", *out])
    add("unknown-flag", C, [*TINY, "--frobnicate", *out])
    add("sens-grid-bad", S, ["--grid", "nonsense", *TINY, *out])
    add("sens-grid-three", S, ["--grid", "alpha=1", "--grid", "beta=1", "--grid", "lambda_q=1", *TINY, *out])
    add("sens-grid-steps", S, ["--grid", "steps=10,20", *TINY, *out])
    add("sens-grid-bad-value", S, ["--grid", "batch_size=0,5", *TINY, *out])
    add("sens-seeds-0", S, ["--grid", "batch_size=5", *TINY, "--seeds", "0", *out])
    add("sens-ray-auto", S, ["--grid", "batch_size=5", "--engine", "ray", "--ray-address", "auto", *TINY, *out],
        timeout=60)
    add("bench-backend-bogus", B, ["--smoke", "--backends", "gurobi"])
    add("bench-json-under-file", B, ["--smoke", "--json", "{tmp}/afile/x.json"], setup="file")
    add("bench-device-bogus", B, ["--smoke", "--device", "tpu"])
    add("bench-json-empty", B, ["--smoke", "--json", ""], timeout=60)
    add("sens-out-blank", S, ["--grid", "batch_size=5", *TINY, "--out", "  "], timeout=60)
    # --- a tiny study that must run
    add("tiny-study-ok", C, [*TINY, *out], expect="ok", timeout=90)
    return r


def setup_tmp(tmp: str, kind) -> None:
    with open(os.path.join(tmp, "afile"), "w") as fh:
        fh.write("x")
    if kind == "foreign":
        os.makedirs(os.path.join(tmp, "foreign"))
        with open(os.path.join(tmp, "foreign", "thesis.tex"), "w") as fh:
            fh.write("precious")
    if kind in ("compare-study", "sens-study"):
        name, k, data = (("cmp", "compare", "summary.csv") if kind == "compare-study"
                         else ("sens", "sensitivity", "sensitivity.csv"))
        os.makedirs(os.path.join(tmp, name))
        with open(os.path.join(tmp, name, "study.json"), "w") as fh:
            fh.write('{"written_by": "torch_rlmpc experiments", "kind": "%s", "argv": []}\n' % k)
        with open(os.path.join(tmp, name, data), "w") as fh:
            fh.write("precious\n")


def snapshot(tmp: str) -> set:
    out = set()
    for root, dirs, files in os.walk(tmp):
        for f in files + dirs:
            out.add(os.path.relpath(os.path.join(root, f), tmp))
    return out


def classify(expect, rc, err, before, after) -> str:
    if rc is None:
        return "hang"
    if "Traceback (most recent call last)" in err:
        return "traceback"
    if expect == "ok":
        return "clear" if rc == 0 else "silent"
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    if rc == 2 and len(lines) == 1 and "error:" in lines[0] and after == before:
        return "clear"
    return "silent"


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--only", default="")
    ap.add_argument("--root", default=ROOT, help="the checkout whose experiments/ to probe (default: this one)")
    opts = ap.parse_args()
    counts = {"clear": 0, "traceback": 0, "silent": 0, "hang": 0}
    env = dict(os.environ, PYTHONPATH=os.path.abspath(opts.root))
    env.pop("RAY_ADDRESS", None)
    selected = [c for c in cases() if opts.only in c[0]]
    for name, module, argv, expect, setup, timeout in selected:
        tmp = tempfile.mkdtemp(prefix="probe-")
        try:
            setup_tmp(tmp, setup)
            argv = [a.replace("{out}", os.path.join(tmp, "out")).replace("{tmp}", tmp) for a in argv]
            before = snapshot(tmp)
            t0 = time.monotonic()
            try:
                p = subprocess.run([sys.executable, "-m", module, *argv], cwd=tmp, env=env, capture_output=True,
                                   text=True, timeout=timeout)
                rc, err = p.returncode, p.stderr
            except subprocess.TimeoutExpired as exc:
                e = exc.stderr or ""
                rc, err = None, e.decode(errors="replace") if isinstance(e, bytes) else e
            after = snapshot(tmp) if expect != "ok" else before
            kind = classify(expect, rc, err, before, after)
            counts[kind] += 1
            last = (err.strip().splitlines() or [""])[-1][:150]
            print(f"{kind:9s} {name:30s} rc={rc} {time.monotonic() - t0:5.1f}s  {last}", flush=True)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    print(f"\n{len(selected)} cases: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
