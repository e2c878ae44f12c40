"""torch_rlmpc: learning model predictive controllers from data (Q-learning + online system identification)."""
from .qp import MPCConfig, MPCQP, NUM_PARAMS, PARAM_SHAPES, build_qp, flatten_params, param_index, unflatten_params
from .solvers import BACKENDS, QPSolution, SolverSettings, SolveStatus, get_backend, solve
from .mpc import (SCENARIOS, MPCResult, ParametricMPC, dare_terminal_cost, get_scenario, initial_params,
                  project_psd, solve_mpc)
from .jacobians import model_jacobian, value_jacobian
from .steps import gauss_newton_step, model_residuals, td_errors
from .combine import STRATEGIES, get_strategy

__all__ = [
    "MPCConfig", "MPCQP", "NUM_PARAMS", "PARAM_SHAPES", "build_qp", "flatten_params", "param_index",
    "unflatten_params", "BACKENDS", "QPSolution", "SolverSettings", "SolveStatus", "get_backend", "solve",
    "SCENARIOS", "MPCResult", "ParametricMPC", "dare_terminal_cost", "get_scenario", "initial_params",
    "project_psd", "solve_mpc", "model_jacobian", "value_jacobian", "gauss_newton_step", "model_residuals",
    "td_errors", "STRATEGIES", "get_strategy",
]
