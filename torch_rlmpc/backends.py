"""QP backends behind one small interface, and the one ``solve`` every caller uses.

A backend is a dataclass that owns its settings and declares what it can do:

- ``warm_start``: it uses an active-set guess (``solve(qp, warm_start=mask)``); the others ignore it;
- ``native_backward``: it has its own backward (``ParametricMPC(differentiate="native")``).

Every backend solves the whole batch and returns a :class:`~torch_rlmpc.kkt.QPSolution` checked by
its KKT residuals. When autograd needs the solution, :func:`solve` polishes it
(:func:`torch_rlmpc.kkt.polish`), which makes every backend differentiable the same way.

Registered (:data:`BACKENDS`, by name; :func:`get_backend` builds one with its settings):

- ``"active"`` (the default): exact solves on a warm-startable guessed active set, then DAQP's
  active set, then the interior point (:mod:`torch_rlmpc.active_set`).
- ``"ipm"``: a batched structured Mehrotra interior point in torch (:mod:`torch_rlmpc.ipm`).
- ``"qpth"``: qpth's batched PDIPM on the dense form (the differentiable layer of the OptNet paper).
- ``"daqp"``: DAQP's C solver looped over the batch (:mod:`torch_rlmpc.daqp_qp`).
"""
from __future__ import annotations

import contextlib
import io
from dataclasses import asdict, dataclass, fields
from typing import ClassVar, Dict, Mapping, Optional, Type, Union

import torch
from torch import Tensor

from .active_set import solve_active
from .daqp_qp import daqp_active_sets
from .ipm import solve_ipm
from .kkt import (QPSolution, canonical_duals, kkt_residual, normalise, polish, solve_on_active_set,
                  status_of)
from .qp import MPCQP


@dataclass
class Backend:
    """Base class: the accuracy settings every backend shares."""

    tol: float = 1e-12
    """Target relative KKT residual (a solve stops, or a point is accepted, at this level)."""
    accept_tol: float = 1e-6
    """Relative KKT residual above which a solution is flagged INACCURATE."""

    name: ClassVar[str] = ""
    warm_start: ClassVar[bool] = False
    native_backward: ClassVar[bool] = False

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool):
                continue
            if isinstance(f.default, int) and not isinstance(f.default, bool):
                if not isinstance(v, int) or v < 1:
                    raise ValueError(f"{type(self).__name__}.{f.name} must be a positive integer, got {v!r}")
            elif isinstance(f.default, float) and not (isinstance(v, (int, float)) and v > 0):
                raise ValueError(f"{type(self).__name__}.{f.name} must be a number > 0, got {v!r}")

    def solve(self, qp: MPCQP, warm_start: Optional[Tensor] = None) -> QPSolution:
        raise NotImplementedError

    def to_dict(self) -> Dict[str, object]:
        """``{"name": ..., <settings>}``: plain data; :func:`get_backend` rebuilds it."""
        return {"name": self.name, **asdict(self)}


@dataclass
class ActiveSetBackend(Backend):
    """Exact solves on a warm-startable guessed active set (:func:`torch_rlmpc.active_set.solve_active`)."""

    max_iter: int = 3
    """Active-set iterations before a sample is handed to DAQP and then to the interior point."""
    c: float = 1.0
    """The constant c of the primal-dual active-set rule lam + c (G z - h) > 0."""
    use_daqp: bool = True
    """Try DAQP's active set on the problems the batched iterations did not finish, before the ipm."""
    ipm_max_iter: int = 60
    """Iterations of the interior point fallback."""

    name: ClassVar[str] = "active"
    warm_start: ClassVar[bool] = True

    def solve(self, qp, warm_start=None):
        return solve_active(qp, self.tol, self.accept_tol, self.max_iter, self.c, self.use_daqp, self.ipm_max_iter,
                            warm_start)


@dataclass
class IPMBackend(Backend):
    """The batched structured interior point (:func:`torch_rlmpc.ipm.solve_ipm`)."""

    max_iter: int = 60
    """Maximum interior point iterations."""

    name: ClassVar[str] = "ipm"

    def solve(self, qp, warm_start=None):
        return solve_ipm(qp, self.tol, self.accept_tol, self.max_iter)


@dataclass
class DAQPBackend(Backend):
    """DAQP's active set, one QP at a time in C, then the exact solve on it."""

    name: ClassVar[str] = "daqp"

    def solve(self, qp, warm_start=None):
        with torch.no_grad():
            mask, found = daqp_active_sets(qp)
            u, sigma, lam, ok = solve_on_active_set(qp, normalise(qp, mask))
            residual = kkt_residual(qp, u, sigma, lam)
            return QPSolution(u=u, sigma=sigma, lam=lam, residual=residual, iterations=0,
                              status=status_of(residual, self.accept_tol, ~(found & ok)))


@dataclass
class QpthBackend(Backend):
    """qpth's batched primal-dual interior point on the dense form, refined on its active set."""

    eps: float = 1e-8
    """qpth's eps (its default 1e-12 is never reached; 1e-8 gives the same accuracy after refining)."""
    max_iter: int = 25
    """qpth's maxIter."""

    name: ClassVar[str] = "qpth"
    native_backward: ClassVar[bool] = True

    def solve(self, qp, warm_start=None, native_grad: bool = False):
        """With ``native_grad`` the returned ``u`` and ``sigma`` carry autograd through qpth's own
        backward (every tensor expanded to the batch, avoiding qpth's batch-mean gradient of unbatched
        inputs). qpth's stdout banners are swallowed; accuracy is judged by the KKT check."""
        import qpth.solvers.pdipm.batch as pdipm_b  # imports cvxpy: keep it lazy
        from qpth.qp import QPFunction
        Hd, qd, Gd, hd = qp.dense()
        empty = Hd.new_zeros(0)
        with contextlib.redirect_stdout(io.StringIO()):
            if native_grad:
                z = QPFunction(eps=self.eps, verbose=-1, maxIter=self.max_iter, check_Q_spd=False)(
                    Hd, qd, Gd, hd, empty, empty)
                lam = z.grad_fn.lams.detach().clone()
            else:
                with torch.no_grad():
                    Q_LU, S_LU, R = pdipm_b.pre_factor_kkt(Hd, Gd, empty)
                    z, _, lam, _ = pdipm_b.forward(Hd, qd, Gd, hd, empty, empty, Q_LU, S_LU, R,
                                                   self.eps, -1, 3, self.max_iter)
        u, sigma = qp.split(z)
        lam = qp.full_duals(lam.clamp(min=0.0))
        residual = kkt_residual(qp, u.detach(), sigma.detach(), lam)
        sol = QPSolution(u=u, sigma=sigma, lam=lam, status=status_of(residual, self.accept_tol),
                         residual=residual, iterations=self.max_iter)
        if native_grad:
            return sol
        # qpth's duals are accurate to about 1e-8 relative; refine on the active set so that values and
        # Lagrangian Jacobians agree with the other backends to rounding
        with torch.no_grad():
            return polish(qp, sol, self.tol, self.accept_tol)


BACKENDS: Dict[str, Type[Backend]] = {b.name: b for b in (ActiveSetBackend, IPMBackend, QpthBackend, DAQPBackend)}


def get_backend(spec: Union[str, Backend, Mapping[str, object]] = "active", **settings) -> Backend:
    """A backend instance from a name (with optional settings), a :meth:`Backend.to_dict`, or an instance.

    Raises ValueError listing the valid names for an unknown one, or naming a bad setting.
    """
    if isinstance(spec, Backend):
        return spec
    if isinstance(spec, Mapping):
        settings = {**{k: v for k, v in spec.items() if k != "name"}, **settings}
        spec = spec.get("name")
    cls = BACKENDS.get(spec) if isinstance(spec, str) else None
    if cls is None:
        raise ValueError(f"unknown QP backend {spec!r}; valid backends: {sorted(BACKENDS)}")
    known = {f.name for f in fields(cls)}
    bad = sorted(set(settings) - known)
    if bad:
        raise ValueError(f"backend {cls.name!r} has no setting {bad[0]!r}; its settings: {sorted(known)}")
    return cls(**settings)


def solve(qp: MPCQP, backend: Union[str, Backend] = "active", differentiable: bool = False,
          native_grad: bool = False, warm_start: Optional[Tensor] = None) -> QPSolution:
    """Solve a batch of structured QPs.

    Args:
        qp: the batch of QPs.
        backend: a :class:`Backend` or a name in :data:`BACKENDS`.
        differentiable: make ``u`` and ``sigma`` differentiable with respect to ``qp``'s tensors
            (through :func:`~torch_rlmpc.kkt.polish`, or the backend's own backward when ``native_grad``).
        native_grad: use the backend's own backward (needs ``backend.native_backward``).
        warm_start: ``(n, m)`` bool guess of the active set, used by backends with ``warm_start``.
    """
    be = get_backend(backend)
    if native_grad and differentiable:
        if not be.native_backward:
            raise ValueError(f"backend {be.name!r} has no native backward; use differentiate='polish'")
        return canonical_duals(qp, be.solve(qp, native_grad=True))
    sol = canonical_duals(qp, be.solve(qp, warm_start=warm_start) if be.warm_start else be.solve(qp))
    if differentiable:
        sol = canonical_duals(qp, polish(qp, sol, be.tol, be.accept_tol))
    return sol
