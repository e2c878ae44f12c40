"""ParametricMPC: a linear MPC as an nn.Module giving V(s), Q(s, a), pi(s), predictions and Jacobians.

A thin module over the pure functions of :mod:`torch_rlmpc.solve`: it holds the problem, the
backend and the named parameters, validates inputs, and returns an
:class:`~torch_rlmpc.solve.MPCResult`.
"""
from __future__ import annotations

import warnings
from typing import Dict, Optional, Union

import numpy as np
import scipy.linalg
import torch
from torch import Tensor, nn

from torch_rlmpc.solvers.registry import Backend, get_backend
from torch_rlmpc.solve import MPCResult, compute_dtype, solve_mpc
from torch_rlmpc import presets
from torch_rlmpc.jacobians import value_jacobian
from torch_rlmpc.nonlinear import NonlinearMPC
from torch_rlmpc.qp.kkt import MPCSolveError, MPCSolveWarning, SolveStatus, describe_failures
from torch_rlmpc.problem import PARAM_NAMES, LinearMPCProblem
from torch_rlmpc.qp.condensed import predict as _predict
from torch_rlmpc import validation
from torch_rlmpc.validation import check_device, check_solve_memory, real_tensor
from torch_rlmpc.transforms import refuse_vmap, transform_active, vmap_message, vmapped
from torch_rlmpc.terminal import DARE_RESIDUAL_TOL, dare_terminal_cost, project_psd  # noqa: F401  (mpc.<name>, as before)


VMAP_MESSAGE = vmap_message("the MPC's solve (forward, value, q_value, policy, jacobian)")
"""Why a solve under ``torch.func.vmap`` is refused (see the README's section on the layer)."""


def _finite(name: str, x: Tensor, dtype, device) -> Tensor:
    # under vmap the values are unknown here (predict is vmap-able; the solves refuse vmap first)
    if not vmapped(x) and not bool(torch.isfinite(x.detach()).all()):
        raise ValueError(f"{name} contains NaN or inf; every entry must be finite")
    return x.to(dtype=dtype, device=device)


def _all_finite(x: Tensor) -> bool:
    """Whether every entry of ``x`` is finite: on its numpy view where it has one (a float64 or float32
    CPU tensor that needs no grad: two numpy calls, against three torch operations at a batch-1
    solve's scale; numpy has no bfloat16)."""
    if x.dtype in _NUMPY_FLOATS and x.device.type == "cpu" and not x.requires_grad and not x.is_conj():
        return bool(np.logical_and.reduce(np.isfinite(x.numpy()), None))
    return bool(x.isfinite().all())


_NUMPY_FLOATS = (torch.float64, torch.float32)


def _to_tensor(name: str, x, shape, dtype, device) -> Tensor:
    x = real_tensor(name, x, f"an array of numbers of shape {shape}")
    if tuple(x.shape) != tuple(shape):
        if x.numel() == int(np.prod(shape)) and x.dim() <= 1 and len(shape) == 1:
            x = x.reshape(shape)
        else:
            raise ValueError(f"{name} must have shape {tuple(shape)}, got {tuple(x.shape)}")
    return _finite(name, x, dtype, device)


def _check_batch(name: str, x, width: int, dtype, device, transformed: bool = True) -> Tensor:
    """``x`` as a finite ``(B, width)`` tensor (B >= 1) of ``dtype`` on ``device``, or one error line naming it.

    Outside ``torch.func`` transforms (``transformed`` False) a tensor that is one already is
    returned as it is after one finiteness test (what the checks below return for it: ``x.to`` is
    ``x``); the checks below judge everything else."""
    if (not transformed and isinstance(x, Tensor) and x.dtype == dtype and x.device == device and x.ndim == 2
            and x.shape[1] == width and x.shape[0] >= 1 and _all_finite(x)):
        return x
    x = real_tensor(name, x, f"a tensor of shape (B, {width})")      # floating point by the number rule
    if x.dim() != 2 or x.shape[1] != width or x.shape[0] < 1:
        raise ValueError(f"{name} must have shape (B, {width}) with B >= 1, got {tuple(x.shape)}")
    return _finite(name, x, dtype, device)


ON_FAILURE = ("flag", "warn", "raise")
"""The values of ``ParametricMPC(on_failure=...)``."""


class ParametricMPC(nn.Module):
    """A parametric linear MPC as a differentiable function approximator.

    With ``model=`` (an ``nn.Module`` mapping ``x (B, nx), u (B, nu)`` to ``(B, nx)``) the constructor
    returns a :class:`~torch_rlmpc.nonlinear.NonlinearMPC` instead (see :meth:`__new__`).

    Parameters (``nn.Parameter``, float64 by default), shapes from the problem:
    ``V0 (1,)``, ``f (nx+nu,)``, ``S (nx, nx)``, ``A (nx, nx)``, ``B (nx, nu)``, ``b (nx,)``,
    ``x_lb (nx,)``, ``x_ub (nx,)`` (flat order in ``problem.param_shapes``).

    Args:
        problem: a :class:`~torch_rlmpc.problem.LinearMPCProblem`; or None / a scenario name
            (``"nominal"``, ``"poor"``) for the paper's problem with that initial model
            (:mod:`torch_rlmpc.cases.paper`, through :mod:`torch_rlmpc.presets`).
        backend: a backend name (a key of :data:`torch_rlmpc.BACKENDS`: ``"active"``, the default,
            ``"ipm"``, ``"qpth"``, ``"daqp"``, or one added by :func:`torch_rlmpc.register_backend`) or a
            configured :class:`~torch_rlmpc.solvers.registry.Backend`.
        differentiate: ``"polish"`` (an exact re-solve on the active set in torch, any backend) or
            ``"native"`` (the backend's own backward; qpth), used when autograd needs the solution.
        dtype: of the parameters, inputs and results: ``torch.float64`` (default) or ``torch.float32``.
            Every QP is built and solved in float64 whatever this dtype (float32 arithmetic cannot
            certify these QPs' solutions); with float32 the parameters, inputs and results are
            rounded to float32, on every backend. Measured against float64 on the paper's MPC (64
            random states, both scenarios, every backend): values to 1e-6 relative, actions to 5e-8,
            gradients of the parameters to 2e-7 relative, J_Q rows to 5e-6 relative: the float32
            rounding of the inputs (tests/test_layer_trust.py). float16 / bfloat16 are refused (TypeError).
        on_failure: what a solve with samples that are not OK does: ``"flag"`` (default: only the
            result's ``status`` / ``reason`` say it; FAILED samples' results are NaN), ``"warn"``
            (also a :class:`~torch_rlmpc.qp.kkt.MPCSolveWarning` naming the samples and the reason) or
            ``"raise"`` (a :class:`~torch_rlmpc.qp.kkt.MPCSolveError` naming them instead of a result).
        **initial: initial parameters by name (arrays, lists or tensors of the shapes above). S
            defaults to the DARE solution for (A, B, Q, R), the others to zeros.

    Convexity: the QP uses the symmetric part of S; :meth:`project_` projects S onto the PSD cone. A
    sample whose S is not PSD (or whose condensed Hessian is not positive definite) is FAILED with
    that reason, without being solved.

    Trust: a sample is OK only when its point is the exact solution on a well-posed active set and
    passes a scaled KKT check (hard input bounds absolutely); under autograd only OK samples carry
    gradients, the others' are exactly zero (see :class:`~torch_rlmpc.qp.kkt.SolveStatus`).
    The problem and the backend travel with ``state_dict`` (as extra state) and with pickle; loading
    a state_dict of another problem raises ValueError.
    """

    def __new__(cls, *args, model: Optional[nn.Module] = None, **kwargs):
        """``ParametricMPC(problem, model=module, **initial)`` is a :class:`~torch_rlmpc.nonlinear.NonlinearMPC`
        (the model's parameters in the place of A, B, b; solved by SQP); without ``model`` this class."""
        if model is not None:
            return NonlinearMPC(*args, model=model, **kwargs)
        return super().__new__(cls)

    _gate = None
    """The (backend, problem, batch size, limit) of the last solve the memory gate passed (:meth:`_check_memory`)."""

    def __init__(self, problem: Union[LinearMPCProblem, str, None] = None, *, backend: Union[str, Backend] = "active",
                 differentiate: str = "polish", dtype: torch.dtype = torch.float64, on_failure: str = "flag",
                 model: None = None, **initial):
        super().__init__()
        if problem is None or isinstance(problem, str):
            scenario = problem or "nominal"
            initial = {**presets.initial_model("paper", scenario), **initial}
            problem, _ = presets.get("paper")
        if not isinstance(problem, LinearMPCProblem):
            raise TypeError(f"problem must be a LinearMPCProblem or a scenario name, got {type(problem).__name__}")
        self.problem = problem
        self.backend = get_backend(backend)
        if differentiate not in ("polish", "native"):
            raise ValueError(f"differentiate must be 'polish' or 'native', got {differentiate!r}")
        if differentiate == "native" and not self.backend.native_backward:
            raise ValueError(f"differentiate='native' needs a backend with its own backward (qpth), got {self.backend.name!r}")
        compute_dtype(dtype)
        if on_failure not in ON_FAILURE:
            raise ValueError(f"on_failure must be one of {list(ON_FAILURE)}, got {on_failure!r}")
        self.on_failure = on_failure
        self.differentiate = differentiate
        unknown = sorted(set(initial) - set(PARAM_NAMES))
        if unknown:
            raise ValueError(f"unknown parameter {unknown[0]!r}; the parameters are {list(PARAM_NAMES)}")
        shapes = problem.param_shapes
        values = {name: _to_tensor(name, initial[name], shapes[name], torch.float64, "cpu")
                  if name in initial else torch.zeros(shapes[name], dtype=torch.float64) for name in PARAM_NAMES}
        if "S" not in initial:
            values["S"] = torch.as_tensor(dare_terminal_cost(values["A"].numpy(), values["B"].numpy(),
                                                             np.array(problem.state_cost), np.array(problem.input_cost)))
        for name in PARAM_NAMES:
            self.register_parameter(name, nn.Parameter(values[name].to(dtype)))

    # ---- serialisation -----------------------------------------------------------------------
    def get_extra_state(self) -> Dict[str, object]:
        return {"problem": self.problem.to_dict(), "backend": self.backend.to_dict(),
                "differentiate": self.differentiate, "on_failure": self.on_failure}

    def set_extra_state(self, state) -> None:
        if not isinstance(state, dict) or "problem" not in state:
            raise ValueError("this state_dict holds no LinearMPCProblem; it was not written by ParametricMPC")
        other = LinearMPCProblem.from_dict(state["problem"])
        if other != self.problem:
            raise ValueError(f"the state_dict is of another problem ({other}) than this module's ({self.problem}); "
                             f"build the module with that problem first")
        self.backend = get_backend(state["backend"])
        self.differentiate = state.get("differentiate", self.differentiate)
        self.on_failure = state.get("on_failure", self.on_failure)

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                              error_msgs):
        # the parameters set_theta would refuse are refused here too, before any is copied
        for name in PARAM_NAMES:
            value = state_dict.get(prefix + name)
            if isinstance(value, Tensor) and value.is_floating_point() and not bool(torch.isfinite(value).all()):
                raise ValueError(f"the state_dict's parameter {name!r} contains NaN or inf; every parameter "
                                 f"must be finite")
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                                      error_msgs)

    # ---- parameters -------------------------------------------------------------------------
    @property
    def dtype(self) -> torch.dtype:
        return self.A.dtype

    @property
    def device(self) -> torch.device:
        return self.A.device

    def theta(self) -> Tensor:
        """The flat parameter vector, ``(p,)``, differentiable in the named parameters.

        Made afresh from the parameters' current values at every call (and so at every solve): no
        cache keyed on identity, storage or version counter, which writes through ``.data`` and
        ``torch.no_grad()`` edits do not all bump. It costs one concatenation of the parameters.
        """
        return self.problem.flatten(self._parameters)      # the registered parameters (functional_call swaps them here)

    @torch.no_grad()
    def set_theta(self, theta: Tensor) -> None:
        """Overwrite the named parameters from a flat ``(p,)`` vector (S is projected to PSD)."""
        theta = self._theta(theta, 1)[0]
        for name, value in self.problem.unflatten(theta).items():
            getattr(self, name).copy_(value)
        self.project_()

    @torch.no_grad()
    def project_(self, min_eig: float = 0.0) -> None:
        """Project S in place onto the symmetric PSD matrices."""
        self.S.copy_(project_psd(self.S, min_eig))

    def _theta(self, theta, batch: int) -> Tensor:
        """Check a parameter override ``(p,)``, ``(1, p)`` or ``(B, p)``; returns ``(B, p)``."""
        p = self.problem.num_params
        if not isinstance(theta, Tensor):
            raise TypeError(f"theta must be a tensor of shape (p,) or (B, p) with p={p}")
        theta = real_tensor("theta", theta, f"a float tensor of shape ({p},) or (B, {p})")
        given = tuple(theta.shape)
        if theta.dim() == 1:
            theta = theta.unsqueeze(0)
        if theta.dim() != 2 or theta.shape[1] != p or theta.shape[0] not in (1, batch):
            shapes = f"({p},) or (1, {p})" if batch == 1 else f"({p},), (1, {p}) or ({batch}, {p})"
            raise ValueError(f"theta must have shape {shapes}, got {given}")
        if not vmapped(theta) and not bool(torch.isfinite(theta.detach()).all()):     # (predict under vmap)
            raise ValueError("theta contains NaN or inf; every parameter must be finite")
        return theta.to(dtype=self.dtype, device=self.device).expand(batch, p)

    def _refuse_vmap(self, call: str, *tensors) -> None:
        """One clear error when a solve meets ``torch.func.vmap`` (:func:`~torch_rlmpc.transforms.vmap_message`);
        nothing to look at outside ``torch.func`` transforms."""
        if transform_active():
            refuse_vmap(f"{type(self).__name__}.{call}", *tensors, *self._parameters.values())

    def _inputs(self, state, action, theta=None, call: str = "forward"):
        """Check ``state (B, nx)`` and ``action (B, nu)`` or None (within the input bounds), refuse vmap
        and pass the memory gate; returns ``(state, action, transformed)``: them in the module's dtype
        and device, and whether a ``torch.func`` transform is active."""
        pb = self.problem
        transformed = transform_active()
        if transformed:
            self._refuse_vmap(call, state, action, theta)
        A = self._parameters["A"]                 # self.A (functional_call swaps it here), without __getattr__
        dtype, device = A.dtype, A.device
        if device.type != "cpu":
            check_device("the module's parameter A", A)
        state = _check_batch("state", state, pb.nx, dtype, device, transformed)
        if action is not None:
            action = _check_batch("action", action, pb.nu, dtype, device, transformed)
            if action.shape[0] != state.shape[0]:
                raise ValueError(f"action has batch size {action.shape[0]} but state has {state.shape[0]}; they must match")
            lo = pb.tensor("u_lower", dtype, device)
            hi = pb.tensor("u_upper", dtype, device)
            if bool(((action < lo - 1e-12) | (action > hi + 1e-12)).any()):     # (comparisons record no graph)
                raise ValueError(f"action must lie within the hard input bounds [{list(pb.u_lower)}, {list(pb.u_upper)}]")
        self._check_memory(state.shape[0])
        return state, action, transformed

    def _check_memory(self, n: int) -> None:
        """:func:`~torch_rlmpc.validation.check_solve_memory` of a batch of ``n`` on this backend, run again
        only when one of its inputs changed since it last passed: the backend (``dense_qps`` is a
        function of the problem and ``n``), the problem, ``n`` or ``validation.MAX_SOLVE_BYTES``."""
        be, pb = self.backend, self.problem
        key = (be, pb, n, validation.MAX_SOLVE_BYTES)
        if self._gate != key:                     # the same objects compare by identity: no dataclass __eq__
            check_solve_memory(pb, n, dense=be.dense_qps(pb, n))
            self._gate = key

    def _warm(self, warm_start, n: int, fixed_action: bool):
        """Check a warm start: None or a bool tensor ``(n, m)`` of the problem kind's rows."""
        if warm_start is None:
            return None
        m = self.problem.rows(fixed_action).m
        if not isinstance(warm_start, Tensor) or warm_start.dtype != torch.bool:
            got = warm_start.dtype if isinstance(warm_start, Tensor) else type(warm_start).__name__
            raise TypeError(f"warm_start must be a bool tensor of shape ({n}, {m}) (active sets), got {got}")
        if warm_start.shape != (n, m):
            raise ValueError(f"warm_start must have shape ({n}, {m}) (active sets of these problems), "
                             f"got {tuple(warm_start.shape)}")
        if warm_start.device.type != "cpu":
            check_device("warm_start", warm_start)
        return warm_start

    # ---- evaluation --------------------------------------------------------------------------
    def forward(self, state, action=None, *, theta: Optional[Tensor] = None,
                warm_start: Optional[Tensor] = None) -> MPCResult:
        """Solve the MPC for a batch of states.

        Args:
            state: ``(B, nx)`` states s.
            action: ``(B, nu)`` imposed first inputs a (within the input bounds) for Q(s, a); None for V(s).
            theta: optional parameter override, ``(p,)`` or ``(B, p)`` (one parameter set per sample);
                by default the module's own parameters.
            warm_start: optional ``(B, m)`` bool active sets, e.g. ``previous_result.active`` of
                nearby problems of the same kind; warm-startable backends start from them (a wrong
                guess costs time, never accuracy), the others ignore them.
        Returns:
            :class:`~torch_rlmpc.solve.MPCResult`; ``value`` is V(s) or Q(s, a), ``action`` pi(s) for V.
        """
        state, action, transformed = self._inputs(state, action, theta)
        n = state.shape[0]
        warm_start = self._warm(warm_start, n, action is not None)
        if theta is None:
            th = self.theta().unsqueeze(0)
            th = th if n == 1 else th.expand(n, -1)
        else:
            th = self._theta(theta, n)
        res = solve_mpc(th, state, action, self.problem, self.backend, self.differentiate, warm_start=warm_start,
                        transformed=transformed, warm_checked=True)
        self._report(res.status, res.reason, res.residual)
        return res

    def _report(self, status: Tensor, reason: Optional[Tensor], residual: Optional[Tensor]) -> None:
        """Act on samples that are not OK as ``on_failure`` says."""
        mode = self.on_failure
        if mode == "flag" or bool((status == int(SolveStatus.OK)).all()):
            return
        msg, idx = describe_failures(status, reason, residual)
        if mode == "raise":
            st = status.detach().cpu()
            rs = reason.detach().cpu() if reason is not None else st.new_zeros(st.shape)
            raise MPCSolveError(msg, idx, [int(st[i]) for i in idx], [int(rs[i]) for i in idx])
        warnings.warn(msg, MPCSolveWarning, stacklevel=3)

    def value(self, state, *, theta=None, with_status: bool = False):
        """V(s): ``(B,)`` (NaN where FAILED); with ``with_status`` the pair ``(values, status (B,))``."""
        self._refuse_vmap("value", state, theta)
        res = self(state, theta=theta)
        return (res.value, res.status) if with_status else res.value

    def q_value(self, state, action, *, theta=None, with_status: bool = False):
        """Q(s, a): ``(B,)`` (NaN where FAILED); with ``with_status`` the pair ``(values, status (B,))``."""
        self._refuse_vmap("q_value", state, action, theta)
        res = self(state, action, theta=theta)
        return (res.value, res.status) if with_status else res.value

    def policy(self, state, *, theta=None, with_status: bool = False):
        """pi(s) = u_0*: ``(B, nu)`` (NaN where FAILED); with ``with_status`` the pair ``(actions, status (B,))``."""
        self._refuse_vmap("policy", state, theta)
        res = self(state, theta=theta)
        return (res.action, res.status) if with_status else res.action

    def predict(self, x, u, *, theta: Optional[Tensor] = None) -> Tensor:
        """The model's prediction ``f_theta(x, u) = A x + B u + b``: ``(B, nx)`` for x ``(B, nx)``, u ``(B, nu)``."""
        pb = self.problem
        check_device("the module's parameter A", self.A)
        transformed = transform_active()
        x = _check_batch("x", x, pb.nx, self.dtype, self.device, transformed)
        u = _check_batch("u", u, pb.nu, self.dtype, self.device, transformed)
        if u.shape[0] != x.shape[0]:
            raise ValueError(f"u has batch size {u.shape[0]} but x has {x.shape[0]}; they must match")
        th = self.theta() if theta is None else self._theta(theta, x.shape[0])
        return _predict(th, x, u, pb)

    def jacobian(self, state, action=None, *, method: str = "lagrangian", theta: Optional[Tensor] = None,
                 warm_start: Optional[Tensor] = None):
        """Values and their Jacobian with respect to the flat parameters, per sample.

        Args:
            state: ``(B, nx)``; action: ``(B, nu)`` or None (then V(s)).
            method: ``"lagrangian"`` (dL/dtheta at the primal-dual solution, written out: no
                autograd) or ``"autograd"`` (per-sample parameter copies, one backward through the
                differentiable solution).
            theta: optional ``(p,)`` or ``(B, p)`` parameter override.
        Returns:
            ``(values (B,), J (B, p), result)``; rows of samples that are not OK are NaN in J.
        """
        state, action, _ = self._inputs(state, action, theta, "jacobian")
        n = state.shape[0]
        warm_start = self._warm(warm_start, n, action is not None)
        th = self.theta().detach().unsqueeze(0).expand(n, -1) if theta is None else self._theta(theta, n)
        values, J, res = value_jacobian(th, state, action, self.problem, self.backend, method=method,
                                        differentiate=self.differentiate, warm_start=warm_start)
        self._report(res.status, res.reason, res.residual)
        return values, J, res

    def extra_repr(self) -> str:
        pb = self.problem
        return f"nx={pb.nx}, nu={pb.nu}, horizon={pb.horizon}, p={pb.num_params}, backend={self.backend.name!r}"
