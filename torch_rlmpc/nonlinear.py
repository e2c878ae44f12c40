"""NonlinearMPC: an MPC whose model is any ``nn.Module``, as an nn.Module giving V(s), Q(s, a), pi(s), predictions and J_Q.

The nonlinear counterpart of :class:`~torch_rlmpc.mpc.ParametricMPC` (``ParametricMPC(problem,
model=model)`` builds one): the problem's fixed data (sizes, horizon, discount, stage cost, bounds)
from a :class:`~torch_rlmpc.problem.LinearMPCProblem`, the learned cost parameters ``V0, f, S,
x_lb, x_ub`` as this module's parameters, and the dynamics from ``model`` (a submodule that owns
its parameters). theta is their flat concatenation (:class:`~torch_rlmpc.sqp.layout.ThetaLayout`:
the model's parameters in the place of ``A, B, b``). Every solve is the SQP of :mod:`torch_rlmpc.sqp`.
"""
from __future__ import annotations

import warnings
from typing import Optional, Union

import numpy as np
import torch
from torch import Tensor, nn

from torch_rlmpc.problem import LinearMPCProblem
from torch_rlmpc.qp.status import MPCSolveError, MPCSolveWarning, SolveStatus, describe_failures
from torch_rlmpc.solvers.registry import Backend, get_backend
from torch_rlmpc.sqp.layout import COST_NAMES, ThetaLayout
from torch_rlmpc.sqp.loop import SQPSettings, solve_sqp
from torch_rlmpc.sqp.models import ModelFunction
from torch_rlmpc.sqp.result import SQPResult, sqp_result
from torch_rlmpc.sqp.sensitivity import attach_value, value_jacobian
from torch_rlmpc.terminal import dare_terminal_cost, project_psd
from torch_rlmpc.transforms import refuse_vmap, transform_active, vmapped
from torch_rlmpc.validation import check_device, check_solve_memory, real_tensor

ON_FAILURE = ("flag", "warn", "raise")


def _batch(name: str, x, width: int) -> Tensor:
    x = real_tensor(name, x, f"a tensor of shape (B, {width})")
    if x.dim() != 2 or x.shape[1] != width or x.shape[0] < 1:
        raise ValueError(f"{name} must have shape (B, {width}) with B >= 1, got {tuple(x.shape)}")
    # under vmap the values are unknown here (predict is vmap-able; the solves refuse vmap first)
    if not vmapped(x) and not bool(torch.isfinite(x.detach()).all()):
        raise ValueError(f"{name} contains NaN or inf; every entry must be finite")
    return x.to(torch.float64)


def _initial(name: str, value, shape) -> Tensor:
    t = real_tensor(name, value, f"an array of shape {shape}").to(torch.float64)
    if t.numel() != int(np.prod(shape)) or (t.dim() > 1 and tuple(t.shape) != tuple(shape)):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} contains NaN or inf; every entry must be finite")
    return t.reshape(shape).clone()


class NonlinearMPC(nn.Module):
    """A parametric MPC with a model of one's own, solved by SQP on the QP layer.

    Args:
        problem: the fixed data (its ``A, B, b`` entries of theta are not used: the model owns the dynamics).
        model: an ``nn.Module`` with ``forward(x (B, nx), u (B, nu)) -> (B, nx)``, float64 parameters.
        backend: the QP backend of the subproblems (a name or a :class:`~torch_rlmpc.solvers.registry.Backend`).
        on_failure: ``"flag"``, ``"warn"`` or ``"raise"`` as for :class:`~torch_rlmpc.mpc.ParametricMPC`.
        max_iter: SQP iterations per solve at most; tol: the nonlinear KKT residual of convergence.
        dtype: ``torch.float64`` only (for now).
        **initial: the cost parameters ``V0 (1,)``, ``f (nx+nu,)``, ``S (nx, nx)``, ``x_lb``, ``x_ub (nx,)``;
            S defaults to the DARE solution of the model's linearisation at ``x = 0, u = 0``, the rest to zeros.

    Gradients: ``value`` (V or Q) carries dV/d(theta, s, a) for autograd (the envelope sensitivity
    of the Lagrangian at the converged point, :mod:`torch_rlmpc.sqp.sensitivity`); actions and
    trajectories carry none. Samples that are not OK carry no gradient.
    """

    def __init__(self, problem: LinearMPCProblem, *, model: nn.Module, backend: Union[str, Backend] = "active",
                 on_failure: str = "flag", max_iter: int = 50, tol: float = 1e-10, dtype: torch.dtype = torch.float64,
                 **initial):
        super().__init__()
        if not isinstance(problem, LinearMPCProblem):
            raise TypeError(f"problem must be a LinearMPCProblem, got {type(problem).__name__}")
        if dtype != torch.float64:
            raise TypeError(f"a nonlinear MPC runs in torch.float64 only (for now), got {dtype}")
        if on_failure not in ON_FAILURE:
            raise ValueError(f"on_failure must be one of {list(ON_FAILURE)}, got {on_failure!r}")
        self.problem, self.on_failure = problem, on_failure
        self.model = model
        self.function = ModelFunction(model, problem.nx, problem.nu)
        self.layout = ThetaLayout(problem, self.function)
        self.backend = get_backend(backend)
        self.settings = SQPSettings(max_iter=max_iter, tol=tol)
        unknown = sorted(set(initial) - set(COST_NAMES))
        if unknown:
            raise ValueError(f"unknown parameter {unknown[0]!r}; the cost parameters are {list(COST_NAMES)} (the "
                             f"model owns the dynamics' parameters)")
        shapes = self.layout.shapes
        for name in COST_NAMES:
            value = _initial(name, initial[name], shapes[name]) if name in initial else None
            if value is None and name == "S":
                value = torch.as_tensor(self._dare_S())
            if value is None:
                value = torch.zeros(shapes[name], dtype=torch.float64)
            self.register_parameter(name, nn.Parameter(value))

    def _dare_S(self) -> np.ndarray:
        pb = self.problem
        zx, zu = torch.zeros(1, 1, pb.nx, dtype=torch.float64), torch.zeros(1, 1, pb.nu, dtype=torch.float64)
        _, A, B = self.function.jacobians(self.function.flat().detach().unsqueeze(0), zx, zu)
        return dare_terminal_cost(A[0, 0].numpy(), B[0, 0].numpy(), np.array(pb.state_cost), np.array(pb.input_cost))

    # ---- parameters -------------------------------------------------------------------------
    def theta(self) -> Tensor:
        """The flat parameter vector ``(p,)`` (layout: :class:`~torch_rlmpc.sqp.layout.ThetaLayout`),
        differentiable in the cost parameters and the model's (read from ``_parameters``: the same
        tensors as the attributes, without ``nn.Module.__getattr__``)."""
        ps = self._parameters
        return torch.cat([ps["V0"], ps["f"], ps["S"].reshape(-1), self.function.flat(), ps["x_lb"], ps["x_ub"]])

    @torch.no_grad()
    def set_theta(self, theta: Tensor) -> None:
        """Overwrite the cost parameters and the model's from a flat ``(p,)`` vector (S projected to PSD)."""
        theta = self._theta(theta, 1)[0]
        sl = self.layout.slices
        for name in COST_NAMES:
            getattr(self, name).copy_(theta[sl[name]].reshape(self.layout.shapes[name]))
        for p, value in zip(self.model.parameters(), self.function.unflatten(theta[self.layout.model_slice]).values()):
            p.copy_(value)
        self.S.copy_(project_psd(self.S))

    def _theta(self, theta, batch: int) -> Tensor:
        p = self.layout.num_params
        theta = real_tensor("theta", theta, f"a float tensor of shape ({p},) or (B, {p})")
        given = tuple(theta.shape)
        if theta.dim() == 1:
            theta = theta.unsqueeze(0)
        if theta.dim() != 2 or theta.shape[1] != p or theta.shape[0] not in (1, batch):
            raise ValueError(f"theta must have shape ({p},), (1, {p}) or ({batch}, {p}), got {given}")
        if not vmapped(theta) and not bool(torch.isfinite(theta.detach()).all()):     # (predict under vmap)
            raise ValueError("theta contains NaN or inf; every parameter must be finite")
        return theta.to(torch.float64).expand(batch, p)

    def _refuse_vmap(self, call: str, *tensors) -> None:
        """One clear error when a solve meets ``torch.func.vmap`` (:func:`~torch_rlmpc.transforms.vmap_message`,
        the linear module's): the SQP and its active-set QP solver branch on the data. Outside every
        ``torch.func`` transform nothing is batched: the walk over the parameters is skipped."""
        if transform_active():
            refuse_vmap(f"{type(self).__name__}.{call}", *tensors, *self.parameters())

    def _inputs(self, state, action, theta, call: str = "forward"):
        pb = self.problem
        self._refuse_vmap(call, state, action, theta)
        check_device("the module's parameter S", self.S)
        state = _batch("state", state, pb.nx)
        n = state.shape[0]
        if action is not None:
            action = _batch("action", action, pb.nu)
            if action.shape[0] != n:
                raise ValueError(f"action has batch size {action.shape[0]} but state has {n}; they must match")
            lo, hi = pb.tensor("u_lower"), pb.tensor("u_upper")
            if bool(((action.detach() < lo - 1e-12) | (action.detach() > hi + 1e-12)).any()):
                raise ValueError(f"action must lie within the hard input bounds [{list(pb.u_lower)}, {list(pb.u_upper)}]")
        check_solve_memory(pb, n, dense=self.backend.dense_qps(pb, n))
        th = self.theta()[None].expand(n, -1) if theta is None else self._theta(theta, n)
        return state, action, th

    def _first_inputs(self, inputs, n: int) -> Optional[Tensor]:
        """Check a first-iterate guess: None or ``(n, N, nu)``."""
        if inputs is None:
            return None
        pb = self.problem
        inputs = real_tensor("inputs", inputs, "a tensor of shape (B, N, nu)").to(torch.float64).detach()
        if tuple(inputs.shape) != (n, pb.horizon, pb.nu):
            raise ValueError(f"inputs must have shape ({n}, {pb.horizon}, {pb.nu}), got {tuple(inputs.shape)}")
        if not bool(torch.isfinite(inputs).all()):
            raise ValueError("inputs contains NaN or inf; every entry must be finite")
        return inputs

    def _report(self, res: SQPResult) -> None:
        if self.on_failure == "flag" or bool((res.status == int(SolveStatus.OK)).all()):
            return
        msg, idx = describe_failures(res.status, res.reason, res.residual)
        if self.on_failure == "raise":
            st, rs = res.status.cpu(), res.reason.cpu()
            raise MPCSolveError(msg, idx, [int(st[i]) for i in idx], [int(rs[i]) for i in idx])
        warnings.warn(msg, MPCSolveWarning, stacklevel=3)

    # ---- evaluation --------------------------------------------------------------------------
    def forward(self, state, action=None, *, theta: Optional[Tensor] = None, inputs: Optional[Tensor] = None,
                warm_start: Optional[Tensor] = None) -> SQPResult:
        """Solve the nonlinear MPC for a batch of states by SQP.

        Args:
            state: ``(B, nx)``; action: ``(B, nu)`` for Q(s, a), or None for V(s).
            theta: optional ``(p,)`` or ``(B, p)`` parameter override.
            inputs: optional ``(B, N, nu)`` first-iterate inputs (e.g. ``previous.shifted()``).
            warm_start: optional ``(B, m)`` bool active set of the first QP.
        Returns:
            :class:`~torch_rlmpc.sqp.result.SQPResult`; ``value`` is V(s) or Q(s, a).
        """
        state, action, th = self._inputs(state, action, theta)
        inputs = self._first_inputs(inputs, state.shape[0])
        out = solve_sqp(self.layout, th, state, action, self.backend, self.settings, inputs, warm_start)
        value = out.value
        if torch.is_grad_enabled() and (th.requires_grad or state.requires_grad
                                        or (action is not None and action.requires_grad)):
            value = attach_value(self.layout, th, state, action, out)
        res = sqp_result(out, value, self.problem)
        self._report(res)
        return res

    def value(self, state, *, theta=None):
        """V(s): ``(B,)``."""
        self._refuse_vmap("value", state, theta)
        return self(state, theta=theta).value

    def q_value(self, state, action, *, theta=None):
        """Q(s, a): ``(B,)``."""
        self._refuse_vmap("q_value", state, action, theta)
        return self(state, action, theta=theta).value

    def policy(self, state, *, theta=None):
        """pi(s) = u_0*: ``(B, nu)``."""
        self._refuse_vmap("policy", state, theta)
        return self(state, theta=theta).action

    def predict(self, x, u, *, theta: Optional[Tensor] = None) -> Tensor:
        """The model's prediction ``model(x, u)``: ``(B, nx)`` for x ``(B, nx)``, u ``(B, nu)``."""
        pb = self.problem
        x, u = _batch("x", x, pb.nx), _batch("u", u, pb.nu)
        if u.shape[0] != x.shape[0]:
            raise ValueError(f"u has batch size {u.shape[0]} but x has {x.shape[0]}; they must match")
        if theta is None:
            return self.model(x, u)
        th = self._theta(theta, x.shape[0])
        return self.function(self.layout.model_params(th), x.unsqueeze(1), u.unsqueeze(1))[:, 0]

    def jacobian(self, state, action=None, *, theta: Optional[Tensor] = None, inputs: Optional[Tensor] = None,
                 warm_start: Optional[Tensor] = None):
        """Values and their Jacobian with respect to theta, per sample: ``(values (B,), J (B, p), result)``
        (J by the Lagrangian at the converged point; NaN rows where not OK)."""
        state, action, th = self._inputs(state, action, theta, "jacobian")
        inputs = self._first_inputs(inputs, state.shape[0])
        out = solve_sqp(self.layout, th.detach(), state.detach(), None if action is None else action.detach(),
                        self.backend, self.settings, inputs, warm_start)
        J = value_jacobian(self.layout, th, state, action, out)
        res = sqp_result(out, out.value, self.problem)
        self._report(res)
        return res.value, J, res

    def model_jacobian(self, x, u, *, theta: Optional[Tensor] = None):
        """``(f (B, nx), J_f (B, nx, p))``: the model's prediction and its derivative in theta (zero
        outside the model's part), for system identification."""
        pb = self.problem
        x, u = _batch("x", x, pb.nx), _batch("u", u, pb.nu)
        th = self.theta().detach().unsqueeze(0).expand(x.shape[0], -1) if theta is None else self._theta(theta, x.shape[0])
        f, Jm = self.function.parameter_jacobian(self.layout.model_params(th), x, u)
        J = th.new_zeros(x.shape[0], pb.nx, self.layout.num_params)
        J[:, :, self.layout.model_slice] = Jm
        return f, J

    def extra_repr(self) -> str:
        pb = self.problem
        return (f"nx={pb.nx}, nu={pb.nu}, horizon={pb.horizon}, p={self.layout.num_params}, "
                f"backend={self.backend.name!r}, max_iter={self.settings.max_iter}")
