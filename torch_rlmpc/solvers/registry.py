"""QP backends behind one small interface, and the one ``solve`` every caller uses.

A backend is a dataclass that owns its settings and declares what it can do:

- ``warm_start``: it uses an active-set guess (``solve(qp, warm_start=mask)``); the others ignore it;
- ``native_backward``: it has its own backward (``ParametricMPC(differentiate="native")``);
- ``small_batch``: a small batch that needs no autograd may be solved on the host path instead
  (:mod:`torch_rlmpc.qp.small`: numpy and DAQP, the same results), through the backend's host entry
  ``solve_host(qp, warm_start)`` (a numpy :class:`~torch_rlmpc.qp.small_qp.SmallQP` in, a
  :class:`~torch_rlmpc.qp.status.HostSolution` or None out); a backend without one (``solve_host``
  None, as for any class that defines its own ``_solve`` and no ``solve_host``) is solved by ``solve``;
- ``dense_qps(problem, n)``: how many QPs of a batch it holds in dense form at once (the memory
  gate, :func:`torch_rlmpc.validation.check_solve_memory`, counts them).

Every backend's ``solve`` checks the QPs' convexity first (a Hessian that is not positive definite
is FAILED, not solved), solves the whole batch and certifies it (:func:`torch_rlmpc.qp.kkt.certify`):
a sample is OK only as the exact solution on a well-posed active set that passes the scaled KKT
check. When autograd needs the solution, :func:`solve` polishes it (:func:`torch_rlmpc.qp.kkt.polish`:
the same system, differentiated), which makes every backend differentiable the same way and leaves
the status as it was.

Registered (:data:`BACKENDS`, by name; :func:`get_backend` builds one with its settings;
:func:`register_backend` adds one of your own):

- ``"active"`` (the default): exact solves on a warm-startable guessed active set, then DAQP's
  active set, then the interior point (:mod:`torch_rlmpc.solvers.active_set`).
- ``"ipm"``: a batched structured Mehrotra interior point in torch (:mod:`torch_rlmpc.solvers.ipm`).
- ``"qpth"``: qpth's batched PDIPM on the dense form (the differentiable layer of the OptNet paper).
- ``"daqp"``: DAQP's C solver looped over the batch (:mod:`torch_rlmpc.solvers.daqp_backend`).
"""
from __future__ import annotations

import contextlib
import io
import re
from dataclasses import asdict, dataclass, fields
from typing import Callable, ClassVar, Dict, Mapping, Optional, Type, Union

import torch
from torch import Tensor

from torch_rlmpc.solvers import pdas_compiled
from torch_rlmpc.solvers.active_set import solve_active, solve_active_host
from torch_rlmpc.validation import check_warm_start, dense_bytes, dense_chunk
from torch_rlmpc.solvers.daqp_backend import daqp_active_sets
from torch_rlmpc.solvers.ipm import solve_ipm
from torch_rlmpc.qp.kkt import (EXCLUDED, QPSolution, SolveStatus, active_mask, canonical_duals, certify,
                                hessian_reason, normalise, polish, relative_residual, solve_reduced, status_of)
from torch_rlmpc.qp.condensed import MPCQP
from torch_rlmpc.qp.status import HostSolution
from torch_rlmpc.qp.small_qp import SmallQP
from torch_rlmpc.qp.xp import no_grad


class _KeepGrad(torch.autograd.Function):
    """Identity whose backward passes the gradient of the samples in ``keep`` and exactly zero for the
    others (``keep`` may be filled in after the forward, before the backward)."""

    @staticmethod
    def forward(ctx, x, keep):
        ctx.keep = keep
        return x.view_as(x)

    @staticmethod
    def backward(ctx, g):
        k = ctx.keep.view(-1, *([1] * (g.dim() - 1)))
        return torch.where(k, g, torch.zeros_like(g)), None


def _all_failed(qp: MPCQP, reason: Tensor) -> QPSolution:
    n, dt, dev = qp.n, qp.H.dtype, qp.H.device
    nan = float("nan")
    return QPSolution(u=torch.full((n, qp.nu), nan, dtype=dt, device=dev),
                      sigma=torch.full((n, qp.m2), nan, dtype=dt, device=dev),
                      lam=torch.full((n, qp.m), nan, dtype=dt, device=dev),
                      status=torch.full((n,), int(SolveStatus.FAILED), dtype=torch.int64, device=dev),
                      residual=torch.full((n,), float("inf"), dtype=dt, device=dev), iterations=0,
                      reason=reason.clone(), mask=torch.zeros(n, qp.m, dtype=torch.bool, device=dev),
                      exact=torch.zeros(n, dtype=torch.bool, device=dev))


def _scatter(qp: MPCQP, j: Tensor, sub: QPSolution, reason: Tensor) -> QPSolution:
    """A sub-batch's solution placed into a batch whose other samples are FAILED with ``reason``."""
    out = _all_failed(qp, reason)

    def put(full, part):
        full = full.clone() if part.requires_grad else full
        full[j] = part.to(full.dtype) if part.dtype != full.dtype else part
        return full
    fb = None
    if sub.fallback is not None:
        fb = torch.zeros(qp.n, dtype=torch.bool, device=qp.H.device)
        fb[j] = sub.fallback
    return out.replace(u=put(out.u, sub.u), sigma=put(out.sigma, sub.sigma), lam=put(out.lam, sub.lam),
                       status=put(out.status, sub.status), residual=put(out.residual, sub.residual),
                       reason=put(out.reason, sub.reason), mask=put(out.mask, sub.mask),
                       exact=put(out.exact, sub.exact), iterations=sub.iterations, fallback=fb)


@dataclass
class Backend:
    """Base class: the accuracy settings every backend shares, and the checks around every solve.

    :meth:`solve` checks the QPs first (a Hessian that is not positive definite, data that are not
    finite: FAILED with that reason, not solved; an ill-conditioned Hessian: solved, at best
    INACCURATE), solves the rest (``_solve``, each backend's own) and
    certifies the result (:func:`torch_rlmpc.qp.kkt.certify`: OK only for the exact solution on a
    well-posed active set passing the KKT check at ``accept_tol``).
    """

    tol: float = 1e-12
    """Target scaled KKT residual (a solve stops, or a point is accepted, at this level)."""
    accept_tol: float = 1e-6
    """Scaled KKT residual above which a solution is flagged INACCURATE."""

    name: ClassVar[str] = ""
    warm_start: ClassVar[bool] = False
    native_backward: ClassVar[bool] = False
    small_batch: ClassVar[bool] = False
    solve_host: ClassVar[Optional[Callable]] = None
    """The small-batch host entry, a method ``solve_host(qp, warm_start=None)``: certified solutions of
    every QP of a numpy :class:`~torch_rlmpc.qp.small_qp.SmallQP` batch (a
    :class:`~torch_rlmpc.qp.status.HostSolution`), or None to leave the batch to :meth:`solve`.
    None here: no host entry (a class that defines ``_solve`` and not ``solve_host`` gets None too,
    so that an inherited host entry never stands in for a new algorithm)."""

    def hosts(self) -> bool:
        """Whether :attr:`solve_host` takes batches in this configuration (the dispatch sends none to
        an entry that would decline them all: the batch goes straight to :meth:`solve`). Here: a host
        entry is defined."""
        return self.solve_host is not None

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if "_solve" in cls.__dict__ and "solve_host" not in cls.__dict__:
            cls.solve_host = None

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

    def dense_qps(self, problem, n: int) -> int:
        """How many of a batch of ``n`` QPs this backend holds in dense form at once
        (:func:`~torch_rlmpc.qp.condensed.dense_form`, counted by :func:`~torch_rlmpc.validation.solve_bytes`):
        none for the structured solvers."""
        return 0

    def _solve(self, qp: MPCQP, warm_start: Optional[Tensor] = None) -> QPSolution:
        raise NotImplementedError

    def _checked(self, qp: MPCQP, reason: Optional[Tensor]):
        """``(reason (n,), kept sample indices or None for all)`` after the checks of the QP data."""
        pre = hessian_reason(qp)
        if reason is not None:
            pre = torch.where(reason != 0, reason.to(pre.device, torch.int64), pre)
        if not bool(pre.any()):
            return pre, None
        keep = ~((pre == EXCLUDED[0]) | (pre == EXCLUDED[1]) | (pre == EXCLUDED[2]))
        return pre, (None if bool(keep.all()) else keep.nonzero().squeeze(-1))

    def solve(self, qp: MPCQP, warm_start: Optional[Tensor] = None, reason: Optional[Tensor] = None) -> QPSolution:
        """Check, solve and certify a batch of QPs (no autograd through the result).

        Args:
            qp: the QPs; warm_start: ``(n, m)`` bool active-set guess (warm-startable backends only).
            reason: ``(n,)`` int64 :class:`~torch_rlmpc.qp.kkt.FailureReason` already known for some
                samples (e.g. S not PSD): those are FAILED with it and not solved.
        """
        with no_grad():
            if warm_start is not None and self.warm_start:
                check_warm_start(qp.n, qp.m, warm_start)
            else:
                warm_start = None
            pre, j = self._checked(qp, reason)
            if j is None:
                return certify(qp, self._solve(qp, warm_start), self.accept_tol, pre)
            if j.numel() == 0:
                return _all_failed(qp, pre)
            sub = qp.select(j)
            ws = None if warm_start is None else warm_start[j.to(warm_start.device)]
            return _scatter(qp, j, certify(sub, self._solve(sub, ws), self.accept_tol, pre[j]), pre)

    def to_dict(self) -> Dict[str, object]:
        """``{"name": ..., <settings>}``: plain data; :func:`get_backend` rebuilds it."""
        return {"name": self.name, **asdict(self)}


@dataclass
class ActiveSetBackend(Backend):
    """Exact solves on a warm-startable guessed active set (:func:`torch_rlmpc.solvers.active_set.solve_active`)."""

    max_iter: int = 3
    """Batched torch iterations before a sample is handed to DAQP and then to the interior point."""
    c: float = 1.0
    """The constant c of the primal-dual active-set rule lam + c (G z - h) > 0."""
    use_daqp: bool = True
    """Try DAQP's active set on the problems the batched iterations did not finish, before the ipm."""
    ipm_max_iter: int = 60
    """Iterations of the interior point fallback."""
    compiled: bool = True
    """Run the iterations of a CPU float64 batch in the compiled loop (numba,
    :mod:`torch_rlmpc.solvers.pdas_compiled`): the same method without torch's per-operation cost (the
    results agree with the torch loop's to rounding). False, or without numba: the batched torch loop."""
    compiled_max_iter: int = 10
    """The compiled loop's iterations before a QP goes to DAQP. There an iteration costs one QP's
    arithmetic, not a batch's dispatch, so more of them pay (measured on the study's QPs: 9.3% are
    left after 3 iterations, 3.3% after 12; a 70-run study shard's step 7-9% faster at 10 than at 3)."""
    host_flips: int = 10
    """On the host entry (small batches): then at most this many exact solves of a QP the rule left
    unsolved, from its warm start again, one row changed per solve
    (:func:`~torch_rlmpc.solvers.pdas_compiled.pdas_batch`'s ``flips``), before DAQP (1: the warm
    start's solve again, in effect none). From a guess a row or two off the rule can wander where one
    row at a time needs 2 to 4 solves, each a fraction of DAQP's (the paper's closed loop: 5 of 60
    policy QPs; the policy at batch 1 0.82x the time). The torch entry sends its stragglers to DAQP
    directly, as before: its batches are the studies', whose published results were made so, and
    one row at a time ends on another optimal set of a degenerate QP now and then (2 of 2142
    stragglers in the first 150 steps of a 70-run study shard), which moves the studies' runs."""

    name: ClassVar[str] = "active"
    warm_start: ClassVar[bool] = True
    small_batch: ClassVar[bool] = True

    def dense_qps(self, problem, n: int) -> int:
        """DAQP's form of its stragglers (both entries), a chunk of :func:`~torch_rlmpc.validation.dense_chunk`
        at a time (a shared theta's: one, on the small path)."""
        return dense_chunk(n, dense_bytes(problem))

    def _solve(self, qp, warm_start=None):
        return solve_active(qp, self.tol, self.accept_tol, self.max_iter, self.c, self.use_daqp, self.ipm_max_iter,
                            warm_start, self.compiled, self.compiled_max_iter)

    def hosts(self) -> bool:
        """The host entry is the compiled loop: it takes batches with ``compiled`` and numba installed."""
        return self.compiled and pdas_compiled.AVAILABLE

    def solve_host(self, qp: SmallQP, warm_start=None) -> Optional[HostSolution]:
        """The same method on the host (:func:`~torch_rlmpc.solvers.active_set.solve_active_host`: the
        compiled loop's ``compiled_max_iter`` iterations, then DAQP's sets): ``warm_start`` an ``(n, m)``
        bool numpy array or None; None where the batch is declined (always with ``compiled=False``:
        the torch loop then solves it)."""
        if not self.hosts():
            return None
        return solve_active_host(qp, warm_start, self.tol, self.accept_tol, self.compiled_max_iter, self.c,
                                 self.use_daqp, flips=self.host_flips)


@dataclass
class IPMBackend(Backend):
    """The batched structured interior point (:func:`torch_rlmpc.solvers.ipm.solve_ipm`)."""

    max_iter: int = 60
    """Maximum interior point iterations."""

    name: ClassVar[str] = "ipm"

    def _solve(self, qp, warm_start=None):
        return solve_ipm(qp, self.tol, self.accept_tol, self.max_iter)


@dataclass
class DAQPBackend(Backend):
    """DAQP's active set, one QP at a time in C, then the exact solve on it."""

    name: ClassVar[str] = "daqp"
    small_batch: ClassVar[bool] = True

    def dense_qps(self, problem, n: int) -> int:
        """DAQP reads one QP at a time; their forms are made a chunk at a time
        (:func:`~torch_rlmpc.validation.dense_chunk`)."""
        return dense_chunk(n, dense_bytes(problem))

    def _solve(self, qp, warm_start=None):
        with torch.no_grad():
            mask, found = daqp_active_sets(qp)
            mask = normalise(qp, mask)
            u, sigma, lam, ok, well = solve_reduced(qp, mask)
            residual = relative_residual(qp, u, sigma, lam)
            return QPSolution(u=u, sigma=sigma, lam=lam, residual=residual, iterations=0,
                              status=status_of(residual, self.accept_tol, ~(found & ok)), mask=mask,
                              exact=found & ok & well)

    def hosts(self) -> bool:
        """The host entry runs through the compiled loop: it takes batches with numba installed."""
        return pdas_compiled.AVAILABLE

    def solve_host(self, qp: SmallQP, warm_start=None) -> Optional[HostSolution]:
        """DAQP's active sets on the host (:func:`~torch_rlmpc.solvers.daqp_backend.daqp_active_sets_host`),
        through the active-set method's host entry with no warm start and one pass: the unconstrained
        solution is checked first (it passes where no row is active), DAQP's set solves the rest. None
        where the batch is declined."""
        return solve_active_host(qp, None, self.tol, self.accept_tol, 1, 1.0, True, fallback=False)


@dataclass
class QpthBackend(Backend):
    """qpth's batched primal-dual interior point on the dense form, refined on its active set."""

    eps: float = 1e-8
    """qpth's eps (its default 1e-12 is never reached; 1e-8 gives the same accuracy after refining)."""
    max_iter: int = 25
    """qpth's maxIter."""

    name: ClassVar[str] = "qpth"
    native_backward: ClassVar[bool] = True

    def dense_qps(self, problem, n: int) -> int:
        """qpth's batched interior point takes the whole batch's dense form."""
        return int(n)

    def _qpth(self, qp, keep: Optional[Tensor] = None) -> QPSolution:
        """qpth's own point; with ``keep`` (a bool tensor, filled in before the backward) differentiable
        through qpth's backward, every tensor expanded to the batch (avoiding qpth's batch-mean
        gradient of unbatched inputs) and gradients cut for the samples not in ``keep``. qpth's
        stdout banners are swallowed; accuracy is judged by the KKT check."""
        import qpth.solvers.pdipm.batch as pdipm_b  # imports cvxpy: keep it lazy
        from qpth.qp import QPFunction
        Hd, qd, Gd, hd = qp.dense()
        empty = Hd.new_zeros(0)
        with contextlib.redirect_stdout(io.StringIO()):
            if keep is not None:
                Hd, qd, Gd, hd = (_KeepGrad.apply(t, keep) if t.requires_grad else t for t in (Hd, qd, Gd, hd))
                z = QPFunction(eps=self.eps, verbose=-1, maxIter=self.max_iter, check_Q_spd=False)(
                    Hd, qd, Gd, hd, empty, empty)
                lam = z.grad_fn.lams.detach().clone() if z.grad_fn is not None else None
                if lam is None:
                    raise RuntimeError("qpth returned no duals")
            else:
                with torch.no_grad():
                    Q_LU, S_LU, R = pdipm_b.pre_factor_kkt(Hd, Gd, empty)
                    z, _, lam, _ = pdipm_b.forward(Hd, qd, Gd, hd, empty, empty, Q_LU, S_LU, R,
                                                   self.eps, -1, 3, self.max_iter)
        u, sigma = qp.split(z)
        lam = qp.full_duals(lam.clamp(min=0.0))
        residual = relative_residual(qp, u.detach(), sigma.detach(), lam)
        return QPSolution(u=u, sigma=sigma, lam=lam, status=status_of(residual, self.accept_tol),
                          residual=residual, iterations=self.max_iter)

    def _refined(self, qp, raw: QPSolution) -> QPSolution:
        """qpth's duals are accurate to about 1e-8 relative: its point re-solved exactly on its active set
        where that is no worse, so that values and Lagrangian Jacobians agree with the other backends
        to rounding."""
        with torch.no_grad():
            u0, s0 = raw.u.detach(), raw.sigma.detach()
            mask = normalise(qp, active_mask(qp, u0, s0, raw.lam))
            u, sigma, lam, ok, well = solve_reduced(qp, mask)
            res = relative_residual(qp, u, sigma, lam)
            keep = ok & torch.isfinite(res) & (res <= torch.clamp(raw.residual, min=self.tol))
            k = keep.unsqueeze(-1)
            residual = torch.where(keep, res, raw.residual)
            return raw.replace(u=torch.where(k, u, u0), sigma=torch.where(k, sigma, s0),
                               lam=torch.where(k, lam, raw.lam).clamp(min=0.0), residual=residual,
                               status=status_of(residual, self.accept_tol), mask=mask, exact=keep & well)

    def _solve(self, qp, warm_start=None):
        with torch.no_grad():
            return self._refined(qp, self._qpth(qp))

    def solve(self, qp, warm_start=None, reason=None, native_grad: bool = False):
        """With ``native_grad`` the returned ``u`` and ``sigma`` of OK samples carry autograd through
        qpth's own backward (values are those of the certified exact point; the gradient is qpth's);
        the other samples have no gradient path (their gradients are exactly zero)."""
        if not native_grad:
            return super().solve(qp, warm_start, reason)
        with torch.no_grad():
            pre, j = self._checked(qp, reason)
        if j is not None and j.numel() == 0:
            return _all_failed(qp, pre)
        sub = qp if j is None else qp.select(j)
        keep = torch.zeros(sub.n, dtype=torch.bool, device=qp.H.device)
        raw = self._qpth(sub, keep)
        with torch.no_grad():
            cert = certify(sub, self._refined(sub, raw), self.accept_tol, pre if j is None else pre[j])
        ok = cert.status == int(SolveStatus.OK)
        keep.copy_(ok)
        k = ok.unsqueeze(-1)
        # the certified point's values with qpth's derivative (straight-through on OK samples)
        u = torch.where(k, cert.u + (raw.u - raw.u.detach()), cert.u)
        sigma = torch.where(k, cert.sigma + (raw.sigma - raw.sigma.detach()), cert.sigma)
        out = cert.replace(u=u, sigma=sigma)
        return out if j is None else _scatter(qp, j, out, pre)


BACKENDS: Dict[str, Type[Backend]] = {}
"""The registered backend classes by name, in registration order (the built-in four first)."""


def register_backend(cls: Type[Backend], *, replace: bool = False) -> Type[Backend]:
    """Register a :class:`Backend` subclass under its ``name``, so that ``ParametricMPC(backend=name)``,
    :func:`get_backend`, ``TrainerConfig(backend=name)`` and the studies' ``--backend`` take it.
    Returns ``cls`` (so it works as a class decorator).

    ``cls`` must be a dataclass subclass of :class:`Backend` that defines ``_solve(qp, warm_start)``
    (returning a :class:`~torch_rlmpc.qp.kkt.QPSolution`; :meth:`Backend.solve` certifies it), a
    ``name`` of letters, digits, ``_`` or ``-`` starting with a letter, bool ``warm_start``,
    ``native_backward`` and ``small_batch`` flags, and settings whose defaults pass its own checks
    (``cls()`` is built once). ``small_batch`` lets the host path of :mod:`torch_rlmpc.qp.small`
    call the backend's host entry ``solve_host`` (see :attr:`Backend.solve_host`) for a small batch
    without autograd; a backend with ``small_batch`` and no host entry is solved by its ``_solve``.
    ``native_backward`` needs ``solve(..., native_grad=True)``.
    ``replace`` allows replacing a backend registered before (not a built-in one).
    Raises ValueError naming what is wrong.
    """
    if not (isinstance(cls, type) and issubclass(cls, Backend)) or cls is Backend:
        raise ValueError(f"a backend must be a subclass of torch_rlmpc.Backend, got {cls!r}")
    if "__dataclass_fields__" not in cls.__dict__:
        raise ValueError(f"backend {cls.__name__} must be a dataclass (decorate it with @dataclass: its "
                         f"settings are its fields)")
    name = cls.__dict__.get("name")
    if not isinstance(name, str) or not re.match(r"^[A-Za-z][A-Za-z0-9_-]*$", name):
        raise ValueError(f"backend {cls.__name__} must set its own name (letters, digits, '_' or '-', starting "
                         f"with a letter), got {name!r}")
    if name in BUILTIN_BACKENDS or (name in BACKENDS and BACKENDS[name] is not cls and not replace):
        what = "a built-in backend" if name in BUILTIN_BACKENDS else "registered already (replace=True replaces it)"
        raise ValueError(f"backend name {name!r} is {what}; registered backends: {list(BACKENDS)}")
    if cls._solve is Backend._solve:
        raise ValueError(f"backend {cls.__name__} must define _solve(qp, warm_start)")
    for flag in ("warm_start", "native_backward", "small_batch"):
        if not isinstance(getattr(cls, flag), bool):
            raise ValueError(f"backend {cls.__name__}.{flag} must be a bool, got {getattr(cls, flag)!r}")
    try:
        cls()
    except (TypeError, ValueError) as exc:
        raise ValueError(f"backend {cls.__name__}() with its default settings fails: {exc}") from None
    BACKENDS[name] = cls
    return cls


def unregister_backend(name: str) -> None:
    """Remove a backend registered by :func:`register_backend` (the built-in ones stay)."""
    if name in BUILTIN_BACKENDS:
        raise ValueError(f"backend {name!r} is built in and cannot be removed")
    if name not in BACKENDS:
        raise ValueError(f"unknown QP backend {name!r}; registered backends: {list(BACKENDS)}")
    del BACKENDS[name]


BUILTIN_BACKENDS: tuple = ()
for _cls in (ActiveSetBackend, IPMBackend, QpthBackend, DAQPBackend):
    register_backend(_cls)
BUILTIN_BACKENDS = tuple(BACKENDS)
"""The four backends of the library (they cannot be replaced or removed)."""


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
          native_grad: bool = False, warm_start: Optional[Tensor] = None,
          reason: Optional[Tensor] = None) -> QPSolution:
    """Solve a batch of structured QPs.

    Args:
        qp: the batch of QPs.
        backend: a :class:`Backend` or a name in :data:`BACKENDS`.
        differentiable: make ``u`` and ``sigma`` of the OK samples differentiable with respect to
            ``qp``'s tensors (through :func:`~torch_rlmpc.qp.kkt.polish`, or the backend's own backward
            when ``native_grad``); the other samples carry no gradient (exactly zero, never NaN).
        native_grad: use the backend's own backward (needs ``backend.native_backward``).
        warm_start: ``(n, m)`` bool guess of the active set, used by backends with ``warm_start``.
        reason: ``(n,)`` int64 :class:`~torch_rlmpc.qp.kkt.FailureReason` known before the solve (e.g.
            S not PSD, from :func:`~torch_rlmpc.solve.solve_mpc`): FAILED, not solved.
    Returns:
        :class:`~torch_rlmpc.qp.kkt.QPSolution` with ``status`` and ``reason``; the status does not
        depend on ``differentiable``.
    """
    be = get_backend(backend)
    if native_grad and differentiable:
        if not be.native_backward:
            raise ValueError(f"backend {be.name!r} has no native backward; use differentiate='polish'")
        return canonical_duals(qp, be.solve(qp, reason=reason, native_grad=True))
    sol = canonical_duals(qp, be.solve(qp, warm_start=warm_start, reason=reason))
    if differentiable:
        sol = canonical_duals(qp, polish(qp, sol, be.tol, be.accept_tol))
    return sol
