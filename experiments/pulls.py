"""How the RL and the PEM parts of each strategy's step move the model towards or away from the truth.

    python -m experiments.pulls --scenario nominal --strategies hierarchical,nullspace,svd --seeds 3 --steps 2000

For every update of every run, with ``u`` the unit vector from the model entries (A, B, b) of theta
towards the true model's, the step a strategy returns is split into its RL part ``alpha dQ`` and the
rest (the PEM part: ``step - alpha dQ``); both are scaled as the trainer applies them (the guard's
step scale and the trust regions act on the whole step, so on both parts alike) and projected on
``u``. A positive pull moves the model towards the truth. The table gives, per strategy, the mean pull
per update of each part over the first and the second half of the updates, and the parameter error
at the end: a rule whose RL part pulls away as fast as its PEM part pulls back keeps the model from
the truth however good the PEM data are. The "sideways" columns give the mean norm of the applied
model step orthogonal to ``u`` (it moves the model along a sphere around the truth, and so away
from it at second order).
"""
from __future__ import annotations

import dataclasses
import sys
from typing import Dict, List, Optional, Sequence

import numpy as np
import torch

from experiments.cases import CASES, get_case
from experiments.study.cli import Parser, add_config_arguments, config_from_args, fail, parse_names
from torch_rlmpc import STRATEGIES
from torch_rlmpc.learning import combine
from torch_rlmpc.learning.trainer import Trainer, cap_step
from torch_rlmpc.learning.trainer import TrainerConfig

PROG = "python -m experiments.pulls"


def _applied_factor(step: torch.Tensor, scale: torch.Tensor, problem, cfg: TrainerConfig) -> torch.Tensor:
    """``(R,)`` the factor the trainer's trust regions apply to the model entries of ``step (R, p)``
    (guard scale, then :func:`~torch_rlmpc.learning.trainer.cap_step`; the data-consistency fraction
    and the bounds, which act after or before them, are not included)."""
    step = step * scale[:, None]
    ms = problem.model_slice
    capped, _ = cap_step(step, problem, cfg.max_step_norm, cfg.max_model_step_norm)
    raw, kept = torch.linalg.norm(step[:, ms], dim=-1), torch.linalg.norm(capped[:, ms], dim=-1)
    return scale * torch.where(raw > 0, kept / torch.where(raw > 0, raw, torch.ones_like(raw)), torch.ones_like(raw))


def measure(case_name: str, scenario: str, strategies: Sequence[str], seeds: int, config: TrainerConfig) -> List[dict]:
    """Run ``strategies x seeds`` runs of one scenario and return one row per strategy: mean pull per
    update of the RL and PEM parts (first and second half of the updates) and the final parameter error."""
    case = get_case(case_name)
    runs = [(st, config.seed + k) for st in strategies for k in range(seeds)]
    theta = torch.stack([case.initial_theta(scenario) for _ in runs])
    trainer = Trainer(case.problem, theta, [case.make_env(case.x0) for _ in runs], [st for st, _ in runs],
                      [sd for _, sd in runs], config, true_model=case.true_model,
                      backend=case.backend if config.backend == "active" else None)
    pb, ms = case.problem, case.problem.model_slice
    truth = trainer.true_model
    pulls: Dict[int, List[np.ndarray]] = {}      # run -> [(rl, pem), ...] per update
    originals = {name: combine.STRATEGIES[name] for name in set(strategies)}

    def wrap(name):
        def fn(J_Q, delta, J_f, e, **kw):
            step = originals[name](J_Q, delta, J_f, e, **kw)
            rl = combine.rl(J_Q, delta, J_f, e, **{k: kw[k] for k in combine.STEP_ARGUMENTS})
            idx = trainer.groups[name]
            th = trainer.theta.cpu()[idx]
            c = _applied_factor(step, trainer.guard.step_scale[idx], pb, config)
            u = truth - th[:, ms]
            u = u / torch.linalg.norm(u, dim=-1, keepdim=True).clamp(min=1e-300)
            applied = c[:, None] * step[:, ms]
            pr = c * (rl[:, ms] * u).sum(-1)
            pp = c * ((step - rl)[:, ms] * u).sum(-1)
            side = torch.linalg.norm(applied - (applied * u).sum(-1, keepdim=True) * u, dim=-1)
            for k, r in enumerate(idx.tolist()):
                vals = torch.stack([pr[k], pp[k], side[k]])
                if bool(torch.isfinite(vals).all()) and not trainer.guard.frozen[r]:
                    pulls.setdefault(r, []).append(vals.numpy().copy())
            return step
        return fn
    try:
        for name in originals:
            combine.STRATEGIES[name] = dataclasses.replace(originals[name], fn=wrap(name))
        history = trainer.run()
    finally:
        combine.STRATEGIES.update(originals)
    rows = []
    for st in strategies:
        idx = [r for r, (s, _) in enumerate(runs) if s == st]
        first, second = [], []
        for r in idx:
            p = np.array(pulls.get(r, np.zeros((0, 3))))
            half = len(p) // 2
            first.append(p[:half].mean(0) if half else np.full(3, np.nan))
            second.append(p[half:].mean(0) if len(p) - half else np.full(3, np.nan))
        first, second = np.nanmean(first, 0), np.nanmean(second, 0)
        rows.append({"strategy": st, "rl_first": first[0], "pem_first": first[1], "side_first": first[2],
                     "rl_second": second[0], "pem_second": second[1], "side_second": second[2], "param_error_start": float(history.param_error[idx, 0].mean()),
                     "param_error_end": float(history.param_error[idx, -1].mean())})
    return rows


def markdown(rows: List[dict], scenario: str, seeds: int, steps: int) -> str:
    out = [f"Mean pull towards the true model per update (x 1e-3), {scenario} initial model, {seeds} seeds x "
           f"{steps} steps:", "",
           "| strategy | RL part, 1st half | PEM part, 1st half | sideways, 1st half | RL part, 2nd half | "
           "PEM part, 2nd half | sideways, 2nd half | param error start -> end |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['strategy']} | {1e3 * r['rl_first']:+.3f} | {1e3 * r['pem_first']:+.3f} | "
                   f"{1e3 * r['side_first']:.3f} | {1e3 * r['rl_second']:+.3f} | {1e3 * r['pem_second']:+.3f} | "
                   f"{1e3 * r['side_second']:.3f} | "
                   f"{r['param_error_start']:.3f} -> {r['param_error_end']:.3f} |")
    return "\n".join(out) + "\n"


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = Parser(prog=PROG, description=__doc__.splitlines()[0])
    parser.add_argument("--problem", default="paper", help=f"the case study, of: {','.join(CASES)}")
    parser.add_argument("--scenario", default="nominal", help="the initial model (a scenario of the case study)")
    parser.add_argument("--strategies", default="sum,hierarchical,orthogonal,nullspace,svd",
                        help=f"comma-separated strategies, of: {','.join(STRATEGIES)}")
    parser.add_argument("--seeds", type=int, default=3, help="runs per strategy")
    add_config_arguments(parser, TrainerConfig(steps=2000))
    args = parser.parse_args(argv)
    try:
        case = get_case(args.problem)
        if args.scenario not in case.scenarios:
            raise ValueError(f"unknown scenario {args.scenario!r}; valid: {','.join(case.scenarios)}")
        strategies = parse_names(args.strategies, list(STRATEGIES), "strategies")
        if args.seeds < 1:
            raise ValueError(f"--seeds must be a positive integer, got {args.seeds}")
        config = config_from_args(args, case=case)
    except ValueError as exc:
        fail(PROG, str(exc))
    torch.set_num_threads(1)
    rows = measure(args.problem, args.scenario, strategies, args.seeds, config)
    sys.stdout.write(markdown(rows, args.scenario, args.seeds, config.steps))
    return 0


if __name__ == "__main__":
    sys.exit(main())
