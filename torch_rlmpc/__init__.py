"""torch_rlmpc: learning model predictive controllers from data (Q-learning + online system identification).

The public surface is what a user's code needs: the problem and the MPC module, its result, statuses
and errors (``ParametricMPC(problem, model=module)`` is the :class:`NonlinearMPC` of a model of
one's own, solved by the SQP of :mod:`torch_rlmpc.sqp`), the backend registry (:func:`register_backend` adds one), the learning (``learn``, ``Trainer``, ``TrainerConfig``,
``History``, the strategies and :func:`register_strategy`) and the presets. The functional layer (``solve_mpc``, ``value_jacobian``,
``model_jacobian``, ``predict``) is :mod:`torch_rlmpc.functional`; everything else is internal to its
layer (``qp``, ``solvers``, ``learning``, ``cases``).
"""
from torch_rlmpc.problem import PARAM_NAMES, LinearMPCProblem
from torch_rlmpc.qp.status import FailureReason, MPCSolveError, MPCSolveWarning, SolveStatus
from torch_rlmpc.solvers.registry import (BACKENDS, ActiveSetBackend, Backend, DAQPBackend, IPMBackend, QpthBackend,
                                          get_backend, register_backend, unregister_backend)
from torch_rlmpc.result import MPCResult
from torch_rlmpc.mpc import ParametricMPC
from torch_rlmpc.nonlinear import NonlinearMPC
from torch_rlmpc.sqp.models import LinearModel
from torch_rlmpc.learning.combine import (STRATEGIES, Strategy, get_strategy, register_strategy,
                                         unregister_strategy)
from torch_rlmpc.learning.steps import gauss_newton_step
from torch_rlmpc.learning.history import History
from torch_rlmpc.learning.config import TrainerConfig
from torch_rlmpc.learning.trainer import Trainer
from torch_rlmpc.learning.learn import LearnResult, learn
from torch_rlmpc.cases import paper, pointmass      # the cases: importing them registers their presets
from torch_rlmpc import presets                     # after the cases, so that the registry is filled

__all__ = [
    "LinearMPCProblem", "PARAM_NAMES", "ParametricMPC", "NonlinearMPC", "LinearModel", "MPCResult", "SolveStatus", "FailureReason",
    "MPCSolveError", "MPCSolveWarning", "BACKENDS", "Backend", "get_backend", "ActiveSetBackend",
    "IPMBackend", "QpthBackend", "DAQPBackend", "register_backend", "unregister_backend", "learn", "LearnResult",
    "Trainer", "TrainerConfig", "History", "STRATEGIES", "Strategy", "get_strategy", "register_strategy",
    "unregister_strategy", "gauss_newton_step", "paper", "pointmass", "presets",
]
