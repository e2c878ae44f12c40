"""The one hook through which the learning stack reads an MPC's model: :class:`LinearHook`, :class:`ModelHook`.

The trainer, PEM, the bounds, the logs and the checkpoints never read parameter names such as
``A, B, b``; they ask a hook for

- the layout of theta: ``num_params``, ``param_slices`` (name -> slice; ``"S"`` among them),
  ``model_slice`` (the model's part), ``param_labels()`` (one readable name per entry);
- the solves: :meth:`solve` (V(s) or Q(s, a), warm-started) and :meth:`value_jacobian` (values and J_Q);
- the model: :meth:`predict` ``f (n, nx)`` and :meth:`model_jacobian` ``(f, J_f (n, nx, p))``;
- the PEM window of its kind (:meth:`pem_window`) and the true parameters (:meth:`true_params`).

:class:`LinearHook` is the linear MPC's: it calls exactly the functions the trainer called before
(``solve_mpc``, ``jacobians.value_jacobian``, ``jacobians.model_jacobian``, ``condensed.predict`` and
the exact least-squares :class:`~torch_rlmpc.learning.pem.PEMWindow`), so the linear path is
unchanged bit for bit. :class:`ModelHook` is a :class:`~torch_rlmpc.nonlinear.NonlinearMPC`'s: SQP
solves, J_Q by the Lagrangian, J_f by autograd of the model, and the Gauss-Newton window
:class:`~torch_rlmpc.learning.pem_model.ModelWindow`.
"""
from __future__ import annotations

from typing import Dict, List, Optional

import numpy as np
import torch
from torch import Tensor

from torch_rlmpc.jacobians import model_jacobian, value_jacobian
from torch_rlmpc.learning.pem import PEMWindow
from torch_rlmpc.learning.pem_model import ModelWindow
from torch_rlmpc.nonlinear import NonlinearMPC
from torch_rlmpc.problem import LinearMPCProblem
from torch_rlmpc.qp.condensed import predict
from torch_rlmpc.solve import solve_mpc
from torch_rlmpc.sqp.loop import solve_sqp
from torch_rlmpc.sqp.result import sqp_result
from torch_rlmpc.sqp import sensitivity
from torch_rlmpc.validation import check_true_model, describe, real_array


class LinearHook:
    """The hook of a linear MPC (``A x + B u + b``, theta as :data:`~torch_rlmpc.problem.PARAM_NAMES`).

    Args:
        problem: the :class:`~torch_rlmpc.problem.LinearMPCProblem`.
    """

    kind = "linear"
    keeps_plans = False
    """Whether the update's solves start from stored plans (an SQP's first iterates)."""

    def __init__(self, problem: LinearMPCProblem):
        self.problem = problem
        self.nx, self.nu = problem.nx, problem.nu
        self.num_params = problem.num_params
        self.param_slices: Dict[str, slice] = problem.param_slices
        self.model_slice: slice = problem.model_slice

    def param_labels(self) -> List[str]:
        return self.problem.param_labels()

    def describe_model(self) -> Optional[Dict[str, object]]:
        """Plain data naming the model's parameters (None: the linear model, named by the problem)."""
        return None

    def solve(self, theta: Tensor, state: Tensor, action: Optional[Tensor], backend, warm_start=None,
              inputs: Optional[Tensor] = None):
        """The MPC at ``theta (n, p)``, ``state (n, nx)``, ``action (n, nu)`` or None: an
        :class:`~torch_rlmpc.result.MPCResult` (``inputs``, a first guess, is not needed by one QP)."""
        return solve_mpc(theta, state, action, self.problem, backend, warm_start=warm_start)

    def value_jacobian(self, theta: Tensor, state: Tensor, action: Optional[Tensor], backend, warm_start=None,
                       inputs: Optional[Tensor] = None):
        """``(values (n,), J_Q (n, p), result)`` (``inputs`` is not needed by one QP)."""
        return value_jacobian(theta, state, action, self.problem, backend, warm_start=warm_start)

    def predict(self, theta: Tensor, x: Tensor, u: Tensor) -> Tensor:
        """``f (n, nx)`` of ``theta (n, p)``, ``x (n, nx)``, ``u (n, nu)``."""
        return predict(theta, x, u, self.problem)

    def model_jacobian(self, theta: Tensor, x: Tensor, u: Tensor):
        """``(f (n, nx), J_f (n, nx, p))``."""
        return model_jacobian(theta, x, u, self.problem)

    def pem_window(self, runs: int, memory: float):
        """The PEM window: exact least squares for the linear model (its sufficient statistics)."""
        return PEMWindow(runs, self.problem, memory)

    def check_pem_state(self, sd, runs: int, memory: float) -> None:
        PEMWindow.check_state(sd, runs, self.nx, self.nu)

    def true_params(self, true_model) -> Optional[Tensor]:
        """``(A, B, b)`` of the plant as the flat model part ``(nx (nx + nu + 1),)``, or None."""
        return check_true_model(true_model, self.nx, self.nu)


class ModelHook:
    """The hook of a :class:`~torch_rlmpc.nonlinear.NonlinearMPC` (theta in its
    :class:`~torch_rlmpc.sqp.layout.ThetaLayout`, the model's parameters in the place of ``A, B, b``).

    Args:
        mpc: the nonlinear MPC (its problem, model, SQP settings; its own parameters are not read).
    """

    kind = "model"
    keeps_plans = True

    def __init__(self, mpc: NonlinearMPC):
        self.mpc = mpc
        self.layout, self.function, self.settings = mpc.layout, mpc.function, mpc.settings
        self.problem = mpc.problem
        self.nx, self.nu = self.problem.nx, self.problem.nu
        self.num_params = self.layout.num_params
        self.param_slices: Dict[str, slice] = dict(self.layout.slices)
        self.model_slice: slice = self.layout.model_slice

    def param_labels(self) -> List[str]:
        return self.layout.labels()

    def describe_model(self) -> Dict[str, object]:
        """``{"names": [...], "shapes": [[...], ...]}``: the model's parameters as plain data."""
        return {"names": list(self.function.names), "shapes": [list(s) for s in self.function.shapes]}

    def solve(self, theta: Tensor, state: Tensor, action: Optional[Tensor], backend, warm_start=None,
              inputs: Optional[Tensor] = None):
        """The SQP at ``theta (n, p)``, ``state (n, nx)``, ``action (n, nu)`` or None, from the first
        inputs ``inputs (n, N, nu)`` (or zeros): an :class:`~torch_rlmpc.sqp.result.SQPResult`."""
        out = solve_sqp(self.layout, theta, state, action, backend, self.settings, inputs, warm_start)
        return sqp_result(out, out.value, self.problem)

    def value_jacobian(self, theta: Tensor, state: Tensor, action: Optional[Tensor], backend, warm_start=None,
                       inputs: Optional[Tensor] = None):
        """``(values (n,), J_Q (n, p), result)``: J_Q by the Lagrangian at the converged point (the SQP
        from the first inputs ``inputs (n, N, nu)``, or zeros)."""
        out = solve_sqp(self.layout, theta, state, action, backend, self.settings, inputs, warm_start)
        J = sensitivity.value_jacobian(self.layout, theta, state, action, out)
        res = sqp_result(out, out.value, self.problem)
        return res.value, J, res

    def predict(self, theta: Tensor, x: Tensor, u: Tensor) -> Tensor:
        """``f (n, nx)``: the model at ``x (n, nx)``, ``u (n, nu)`` with ``theta (n, p)``'s model part."""
        with torch.no_grad():
            return self.function(self.layout.model_params(theta), x.unsqueeze(1), u.unsqueeze(1))[:, 0]

    def model_jacobian(self, theta: Tensor, x: Tensor, u: Tensor):
        """``(f (n, nx), J_f (n, nx, p))`` by autograd of the model (zero outside the model's columns)."""
        f, Jm = self.function.parameter_jacobian(self.layout.model_params(theta), x, u)
        J = theta.new_zeros(x.shape[0], self.nx, self.num_params)
        J[:, :, self.model_slice] = Jm
        return f, J

    def pem_window(self, runs: int, memory: float):
        """The PEM window: Gauss-Newton on the model's Jacobian over the stored transitions (exact
        statistics, O(1) per update, for a model affine in its parameters)."""
        return ModelWindow(runs, self.nx, self.nu, self.num_params, self.model_slice,
                           self.function.parameter_jacobian, memory, affine=self.function.affine)

    def check_pem_state(self, sd, runs: int, memory: float) -> None:
        ModelWindow.check_state(sd, runs, self.nx, self.nu, memory)

    def true_params(self, true_model) -> Optional[Tensor]:
        """A dict of the model's true parameter values (every name of ``model.named_parameters()``,
        each of its shape) as the flat model part ``(pm,)``, or None."""
        if true_model is None:
            return None
        names, shapes = self.function.names, self.function.shapes
        if not isinstance(true_model, dict) or set(true_model) != set(names):
            raise ValueError(f"true_model must be None or a dict of the model's parameters {names} (each of its "
                             f"shape), got {describe(true_model) if not isinstance(true_model, dict) else sorted(true_model)}")
        parts = []
        for name, shape in zip(names, shapes):
            arr = real_array(f"true_model[{name!r}]", true_model[name], f"an array of shape {shape}")
            if arr.size != int(np.prod(shape)) or (arr.ndim > 1 and arr.shape != tuple(shape)):
                raise ValueError(f"true_model[{name!r}] must have shape {tuple(shape)}, got {arr.shape}")
            if not np.isfinite(arr).all():
                raise ValueError(f"true_model[{name!r}] contains NaN or inf")
            parts.append(torch.from_numpy(np.ascontiguousarray(arr, dtype=np.float64).reshape(-1)))
        return torch.cat(parts) if parts else torch.zeros(0, dtype=torch.float64)


def hook_for(obj):
    """The hook of a :class:`~torch_rlmpc.problem.LinearMPCProblem` (the linear MPC's data) or of a
    :class:`~torch_rlmpc.nonlinear.NonlinearMPC`; a hook is returned as it is. TypeError otherwise."""
    if isinstance(obj, (LinearHook, ModelHook)):
        return obj
    if isinstance(obj, LinearMPCProblem):
        return LinearHook(obj)
    if isinstance(obj, NonlinearMPC):
        return ModelHook(obj)
    raise TypeError(f"problem must be a LinearMPCProblem or a NonlinearMPC, got {type(obj).__name__}")

