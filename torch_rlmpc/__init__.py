"""torch_rlmpc: learning model predictive controllers from data (Q-learning + online system identification)."""
from torch_rlmpc.problem import LinearMPCProblem, PARAM_NAMES, RowLayout
from torch_rlmpc.qp.condensed import MPCQP, build_qp, predict
from torch_rlmpc.qp.kkt import FailureReason, MPCSolveError, MPCSolveWarning, QPSolution, SolveStatus, kkt_residual
from torch_rlmpc.solvers.registry import (BACKENDS, Backend, ActiveSetBackend, IPMBackend, QpthBackend, DAQPBackend,
                                          get_backend, solve)
from torch_rlmpc.functional import MPCResult, solve_mpc
from torch_rlmpc.jacobians import model_jacobian, value_jacobian
from torch_rlmpc.mpc import ParametricMPC, dare_terminal_cost, project_psd
from torch_rlmpc.learning.steps import gauss_newton_step, model_residuals, td_errors
from torch_rlmpc.learning.combine import STRATEGIES, get_strategy
from torch_rlmpc.learning.history import History, moving_average
from torch_rlmpc.learning.trainer import Trainer, TrainerConfig
from torch_rlmpc.learning.learn import LearnResult, learn
from torch_rlmpc.cases import paper, pointmass  # the cases: paper registers its preset
from torch_rlmpc import presets

__all__ = [
    "LinearMPCProblem", "PARAM_NAMES", "RowLayout", "MPCQP", "build_qp", "predict", "QPSolution", "SolveStatus",
    "FailureReason", "MPCSolveError", "MPCSolveWarning",
    "kkt_residual", "BACKENDS", "Backend", "ActiveSetBackend", "IPMBackend", "QpthBackend", "DAQPBackend",
    "get_backend", "solve", "MPCResult", "solve_mpc", "model_jacobian", "value_jacobian", "ParametricMPC",
    "dare_terminal_cost", "project_psd", "gauss_newton_step", "model_residuals", "td_errors", "STRATEGIES",
    "get_strategy", "History", "moving_average", "Trainer", "TrainerConfig", "LearnResult", "learn",
    "paper", "pointmass", "presets",
]
