"""Speed of the SQP against CasADi/IPOPT on the pendulum, side by side: iterations, ms per solve, ms per learning step.

    python -m experiments.sqp_speed                  # the full table (1-3 minutes on an idle machine)
    python -m experiments.sqp_speed --quick          # seconds, tiny sizes, one repetition: for the tests
    python -m experiments.sqp_speed --json out.json  # also write the numbers

The problem: the pendulum case (``torch_rlmpc/cases/pendulum.py``): its ``PROBLEM`` (horizon 10) and
the nominal ``PendulumModel``, with ``ParametricMPC``'s default cost parameters (S from the DARE of
the model at the origin, V0, f, x_lb, x_ub zeros), at ``B`` states ``phi in [0, 1]``,
``w in [-3, 1]`` drawn with seed 0: the angle bound ``phi >= 0`` is active on most of them (the
table counts them). IPOPT solves the same program written from the maths
(``experiments/ipopt_oracle.py``), built once as an ``nlpsol`` with the state as its parameter,
``print_level 0``, ``print_time False``, ``bound_relax_factor 0`` as in ``tests/test_sqp.py``, at
``tol = acceptable_tol = 1e-10`` (the SQP's own ``tol``, 1e-10 on its KKT residual).

What is timed (one torch thread; every first call excluded; min and median over ``--reps``
repetitions, interleaved: one repetition of every SQP and IPOPT measurement, then the next):

- **solves**, cold: the SQP from zero inputs, IPOPT from its zeros; warm: at the plant's next state
  (``step_true`` with noise 0 after the cold plan's first input), the SQP from the cold plan shifted
  by one step (``inputs=res.shifted()``), IPOPT from its own cold solution shifted by one step
  (states, inputs and slacks; no dual warm start). Batch 1: ms per solve, looping over the first
  ``n1`` single states (both solvers). Batch ``B``: ms per sample of one batched call (SQP) and of
  ``B`` solves looped (IPOPT). Iterations: mean SQP iterations (QP solves) and IPOPT iterations
  per solve over the ``B`` states.
- **learning**: ms per closed-loop step of a ``Trainer`` of ``R`` runs (``R`` of ``--runs``; the
  nullspace strategy, the pendulum plant, ``TrainerConfig`` defaults), timed in blocks of
  ``update_every`` steps after the first update (the warm-up: ``batch_size`` steps), each block
  holding exactly one update. IPOPT's number is an estimate, not a run: the same count of NLP solves
  per step, ``R (1 + 2 batch_size / update_every)`` with the defaults' ``batch_size`` and
  ``update_every`` (one policy solve per run per step, plus every ``update_every`` steps the
  update's ``batch_size`` Q(s, a) and ``batch_size`` V(s') solves per run), times IPOPT's ms per
  solve at batch ``B`` (the smaller of its cold and warm min / median). It leaves out what IPOPT
  would still need (the sensitivities J_Q, the PEM and strategy steps, the plants): a lower bound.
- **agreement**: max ``|V_sqp - V_ipopt|`` over the ``B`` states, cold and warm, and max
  ``|u0_sqp - u0_ipopt|``: the two solve the same problem.

Time the full run on an idle machine (``--quick``'s numbers mean nothing).
"""
from __future__ import annotations

import json
import os
import platform
import statistics
import time
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np
import torch

from experiments.benchmark import check_json_path, load_average
from experiments.study.cli import Parser, fail, os_error_text, sigterm_as_interrupt
from experiments.study.outdir import atomic_write_text
from torch_rlmpc import ParametricMPC
from torch_rlmpc.cases import pendulum as pend
from torch_rlmpc.learning.trainer import Trainer, TrainerConfig

PROG = "python -m experiments.sqp_speed"
STATE_LOW, STATE_HIGH = (0.0, -3.0), (1.0, 1.0)
"""The box the states are drawn from: swinging down towards the bound ``phi >= 0`` on most of them."""
SEED = 0
STRATEGY = "nullspace"
IPOPT_TOL = 1e-10
FULL = dict(batch=140, n1=40, runs=(1, 140), reps=3)
QUICK = dict(batch=12, n1=3, runs=(1, 3), reps=1)
REQUIRED_KEYS = ("setup", "sqp", "ipopt", "learning", "agreement")


def ipopt_options() -> Dict:
    """IPOPT's options here: the oracle's (``experiments.ipopt_oracle.IPOPT_OPTS``) at tol 1e-10."""
    from experiments.ipopt_oracle import IPOPT_OPTS
    return {**IPOPT_OPTS, "ipopt.tol": IPOPT_TOL, "ipopt.acceptable_tol": IPOPT_TOL}


def pendulum_casadi(params: Sequence[float]) -> Callable:
    """The pendulum's Euler step (``PendulumModel.forward``) on CasADi vectors, written again."""
    import casadi as ca
    a, c, k, d = (float(v) for v in params)
    dt = pend.DT
    return lambda x, u: ca.vertcat(x[0] + dt * x[1], x[1] + dt * (-a * ca.sin(x[0]) - c * x[1] + k * u[0] + d))


def states(n: int, seed: int = SEED) -> torch.Tensor:
    """``(n, 2)`` states drawn uniformly from the box ``STATE_LOW .. STATE_HIGH``."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(STATE_LOW, dtype=torch.float64), torch.tensor(STATE_HIGH, dtype=torch.float64)
    return lo + (hi - lo) * torch.rand(n, 2, generator=g, dtype=torch.float64)


def make_mpc():
    """The benchmarked MPC: the case's PROBLEM and nominal model, default cost parameters."""
    return ParametricMPC(pend.PROBLEM, model=pend.initial_model("nominal"))


def _stats(times: List[float], per: int = 1) -> Dict[str, float]:
    """min and median of ``times`` (seconds, each for ``per`` solves), in ms per solve."""
    ms = [1e3 * t / per for t in times]
    return {"min": min(ms), "median": statistics.median(ms)}


def _clock(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


class Problems:
    """The solves to time: cold states, their plant successors, the SQP and IPOPT built once."""

    def __init__(self, batch: int, n1: int):
        from experiments.ipopt_oracle import IpoptMPC
        self.mpc = make_mpc()
        self.s = states(batch)
        self.n1 = n1
        with torch.no_grad():
            self.cold = self.mpc(self.s)
        u0 = self.cold.action.numpy()
        self.s_next = torch.from_numpy(pend.step_true(self.s.numpy(), u0, np.zeros(batch)))
        self.shifted = self.cold.shifted()
        cost = {k: getattr(self.mpc, k).detach().numpy() for k in ("V0", "f", "S", "x_lb", "x_ub")}
        self.ipopt = IpoptMPC(pend.PROBLEM.to_dict(), cost, pendulum_casadi(self.mpc.model.p.detach().numpy()),
                              opts=ipopt_options())

    # ---- one repetition of each measurement: the seconds of the whole loop or call ----------------
    @torch.no_grad()
    def sqp_single(self, warm: bool) -> float:
        mpc, t = self.mpc, 0.0
        for i in range(self.n1):
            if warm:
                s, first = self.s_next[i:i + 1], self.shifted[i:i + 1]
                t += _clock(lambda: mpc(s, inputs=first))
            else:
                s = self.s[i:i + 1]
                t += _clock(lambda: mpc(s))
        return t

    @torch.no_grad()
    def sqp_batch(self, warm: bool):
        t0 = time.perf_counter()
        res = self.mpc(self.s_next, inputs=self.shifted) if warm else self.mpc(self.s)
        return time.perf_counter() - t0, res

    def ipopt_loop(self, n: int, warm: bool):
        sols, t = [], 0.0
        for i in range(n):
            if warm:
                init = self.ipopt.shifted(self.ipopt_cold[i])
                s = self.s_next[i].numpy()
            else:
                init, s = None, self.s[i].numpy()
            t0 = time.perf_counter()
            sols.append(self.ipopt.solve(s, init=init))
            t += time.perf_counter() - t0
        return t, sols

    def first_calls(self) -> None:
        """The untimed first calls (and IPOPT's cold solutions, the warm starts of its warm solves)."""
        _, self.ipopt_cold = self.ipopt_loop(len(self.s), False)
        self.sqp_single(False)
        self.sqp_single(True)
        self.sqp_batch(True)


def bound_active(X: torch.Tensor, tol: float = 1e-8) -> int:
    """How many plans ``X (B, N+1, 2)`` reach the bound ``phi >= 0`` at a predicted stage."""
    return int((X[:, 1:, 0] <= pend.PROBLEM.x_lower[0] + tol).any(1).sum())


def measure_solves(batch: int, n1: int, reps: int) -> Dict:
    pr = Problems(batch, n1)
    pr.first_calls()
    keys = [(who, size, mode) for who in ("sqp", "ipopt") for size in ("single", "batch") for mode in ("cold", "warm")]
    times = {k: [] for k in keys}
    last = {}
    for _ in range(reps):
        for mode in ("cold", "warm"):
            warm = mode == "warm"
            times["sqp", "single", mode].append(pr.sqp_single(warm))
            times["ipopt", "single", mode].append(pr.ipopt_loop(n1, warm)[0])
            t, last["sqp", mode] = pr.sqp_batch(warm)
            times["sqp", "batch", mode].append(t)
            t, last["ipopt", mode] = pr.ipopt_loop(batch, warm)
            times["ipopt", "batch", mode].append(t)
    out = {"sqp": {"iterations": {}, "batch1_ms": {}, "batch_ms_per_sample": {}, "ok": {}},
           "ipopt": {"iterations": {}, "batch1_ms": {}, "batch_ms_per_sample": {}, "ok": {}},
           "agreement": {}}
    for mode in ("cold", "warm"):
        res, sols = last["sqp", mode], last["ipopt", mode]
        for who in ("sqp", "ipopt"):
            out[who]["batch1_ms"][mode] = _stats(times[who, "single", mode], n1)
            out[who]["batch_ms_per_sample"][mode] = _stats(times[who, "batch", mode], batch)
        out["sqp"]["iterations"][mode] = float(res.iterations.double().mean())
        out["sqp"]["ok"][mode] = int(res.ok.sum())
        out["ipopt"]["iterations"][mode] = float(np.mean([s.iterations for s in sols]))
        out["ipopt"]["ok"][mode] = int(sum(s.success for s in sols))
        v_ip = torch.tensor([s.value for s in sols], dtype=torch.float64)
        u_ip = torch.tensor(np.stack([s.U[0] for s in sols]), dtype=torch.float64)
        out["agreement"][f"max_abs_dv_{mode}"] = float((res.value.detach() - v_ip).abs().max())
        out["agreement"][f"max_abs_du0_{mode}"] = float((res.action - u_ip).abs().max())
    out["setup"] = {"batch": batch, "batch1_states": n1, "reps": reps, "bound_active": bound_active(pr.cold.states),
                    "bound_active_warm": bound_active(last["sqp", "warm"].states),
                    "state_box": [list(STATE_LOW), list(STATE_HIGH)], "seed": SEED, "ipopt_tol": IPOPT_TOL}
    return out


def measure_learning(R: int, blocks: int, ipopt_ms: Dict[str, float]) -> Dict:
    defaults = TrainerConfig()
    cfg = TrainerConfig(steps=defaults.batch_size + (blocks + 1) * defaults.update_every)    # the steps run, at most
    mpc = make_mpc()
    theta = mpc.theta().detach().unsqueeze(0).expand(R, -1).clone()
    trainer = Trainer(mpc, theta, [pend.PendulumEnv() for _ in range(R)], [STRATEGY] * R, list(range(R)), cfg)
    try:
        for _ in range(cfg.batch_size):            # warm-up: the buffer fills, the first update runs
            trainer.step()
        while trainer.t % cfg.update_every:
            trainer.step()
        times = []
        for _ in range(blocks):                   # each block: update_every steps, one update
            t0 = time.perf_counter()
            for _ in range(cfg.update_every):
                trainer.step()
            times.append(time.perf_counter() - t0)
        failures = int(trainer.solver_failures.sum())
    finally:
        trainer.close()
    solves = R * (1 + 2 * cfg.batch_size / cfg.update_every)
    return {"runs": R, "strategy": STRATEGY, "batch_size": cfg.batch_size, "update_every": cfg.update_every,
            "sqp_ms_per_step": _stats(times, cfg.update_every), "solver_failures": failures,
            "ipopt_solves_per_step": solves,
            "ipopt_ms_per_step": {k: v * solves for k, v in ipopt_ms.items()}}


def measure(quick: bool = False, reps: Optional[int] = None, runs: Optional[Sequence[int]] = None) -> Dict:
    """Every measurement of the table (the module docstring), as plain data."""
    size = dict(QUICK if quick else FULL)
    reps = size["reps"] if reps is None else reps
    out = measure_solves(size["batch"], size["n1"], reps)
    ip = out["ipopt"]["batch_ms_per_sample"]
    per_solve = {k: min(ip["cold"][k], ip["warm"][k]) for k in ("min", "median")}
    out["learning"] = [measure_learning(R, reps, per_solve) for R in (size["runs"] if runs is None else runs)]
    out["setup"].update(quick=quick, machine=f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
                                             f"{torch.get_num_threads()} thread", load_average=load_average())
    return out


def _cell(d: Dict[str, float]) -> str:
    return f"{d['median']:.2f} ({d['min']:.2f})"


def _ratio(a: Dict[str, float], b: Dict[str, float]) -> str:
    return f"{a['median'] / b['median']:.2f}"


def table(out: Dict) -> str:
    """The markdown table of :func:`measure`'s result."""
    su, sq, ip, ag = out["setup"], out["sqp"], out["ipopt"], out["agreement"]
    B, n1 = su["batch"], su["batch1_states"]
    lines = [f"# SQP vs CasADi/IPOPT, pendulum (horizon {pend.PROBLEM.horizon}); {su['machine']}; "
             f"load average at the end {su['load_average']}; {su['reps']} repetitions"
             + ("; --quick: sizes too small to mean anything" if su["quick"] else ""),
             f"# {B} states, angle bound active on {su['bound_active']} (cold) / {su['bound_active_warm']} (warm); "
             f"times: median (min) over the repetitions",
             "",
             "| | our SQP | IPOPT | SQP / IPOPT |", "|---|---|---|---|"]
    for mode in ("cold", "warm"):
        lines.append(f"| iterations per solve, {mode} | {sq['iterations'][mode]:.2f} | {ip['iterations'][mode]:.2f} | |")
    for mode in ("cold", "warm"):
        a, b = sq["batch1_ms"][mode], ip["batch1_ms"][mode]
        lines.append(f"| ms per solve, batch 1 ({n1} states looped), {mode} | {_cell(a)} | {_cell(b)} | {_ratio(a, b)} |")
    for mode in ("cold", "warm"):
        a, b = sq["batch_ms_per_sample"][mode], ip["batch_ms_per_sample"][mode]
        lines.append(f"| ms per sample, batch {B} (SQP: one call; IPOPT: {B} solves looped), {mode} | {_cell(a)} | "
                     f"{_cell(b)} | {_ratio(a, b)} |")
    for lr in out["learning"]:
        a, b = lr["sqp_ms_per_step"], lr["ipopt_ms_per_step"]
        lines.append(f"| ms per learning step, R = {lr['runs']} (IPOPT: {lr['ipopt_solves_per_step']:g} solves, "
                     f"estimate) | {_cell(a)} | {_cell(b)} | {_ratio(a, b)} |")
    for mode in ("cold", "warm"):
        lines.append(f"| solves OK / succeeded, {mode} | {sq['ok'][mode]} / {B} | {ip['ok'][mode]} / {B} | |")
    lines.append(f"| max \\|V_sqp - V_ipopt\\| cold / warm | {ag['max_abs_dv_cold']:.1e} / {ag['max_abs_dv_warm']:.1e} | | |")
    lines.append(f"| max \\|u0_sqp - u0_ipopt\\| cold / warm | {ag['max_abs_du0_cold']:.1e} / "
                 f"{ag['max_abs_du0_warm']:.1e} | | |")
    return "\n".join(lines)


def main(argv=None) -> int:
    sigterm_as_interrupt()
    p = Parser(prog=PROG, description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="tiny sizes, one repetition (seconds; for the tests)")
    p.add_argument("--reps", type=int, default=None, help="repetitions (default 3; --quick: 1)")
    p.add_argument("--json", default=None, help="also write the numbers to this JSON file")
    args = p.parse_args(argv)
    try:
        if args.reps is not None and args.reps < 1:
            raise ValueError(f"--reps must be a positive integer, got {args.reps}")
        if args.json is not None:
            check_json_path(args.json)
    except ValueError as exc:
        fail(PROG, str(exc))
    torch.set_num_threads(1)
    try:
        out = measure(args.quick, args.reps)
        print(table(out))
        if args.json is not None:
            atomic_write_text(args.json, json.dumps(out, indent=1) + "\n")
    except OSError as exc:
        fail(PROG, os_error_text(exc))
    except KeyboardInterrupt:
        fail(PROG, "interrupted")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
