"""The functional layer: the MPC as pure functions of ``theta (B, p)``, states and actions.

    from torch_rlmpc.functional import solve_mpc, value_jacobian, model_jacobian, predict

``solve_mpc(theta, state, action, problem, backend)`` solves a batch (one parameter set per sample)
and returns an :class:`MPCResult`; ``value_jacobian`` gives V or Q with its Jacobian J_Q in theta;
``model_jacobian`` the model's prediction with J_f; ``predict`` the prediction alone. The module
:class:`~torch_rlmpc.ParametricMPC` is a thin ``nn.Module`` over these. Nothing in the library
imports this module: it only gathers the functions from where they are defined.
"""
from torch_rlmpc.jacobians import model_jacobian, value_jacobian
from torch_rlmpc.qp.condensed import predict
from torch_rlmpc.result import MPCResult
from torch_rlmpc.solve import solve_mpc

__all__ = ["solve_mpc", "value_jacobian", "model_jacobian", "predict", "MPCResult"]
