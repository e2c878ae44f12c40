"""The case studies the study CLI runs: each a problem, its initial models, its plant and its truth."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Dict, Optional, Sequence, Tuple

import numpy as np
import torch

from torch_rlmpc import ActiveSetBackend, LinearMPCProblem, ParametricMPC
from torch_rlmpc.cases import paper
from torch_rlmpc.cases import pendulum as pend
from torch_rlmpc.cases import pointmass as pm


@dataclass(frozen=True)
class CaseStudy:
    """One case study: everything the study needs to build its runs."""

    name: str
    problem: LinearMPCProblem
    scenarios: Dict[str, Dict[str, np.ndarray]]   # scenario -> initial parameters by name
    make_env: Callable[[Sequence[float]], object]  # x0 -> a fresh gymnasium.Env
    true_model: object   # (A, B, b) of a linear case; a nonlinear case's true parameters by name
    x0: Tuple[float, ...]
    state_labels: Tuple[str, ...]
    description: str
    backend: Optional[object] = None   # the default backend's settings for this case (None: the library's)
    divergence_cost: float = math.inf  # a run whose last 100 steps cost at least this on average has diverged
    bounds: Optional[Dict[str, Tuple[Optional[float], Optional[float]]]] = None   # the study's default --bounds
    make_mpc: Optional[Callable[[str], object]] = None   # a nonlinear case: scenario -> its NonlinearMPC
    model_label: str = "[A,B,b]"   # the model's parameters as the figures' parameter-error axis names them

    def initial_theta(self, scenario: str) -> torch.Tensor:
        """The flat initial parameters ``(p,)`` of a scenario (S from the DARE, as ParametricMPC does)."""
        if self.make_mpc is not None:
            return self.make_mpc(scenario).theta().detach()
        return ParametricMPC(self.problem, **self.scenarios[scenario]).theta().detach()

    @property
    def learner(self):
        """What a :class:`~torch_rlmpc.learning.trainer.Trainer` of this case takes as its problem: the
        problem (a linear case), or a nonlinear case's MPC (its model and SQP settings; every scenario
        has the same model class, so the runs differ only in theta)."""
        return self.problem if self.make_mpc is None else self.make_mpc(next(iter(self.scenarios)))


@dataclass(frozen=True)
class RunSpec:
    """One learning run of a study: its initial model (scenario), strategy and seed."""

    scenario: str
    strategy: str
    seed: int


def _paper() -> CaseStudy:
    return CaseStudy("paper", paper.PROBLEM, paper.SCENARIOS, lambda x0: paper.PaperPlant(x0), paper.true_model(),
                     paper.DEFAULT_X0, ("x_1", "x_2"),
                     "the paper's 2-state, 1-input system (N = 10)",
                     divergence_cost=10.0,   # about the cost level of the poor model's first 100 steps
                     bounds=paper.PARAM_BOUNDS)


def _pointmass() -> CaseStudy:
    # 40 free inputs: more active-set iterations are cheaper than handing the stragglers to DAQP one
    # QP at a time (measured on the study's QPs, batched torch loop: update solves 131 ms with 20
    # iterations vs 342 ms with 3 at R x B = 200; the paper's 10-input QPs are fastest with 3); the
    # compiled loop gets the same 20
    return CaseStudy("pointmass", LinearMPCProblem(**pm.problem_kwargs()), pm.SCENARIOS,
                     lambda x0: pm.PointMassEnv(x0), pm.true_model(), tuple(pm.DEFAULT_X0),
                     ("p_x", "p_y", "v_x", "v_y"),
                     "a point mass in the plane pushed by a wind vortex (4 states, 2 inputs, N = 20)",
                     backend=ActiveSetBackend(max_iter=20, compiled_max_iter=20))


def _pendulum_mpc(scenario: str):
    return ParametricMPC(pend.PROBLEM, model=pend.initial_model(scenario))


def _pendulum() -> CaseStudy:
    scenarios = {name: {"p": np.array(v, dtype=np.float64)} for name, v in pend.SCENARIOS.items()}
    return CaseStudy("pendulum", pend.PROBLEM, scenarios, lambda x0: pend.PendulumEnv(x0), pend.true_model(),
                     pend.DEFAULT_X0, (r"\phi", r"\omega"),
                     "a damped pendulum kept above an angle bound, nonlinear model solved by SQP (N = 10)",
                     divergence_cost=10.0, make_mpc=_pendulum_mpc, bounds=pend.PARAM_BOUNDS,
                     model_label="[" + ",".join(pend.PARAM_NAMES) + "]")


CASES: Dict[str, Callable[[], CaseStudy]] = {"paper": _paper, "pointmass": _pointmass, "pendulum": _pendulum}


def get_case(name: str) -> CaseStudy:
    """The case study ``name``; raises ValueError listing the valid names."""
    try:
        return CASES[name]()
    except (KeyError, TypeError):
        raise ValueError(f"unknown problem {name!r}; valid problems: {','.join(CASES)}") from None

