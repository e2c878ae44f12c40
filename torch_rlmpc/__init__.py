"""torch_rlmpc: learning model predictive controllers from data (Q-learning + online system identification)."""
from .problem import LinearMPCProblem, PARAM_NAMES, RowLayout
from .qp import MPCQP, build_qp, predict
from .kkt import FailureReason, MPCSolveError, MPCSolveWarning, QPSolution, SolveStatus, kkt_residual
from .backends import BACKENDS, Backend, ActiveSetBackend, IPMBackend, QpthBackend, DAQPBackend, get_backend, solve
from .functional import MPCResult, solve_mpc
from .jacobians import model_jacobian, value_jacobian
from .mpc import ParametricMPC, dare_terminal_cost, project_psd
from .steps import gauss_newton_step, model_residuals, td_errors
from .combine import STRATEGIES, get_strategy
from .history import History, moving_average
from .trainer import Trainer, TrainerConfig
from .learn import LearnResult, learn
from . import paper, pointmass  # the cases: paper registers its preset
from . import presets

__all__ = [
    "LinearMPCProblem", "PARAM_NAMES", "RowLayout", "MPCQP", "build_qp", "predict", "QPSolution", "SolveStatus",
    "FailureReason", "MPCSolveError", "MPCSolveWarning",
    "kkt_residual", "BACKENDS", "Backend", "ActiveSetBackend", "IPMBackend", "QpthBackend", "DAQPBackend",
    "get_backend", "solve", "MPCResult", "solve_mpc", "model_jacobian", "value_jacobian", "ParametricMPC",
    "dare_terminal_cost", "project_psd", "gauss_newton_step", "model_residuals", "td_errors", "STRATEGIES",
    "get_strategy", "History", "moving_average", "Trainer", "TrainerConfig", "LearnResult", "learn",
    "paper", "pointmass", "presets",
]
