"""LinearMPCProblem: every size, cost and bound of a linear MPC, and the layouts derived from them.

The MPC (for one state ``s`` and one parameter set ``theta``; sums over ``i < N``)::

    min_{x,u,sigma}  V0 + sum_i gamma^i (x_i' Q x_i + u_i' R u_i + f' [x_i; u_i] + w' sigma_i)
                     + gamma^N x_N' S x_N + rho/2 sum_i ||sigma_i||^2
    s.t.  x_0 = s,  x_{i+1} = A x_i + B u_i + b,
          x_lower + x_lb - sigma_i <= x_i <= x_upper + x_ub + sigma_i,  sigma_i >= 0,
          u_lower <= u_i <= u_upper

``Q = state_cost``, ``R = input_cost``, ``w = slack_weight`` and the bounds are fixed (this object);
``V0, f, S, A, B, b, x_lb, x_ub`` are the learned parameters (the flat vector theta). An infinite
state bound is an absent row: no constraint, no dual; a state coordinate whose two bounds are both
infinite has no slack at all. ``rho = slack_ridge`` (default 1e-6) makes the QP's Hessian positive
definite, since the slacks have no quadratic cost of their own; values include that term.

This object is the single owner of the parameter layout (names, shapes, flat order) and of the row
layout of the condensed QP (:class:`RowLayout`): every other module reads them from here.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, fields
from typing import Dict, Mapping, Optional, Tuple

import numpy as np
import torch
from torch import Tensor

from torch_rlmpc.validation import MAX_HORIZON, MAX_SOLVE_BYTES, describe, real_array, real_number, solve_bytes
from torch_rlmpc.transforms import outside_transforms

MAX_COST = math.sqrt(np.finfo(np.float64).max)
"""The largest magnitude of an entry of ``state_cost`` / ``input_cost`` (about 1.34e154): past it a
cost's square (a TD error's, in learning) overflows float64."""

PARAM_NAMES = ("V0", "f", "S", "A", "B", "b", "x_lb", "x_ub")
"""The learned parameters, in the order of the flat vector theta."""

_DERIVED = ("_cache", "bounded", "nb")
"""What a :class:`LinearMPCProblem` derives from its fields and keeps (the cache, the cached properties): not pickled."""


def _array(name: str, value, shape: Tuple[int, ...]) -> np.ndarray:
    try:
        arr = real_array(name, value, f"an array of real numbers of shape {shape}")
    except TypeError as exc:
        if "complex" in str(exc) or "boolean" in str(exc) or "floating-point" in str(exc):
            raise                       # the number rule's TypeErrors; anything else is a bad value
        raise ValueError(f"{name} must be an array of real numbers of shape {shape}, got {type(value).__name__}") from None
    if arr.shape != shape:
        if arr.size == int(np.prod(shape)) and arr.ndim <= 1 and len(shape) == 1:
            arr = arr.reshape(shape)
        else:
            raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if np.isnan(arr).any():
        raise ValueError(f"{name} contains NaN")
    return arr


def _int(name: str, value, low: int = 1, high: Optional[int] = None) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low or (
            high is not None and value > high):
        rng = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ValueError(f"{name} must be an integer {rng}, got {value!r}")
    return int(value)


def _number(name: str, value, expected: str) -> float:
    """A real scalar field under the number rule (a string such as ``'0.9'`` is not a number): ValueError,
    like the problem's other fields, naming the field and what it must be."""
    try:
        return real_number(name, value, expected)
    except TypeError:
        raise ValueError(f"{name} must be {expected}, got {describe(value)}") from None


def _tuple(arr: np.ndarray):
    if arr.ndim == 1:
        return tuple(float(v) for v in arr)
    return tuple(tuple(float(v) for v in row) for row in arr)


@dataclass(frozen=True)
class RowLayout:
    """The rows of one kind of condensed QP (V(s), or Q(s, a) with u_0 fixed), in their order.

    Blocks: ``up (m2)``: ``T u - sigma <= h_up``; ``lo (m2)``: ``-T u - sigma <= h_lo``;
    ``nn (m2)``: ``-sigma <= 0``; ``bu (n_u)``: ``u <= u_upper``; ``bl (n_u)``: ``-u <= -u_lower``.
    ``m2 = N nb`` slacks (time-major: ``sigma_{0,k}`` for the nb bounded coordinates k, then time 1, ...),
    ``n_u`` free inputs (time-major, ``nu`` per step). ``valid (m,)`` is False on the rows of infinite
    bounds (absent rows: their duals are zero and no solver or check sees them).
    """

    m2: int
    n_u: int
    valid: Tuple[bool, ...]

    @functools.cached_property
    def m(self) -> int:
        """The number of rows (made at the first read; the layout is frozen, and so are the blocks' slices
        below: read on every solve, each is made once)."""
        return 3 * self.m2 + 2 * self.n_u

    @functools.cached_property
    def all_valid(self) -> bool:
        """Every row is present (no infinite state bound)."""
        return all(self.valid)

    @functools.cached_property
    def up(self) -> slice:
        return slice(0, self.m2)

    @functools.cached_property
    def lo(self) -> slice:
        return slice(self.m2, 2 * self.m2)

    @functools.cached_property
    def nn(self) -> slice:
        return slice(2 * self.m2, 3 * self.m2)

    @functools.cached_property
    def bu(self) -> slice:
        return slice(3 * self.m2, 3 * self.m2 + self.n_u)

    @functools.cached_property
    def bl(self) -> slice:
        return slice(3 * self.m2 + self.n_u, self.m)


@dataclass(frozen=True, eq=True)
class LinearMPCProblem:
    """The fixed data of a linear MPC (see the module docstring for the optimisation problem).

    Args:
        nx: state dimension (>= 1).
        nu: input dimension (>= 1).
        horizon: N in ``[1, 10000]`` (:data:`~torch_rlmpc.validation.MAX_HORIZON`), and short enough that
            one QP fits :data:`~torch_rlmpc.validation.MAX_SOLVE_BYTES` (4 GiB; the condensed QP's dense
            blocks grow as N^2: about 20 GB for one QP at N = 10^4 and nx = 2, nu = 1).
        gamma: discount factor in (0, 1].
        state_cost: ``(nx, nx)`` symmetric positive semi-definite Q.
        input_cost: ``(nu, nu)`` symmetric positive definite R.
        x_lower: ``(nx,)`` nominal soft lower state bounds (``-inf`` for none).
        x_upper: ``(nx,)`` nominal soft upper state bounds (``+inf`` for none).
        slack_weight: ``(nx,)`` non-negative weights w of the slacks (and of the violation term of the
            stage cost).
        u_lower: ``(nu,)`` finite hard lower input bounds.
        u_upper: ``(nu,)`` finite hard upper input bounds, ``u_lower < u_upper``.
        slack_ridge: rho > 0, the ridge on the slacks.

    Arrays, lists or tensors are accepted; they are stored as tuples (the object is immutable and
    hashable, and compares by value). Every field is validated; a bad one raises ``ValueError``
    naming the field and the valid range, or ``TypeError`` for complex or boolean values or an
    integer tensor (lists and numpy arrays of integers convert to float64; the number rule of
    :mod:`torch_rlmpc.validation`).
    """

    nx: int
    nu: int
    horizon: int
    gamma: float
    state_cost: Tuple
    input_cost: Tuple
    x_lower: Tuple
    x_upper: Tuple
    slack_weight: Tuple
    u_lower: Tuple
    u_upper: Tuple
    slack_ridge: float = 1e-6
    _cache: Dict = field(default_factory=dict, init=False, repr=False, compare=False, hash=False)

    def __post_init__(self):
        nx, nu = _int("nx", self.nx), _int("nu", self.nu)
        N = _int("horizon", self.horizon, 1, MAX_HORIZON)
        gamma = _number("gamma", self.gamma, "a number in (0, 1]")
        if not 0.0 < gamma <= 1.0:
            raise ValueError(f"gamma must lie in (0, 1], got {self.gamma!r}")
        Q = _array("state_cost", self.state_cost, (nx, nx))
        R = _array("input_cost", self.input_cost, (nu, nu))
        for name, M, strict in (("state_cost", Q, False), ("input_cost", R, True)):
            if not np.isfinite(M).all():
                raise ValueError(f"{name} must be finite")
            scale = max(1.0, float(np.abs(M).max()))
            if scale > MAX_COST:
                raise ValueError(f"{name} has entries up to {scale:.3g}, over {MAX_COST:.3g} (the square root of the "
                                 f"largest float64): its costs overflow to inf when squared (a TD error's square in "
                                 f"learning); rescale the costs")
            if np.abs(M - M.T).max() > 1e-10 * scale:
                raise ValueError(f"{name} must be symmetric, got asymmetry {np.abs(M - M.T).max():.3g}")
            ev = float(np.linalg.eigvalsh(0.5 * (M + M.T)).min())
            if strict and not ev > 1e-12 * scale:
                raise ValueError(f"{name} must be positive definite, got smallest eigenvalue {ev:.3g}")
            if not strict and ev < -1e-10 * scale:
                raise ValueError(f"{name} must be positive semi-definite, got smallest eigenvalue {ev:.3g}")
        xl = _array("x_lower", self.x_lower, (nx,))
        xu = _array("x_upper", self.x_upper, (nx,))
        if (xl == np.inf).any() or (xu == -np.inf).any():
            raise ValueError("x_lower must not be +inf and x_upper must not be -inf (use -inf / +inf for no bound)")
        both = np.isfinite(xl) & np.isfinite(xu)
        if (xl[both] >= xu[both]).any():
            raise ValueError(f"x_lower must be below x_upper where both are finite, got {xl} and {xu}")
        w = _array("slack_weight", self.slack_weight, (nx,))
        if not (np.isfinite(w).all() and (w >= 0).all()):
            raise ValueError(f"slack_weight must be {nx} finite numbers >= 0, got {w}")
        ul = _array("u_lower", self.u_lower, (nu,))
        uu = _array("u_upper", self.u_upper, (nu,))
        if not (np.isfinite(ul).all() and np.isfinite(uu).all()):
            raise ValueError(f"u_lower and u_upper must be finite (hard input bounds), got {ul} and {uu}")
        if (ul >= uu).any():
            raise ValueError(f"u_lower must be below u_upper, got {ul} and {uu}")
        ridge = _number("slack_ridge", self.slack_ridge, "a finite number > 0")
        if not (math.isfinite(ridge) and ridge > 0):
            raise ValueError(f"slack_ridge must be a finite number > 0 (the QP needs a positive definite Hessian), "
                             f"got {self.slack_ridge!r}")
        for name, value in (("nx", nx), ("nu", nu), ("horizon", N), ("gamma", gamma), ("state_cost", _tuple(Q)),
                            ("input_cost", _tuple(R)), ("x_lower", _tuple(xl)), ("x_upper", _tuple(xu)),
                            ("slack_weight", _tuple(w)), ("u_lower", _tuple(ul)), ("u_upper", _tuple(uu)),
                            ("slack_ridge", ridge)):
            object.__setattr__(self, name, value)
        need = solve_bytes(self, 1)
        if need > MAX_SOLVE_BYTES:
            raise ValueError(f"horizon={N} with nx={nx}, nu={nu} makes one condensed QP that needs about "
                             f"{need / 2 ** 30:.3g} GiB (its dense blocks grow as horizon^2), over the limit of "
                             f"{MAX_SOLVE_BYTES / 2 ** 30:.3g} GiB (torch_rlmpc.validation.MAX_SOLVE_BYTES): use a "
                             f"shorter horizon")

    # ---- serialisation -------------------------------------------------------------------------
    def to_dict(self) -> Dict[str, object]:
        """Plain Python data (numbers, lists): safe to store in a checkpoint; ``from_dict`` inverts it."""
        out = {}
        for f in fields(self):
            if f.name.startswith("_"):
                continue
            v = getattr(self, f.name)
            out[f.name] = [list(r) if isinstance(r, tuple) else r for r in v] if isinstance(v, tuple) else v
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, object]) -> "LinearMPCProblem":
        names = [f.name for f in fields(cls) if not f.name.startswith("_")]
        if not isinstance(d, Mapping) or set(d) - set(names) or set(names[:-1]) - set(d):
            raise ValueError(f"a LinearMPCProblem needs the keys {names}, got "
                             f"{sorted(d) if isinstance(d, Mapping) else type(d).__name__}")
        return cls(**dict(d))

    # ---- derived sizes and layouts ---------------------------------------------------------------
    @functools.cached_property
    def bounded(self) -> Tuple[int, ...]:
        """Indices of the state coordinates with at least one finite bound (they have slacks); made at the
        first read (the problem is frozen), then an attribute of the instance (not pickled)."""
        return tuple(k for k in range(self.nx) if math.isfinite(self.x_lower[k]) or math.isfinite(self.x_upper[k]))

    @functools.cached_property
    def nb(self) -> int:
        """How many state coordinates have slacks, ``len(bounded)`` (made at the first read, as ``bounded``)."""
        return len(self.bounded)

    @property
    def param_shapes(self) -> Dict[str, Tuple[int, ...]]:
        """name -> shape, in the order of theta: ``V0 (1,)``, ``f (nx+nu,)``, ``S (nx, nx)``,
        ``A (nx, nx)``, ``B (nx, nu)``, ``b (nx,)``, ``x_lb (nx,)``, ``x_ub (nx,)``."""
        nx, nu = self.nx, self.nu
        return {"V0": (1,), "f": (nx + nu,), "S": (nx, nx), "A": (nx, nx), "B": (nx, nu), "b": (nx,),
                "x_lb": (nx,), "x_ub": (nx,)}

    @property
    def param_slices(self) -> Dict[str, slice]:
        """name -> slice of theta (entries row-major)."""
        if "slices" not in self._cache:
            out, start = {}, 0
            for name, shape in self.param_shapes.items():
                size = int(np.prod(shape))
                out[name] = slice(start, start + size)
                start += size
            self._cache["slices"] = out
        return self._cache["slices"]

    @property
    def num_params(self) -> int:
        """p, the length of theta."""
        return self.param_slices["x_ub"].stop

    @property
    def model_slice(self) -> slice:
        """The slice of theta holding the model (A, B, b)."""
        return slice(self.param_slices["A"].start, self.param_slices["b"].stop)

    def param_labels(self) -> list:
        """A readable name per entry of theta, e.g. ``A[0,1]`` and ``b[1]``: ``p`` strings."""
        out = []
        for name, shape in self.param_shapes.items():
            if len(shape) == 1:
                out += [f"{name}[{i}]" for i in range(shape[0])]
            else:
                out += [f"{name}[{i},{j}]" for i in range(shape[0]) for j in range(shape[1])]
        return out

    def flatten(self, params: Mapping[str, Tensor]) -> Tensor:
        """theta ``(*batch, p)`` from named parameters ``name -> (*batch, *shape)``."""
        if "param_ndims" not in self._cache:       # (name, len(shape)) in theta's order
            self._cache["param_ndims"] = tuple((name, len(shape)) for name, shape in self.param_shapes.items())
        # each as (*batch, size): a vector parameter of no batch is that already (V0, f, b, x_lb, x_ub), a
        # matrix of no batch its reshape(-1) (the module's own parameters: no shape arithmetic)
        return torch.cat([t if (t := params[name]).ndim == nd == 1 else
                          (t.reshape(-1) if t.ndim == nd else t.reshape(*t.shape[: t.ndim - nd], -1))
                          for name, nd in self._cache["param_ndims"]], dim=-1)

    def unflatten(self, theta: Tensor) -> Dict[str, Tensor]:
        """Named views ``(*batch, *shape)`` of theta ``(*batch, p)``."""
        if theta.shape[-1] != self.num_params:
            raise ValueError(f"theta must have last dimension p={self.num_params}, got shape {tuple(theta.shape)}")
        batch = theta.shape[:-1]
        sl = self.param_slices
        return {name: theta[..., sl[name]].reshape(*batch, *shape) for name, shape in self.param_shapes.items()}

    def rows(self, fixed_action: bool = False) -> RowLayout:
        """The row layout of V(s) (``fixed_action=False``) or of Q(s, a)."""
        key = ("rows", bool(fixed_action))
        if key not in self._cache:
            N, b = self.horizon, self.bounded
            has_up = [math.isfinite(self.x_upper[k]) for _ in range(N) for k in b]
            has_lo = [math.isfinite(self.x_lower[k]) for _ in range(N) for k in b]
            m2 = N * len(b)
            n_u = (N - 1 if fixed_action else N) * self.nu
            self._cache[key] = RowLayout(m2=m2, n_u=n_u, valid=tuple(has_up + has_lo + [True] * (m2 + 2 * n_u)))
        return self._cache[key]

    def v_to_q_mask(self, mask: Tensor) -> Tensor:
        """Active sets of V(s) problems ``(n, m_V)`` mapped to the Q(s, a) problems ``(n, m_Q)``.

        Q(s, a) fixes u_0, so its input-bound rows disappear; the state rows keep their places.
        """
        rv = self.rows(False)
        if mask.dim() != 2 or mask.shape[-1] != rv.m:
            raise ValueError(f"mask must have shape (n, {rv.m}) (active sets of V(s)), got {tuple(mask.shape)}")
        nu = self.nu
        return torch.cat([mask[:, :3 * rv.m2], mask[:, rv.bu][:, nu:], mask[:, rv.bl][:, nu:]], dim=-1)

    def tensor(self, name: str, dtype: torch.dtype = torch.float64, device=None) -> Tensor:
        """A field as a (cached, read-only by convention) tensor; infinite bounds are kept.

        Always a normal tensor, even when first asked for under ``torch.inference_mode()``: an
        inference tensor in the cache would break every later autograd use of the problem
        ("Inference tensors cannot be saved for backward"); and under a ``torch.func`` transform (a
        wrapper of one transform level is dead once it returns)."""
        key = (name, dtype, str(device))
        if key not in self._cache:
            with torch.inference_mode(False), outside_transforms():
                self._cache[key] = torch.tensor(getattr(self, name), dtype=dtype, device=device)
        return self._cache[key]

    def stage_cost(self, x: Tensor, u: Tensor) -> Tensor:
        """The baseline stage cost ``x'Qx + u'Ru + w' max(0, x_lower - x, x - x_upper)``: ``(n,)``.

        Args:
            x: ``(n, nx)``; u: ``(n, nu)``.
        """
        dt, dev = x.dtype, x.device
        Q, R = self.tensor("state_cost", dt, dev), self.tensor("input_cost", dt, dev)
        w = self.tensor("slack_weight", dt, dev)
        viol = (torch.clamp(self.tensor("x_lower", dt, dev) - x, min=0.0)
                + torch.clamp(x - self.tensor("x_upper", dt, dev), min=0.0))
        return ((x @ Q) * x).sum(-1) + ((u @ R) * u).sum(-1) + (viol * w).sum(-1)

    def __getstate__(self):
        return {k: v for k, v in self.__dict__.items() if k not in _DERIVED}

    def __setstate__(self, state):
        self.__dict__.update(state)
        object.__setattr__(self, "_cache", {})
