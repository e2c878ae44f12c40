r"""A neural model identified online: ``f(x, u) = A x + B u + b + MLP(x, u)`` on the pendulum case.

The MPC of :mod:`torch_rlmpc.cases.pendulum` (its :data:`~torch_rlmpc.cases.pendulum.PROBLEM`, the
plant :class:`~torch_rlmpc.cases.pendulum.PendulumEnv`) carries, instead of the pendulum's physics,
an affine model plus a small MLP (:class:`AffineMLP`: one hidden layer of 16 tanh units on
``(x, u)``, its output layer zero at the start so that the model starts as its affine part; 104
parameters). A, B, b start at the nominal pendulum model linearised at ``x = 0, u = 0`` (``a = 9,
c = 0.3, k = 4.5``): the plant's constant torque ``d = -2`` and ``sin(phi)`` are unknown to it.
The learning (:func:`run`: ``learn``'s Trainer) trains the cost and every model parameter with a
strategy that identifies the model (PEM is Gauss-Newton on the model's Jacobian over the forgotten
window of transitions, :mod:`torch_rlmpc.learning.pem_model`). The model's one-step prediction
RMS is measured on two held-out sets of true-plant transitions (uniform states and inputs, their
own seed, never seen by the learning): :data:`NEAR` the closed loop's neighbourhood, :data:`BROAD`
the wider box of the case's tests.

``python -m experiments.neural_model``: horizon 5 (the case's is 10; halves the solves' cost), 1
run, svd, 500 steps, exploration 0.3 (the plant's excitation); about 30 s on one core
(``--help`` lists the flags). The MLP fits where the data are: the closed loop settles at
``|phi| < 0.2``, and the longer it learns there the worse the model extrapolates (the curve).
"""
from __future__ import annotations

import argparse
import copy
import time
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from torch_rlmpc import History, LinearMPCProblem, LinearModel, ParametricMPC, Trainer, TrainerConfig
from torch_rlmpc.cases import pendulum as pd

HIDDEN = 16
STEPS = 500
HORIZON = 5
EXPLORATION = 0.3


class AffineMLP(nn.Module):
    """``A x + B u + b + MLP(x, u)`` (float64): the affine part a :class:`~torch_rlmpc.LinearModel`, the MLP
    ``(nx + nu) -> hidden (tanh) -> nx`` without an output bias (``b`` is the offset), its output layer
    zero at the start, so that the model starts as its affine part."""

    def __init__(self, A, B, b, hidden: int = HIDDEN):
        super().__init__()
        self.affine = LinearModel(A, B, b)
        nx, nu = self.affine.B.shape
        self.mlp = nn.Sequential(nn.Linear(nx + nu, hidden), nn.Tanh(), nn.Linear(hidden, nx, bias=False)).double()
        nn.init.zeros_(self.mlp[2].weight)

    def forward(self, x: Tensor, u: Tensor) -> Tensor:
        return self.affine(x, u) + self.mlp(torch.cat([x, u], -1))


def nominal_linearisation(params: Sequence[float] = pd.SCENARIOS["nominal"]):
    """``(A, B, b)`` of the pendulum's Euler step with ``(a, c, k, d)`` linearised at ``x = 0, u = 0``."""
    a, c, k, d = params
    A = [[1.0, pd.DT], [-pd.DT * a, 1.0 - pd.DT * c]]
    return A, [[0.0], [pd.DT * k]], [0.0, pd.DT * d]


BROAD = ((-0.3, 1.2), (-2.0, 2.0))
"""The held-out states of the case's tests (tests/test_learn_nonlinear.py): ``phi``, ``w`` ranges."""
NEAR = ((-0.2, 0.6), (-1.0, 1.0))
"""Held-out states near the closed loop's (it starts at ``phi = 0.5`` and settles near ``phi = 0``)."""


def held_out(box=BROAD, n: int = 400, seed: int = 12345):
    """Transitions of the true plant from uniform states in ``box`` and inputs in [-1, 1] (its own
    seed, never seen by the learning): ``(x (n, 2), u (n, 1), x+ (n, 2))``."""
    g = np.random.default_rng(seed)
    X = np.stack([g.uniform(*box[0], n), g.uniform(*box[1], n)], -1)
    U = g.uniform(-1.0, 1.0, (n, 1))
    X2 = pd.step_true(X, U, g.uniform(pd.NOISE_LOW, pd.NOISE_HIGH, n))
    return torch.from_numpy(X), torch.from_numpy(U), torch.from_numpy(X2)


def prediction_rms(model: nn.Module, data) -> float:
    """The one-step prediction RMS of ``model`` on ``data`` (over both coordinates)."""
    x, u, x2 = data
    with torch.no_grad():
        return float((model(x, u) - x2).pow(2).mean().sqrt())


@dataclass
class NeuralResult:
    """What :func:`run` measured, per held-out set (``"broad"``, ``"near"``): the one-step prediction
    RMS of the model before learning, after it (one per run), every ``every`` steps on the way
    (``curve[k] (len(steps), R)`` at ``steps``) and of the true model; the stage cost of the first and
    last ``window`` steps (one per run); the history and the learning's wall time."""

    before: Dict[str, float]
    after: Dict[str, np.ndarray]
    truth: Dict[str, float]
    steps: List[int]
    curve: Dict[str, np.ndarray]
    cost_first: np.ndarray
    cost_last: np.ndarray
    window: int
    history: History
    wall_s: float


def run(steps: int = STEPS, horizon: int = HORIZON, strategy: str = "svd", runs: int = 1, seed: int = 0,
        hidden: int = HIDDEN, exploration: float = EXPLORATION, n_test: int = 400, every: int = 100) -> NeuralResult:
    """Learn the affine + MLP model (and the cost) on the pendulum and measure the model's one-step
    prediction error on held-out transitions before, during (every ``every`` steps) and after.

    The learning is :func:`torch_rlmpc.learn`'s (the same Trainer, config and seeds), run by the Trainer
    itself so that a callback can measure the model on the way.

    Args:
        steps: closed-loop steps; horizon: the MPC's (the case's is 10); strategy: a key of
            :data:`torch_rlmpc.STRATEGIES` (one with a SYSID part identifies the model); runs: runs
            (seeds ``seed .. seed + runs - 1``, each its own copy of the model); seed: also the MLP's
            initialisation; hidden: the MLP's width; exploration: the gaussian exploration's standard
            deviation (it excites the plant: the data the model is fitted on); n_test: held-out
            transitions per set; every: the curve's period in steps.
    """
    problem = LinearMPCProblem(**{**pd.PROBLEM.to_dict(), "horizon": horizon})
    torch.manual_seed(seed)                      # the MLP's first layer: torch's default initialisation
    model = AffineMLP(*nominal_linearisation(), hidden=hidden)
    mpc = ParametricMPC(problem, model=model, tol=1e-9, max_iter=30)
    sets = {"broad": held_out(BROAD, n_test), "near": held_out(NEAR, n_test)}
    before = {k: prediction_rms(model, d) for k, d in sets.items()}
    probe = copy.deepcopy(mpc)                   # the model at a run's current theta

    def measure(theta) -> Dict[str, np.ndarray]:
        out = {k: np.zeros(runs) for k in sets}
        for r in range(runs):
            probe.set_theta(theta[r])
            for k, d in sets.items():
                out[k][r] = prediction_rms(probe.model, d)
        return out

    at, curve = [], {k: [] for k in sets}

    def callback(tr: Trainer) -> None:
        if tr.t % every == 0 or tr.t == steps:
            at.append(tr.t)
            for k, v in measure(tr.theta).items():
                curve[k].append(v)

    cfg = TrainerConfig(steps=steps, seed=seed, exploration="gaussian", exploration_scale=exploration)
    theta = mpc.theta().detach().unsqueeze(0).expand(runs, -1).clone()
    t0 = time.perf_counter()
    trainer = Trainer(mpc, theta, [pd.PendulumEnv() for _ in range(runs)], [strategy] * runs,
                      [seed + r for r in range(runs)], cfg)
    history = trainer.run(callback=callback)
    wall = time.perf_counter() - t0
    after = measure(torch.as_tensor(history.theta))
    truth = {k: prediction_rms(pd.PendulumModel(pd.TRUE_PARAMS), d) for k, d in sets.items()}
    w = max(1, min(100, steps // 4))
    c = history.stage_cost
    return NeuralResult(before, after, truth, at, {k: np.array(v) for k, v in curve.items()},
                        np.nanmean(c[:, :w], axis=1), np.nanmean(c[:, -w:], axis=1), w, history, wall)


def _numbers(v) -> str:
    return ", ".join(f"{x:.3g}" for x in np.atleast_1d(v))


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.neural_model", description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=STEPS, help=f"closed-loop steps (default {STEPS})")
    p.add_argument("--horizon", type=int, default=HORIZON, help=f"the MPC's horizon (default {HORIZON})")
    p.add_argument("--strategy", default="svd", help="a strategy with a SYSID part (default svd)")
    p.add_argument("--runs", type=int, default=1, help="runs, one seed each (default 1)")
    p.add_argument("--seed", type=int, default=0, help="the first run's seed and the MLP's (default 0)")
    p.add_argument("--hidden", type=int, default=HIDDEN, help=f"the MLP's width (default {HIDDEN})")
    p.add_argument("--exploration", type=float, default=EXPLORATION,
                   help=f"gaussian exploration's standard deviation (default {EXPLORATION})")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    r = run(args.steps, args.horizon, args.strategy, args.runs, args.seed, args.hidden, args.exploration)
    h = r.history
    print(f"A x + B u + b + MLP(x, u), MLP 3-{args.hidden}-2 tanh; {args.strategy}, horizon {args.horizon}, "
          f"{args.steps} steps, exploration {args.exploration}, {args.runs} run(s): {r.wall_s:.0f} s")
    for k, box in (("broad", BROAD), ("near", NEAR)):
        print(f"held-out one-step RMS, phi in {box[0]}, w in {box[1]}: before {r.before[k]:.3g}, after "
              f"{_numbers(r.after[k])} (the true model's: {r.truth[k]:.3g}, the noise); at steps "
              + ", ".join(f"{t}: {_numbers(v)}" for t, v in zip(r.steps, r.curve[k])))
    print(f"stage cost, first {r.window} steps {_numbers(r.cost_first)}, last {r.window} {_numbers(r.cost_last)}; "
          f"solver failures {h.solver_failures.tolist()}, rejected steps {h.rejected_steps.tolist()}, "
          f"lost {(h.terminated_at >= 0).tolist()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
