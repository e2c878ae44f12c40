"""The checks of input from user code: numbers, arrays, devices, memory estimates, env outputs.

One rule for numbers, applied by every entry point (the problem's fields, the module's parameters,
states, actions, theta, the trainer's config, an env's observations, costs and safety box):

- **complex and boolean values are refused** (TypeError naming the input): a complex matrix cast
  to real silently drops its imaginary part, and a boolean one is almost always a mask passed by
  mistake;
- **numpy arrays, lists and Python numbers of integers convert to float64** (``[[1, 0], [0, 1]]``
  is a common way to write a matrix);
- **a torch tensor must already be floating point** (float32 / float64): an integer tensor is
  refused (TypeError) wherever a tensor is taken (state, action, theta, parameters, problem
  fields), since a tensor's dtype is a deliberate choice and integer states are a bug upstream;
- strings, None and objects are refused (TypeError naming the input and what it must be).

Devices: the library computes on the CPU (and on CUDA when torch sees a CUDA device); a tensor on
any other device (``meta``, ``mps``, ...) is refused with a ValueError naming it.

Memory: :func:`solve_bytes` estimates what one batched solve allocates, and :func:`check_solve_memory`
refuses a solve past :data:`MAX_SOLVE_BYTES` before anything is allocated; :func:`check_record_memory`
does the same for a trainer's per-step records.
"""
from __future__ import annotations

import numbers
import os
from typing import Optional, Tuple

import numpy as np
import torch
from torch import Tensor

MAX_HORIZON = 10_000
"""The longest horizon a :class:`~torch_rlmpc.problem.LinearMPCProblem` accepts. The condensed QP
is dense in its ``N nu`` inputs and ``N nb`` slacks, with ``O(N^2)`` blocks: at N = 10^4 one QP of
the smallest problem (nx = 2, nu = 1) needs about 20 GB (see :func:`solve_bytes`); the paper uses 10."""

MAX_SOLVE_BYTES = 4 << 30
"""The most memory (bytes, estimated by :func:`solve_bytes`) one batched solve may need (4 GiB);
past it a solve is refused before anything is allocated. Raise it (``torch_rlmpc.validation.MAX_SOLVE_BYTES``)
on a machine with more memory."""

MAX_STEPS = 2 ** 31 - 1
"""The most closed-loop steps a run may be asked for (the CLIs' cap of ``--steps``)."""


def describe(value) -> str:
    """A short repr of a user value for an error message (arrays abbreviated, at most ~80 characters)."""
    if isinstance(value, (np.ndarray, Tensor)):
        arr = value.detach().cpu().numpy() if isinstance(value, Tensor) and value.device.type != "meta" else value
        if isinstance(arr, np.ndarray):
            text = np.array2string(arr.reshape(-1)[:6], precision=4, separator=", ")
            return f"{type(value).__name__} of shape {tuple(value.shape)} and dtype {value.dtype}: {text}"
        return f"{type(value).__name__} of shape {tuple(value.shape)} on {value.device}"
    text = " ".join(repr(value).split())
    return text if len(text) <= 80 else text[:77] + "..."


def refuse_kind(name: str, kind: str, dtype) -> None:
    """TypeError for a complex or boolean dtype (numpy ``kind`` letter), naming the input."""
    if kind == "c":
        raise TypeError(f"{name} must be real numbers, got complex values (dtype {dtype}); pass the real part "
                        f"explicitly if that is what you mean")
    if kind == "b":
        raise TypeError(f"{name} must be real numbers, got booleans (dtype {dtype})")


def check_device(name: str, x: Tensor) -> None:
    """ValueError unless tensor ``x`` is on a device the library computes on (cpu; cuda when present)."""
    t = x.device.type
    if t == "cpu" or (t == "cuda" and torch.cuda.is_available()):
        return
    raise ValueError(f"{name} is on device {str(x.device)!r}; the library computes on the CPU (supported devices: "
                     f"cpu, and cuda when torch sees a CUDA device): move it with .to('cpu')")


def real_tensor(name: str, x, expected: str) -> Tensor:
    """``x`` as a real tensor under the module's number rule: a tensor must be floating point, arrays
    and lists of integers or floats convert to float64; complex, bool, strings and objects raise
    TypeError naming ``name`` (``expected`` says what it must be)."""
    if isinstance(x, Tensor):
        if x.is_complex() or x.dtype == torch.bool:
            refuse_kind(name, "c" if x.is_complex() else "b", x.dtype)
        if not x.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor (float32 or float64), got dtype {x.dtype}; "
                            f"convert it with .double()")
        check_device(name, x)
        return x
    try:
        arr = np.asarray(x)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be {expected}, got {type(x).__name__}") from None
    if arr.dtype.kind in "cb":
        refuse_kind(name, arr.dtype.kind, arr.dtype)
    if arr.dtype.kind not in "iuf" or x is None:
        raise TypeError(f"{name} must be {expected}, got {describe(x)}")
    return torch.as_tensor(arr.astype(np.float64, copy=False))


def real_array(name: str, x, expected: str) -> np.ndarray:
    """:func:`real_tensor` as a float64 numpy array (for fixed data: problem fields, boxes, models)."""
    t = real_tensor(name, x, expected)
    return t.detach().cpu().numpy().astype(np.float64, copy=False)


def real_number(name: str, x, expected: str) -> float:
    """A real scalar (int, float, numpy number, 0-d array); complex, bool, strings, None raise TypeError."""
    if isinstance(x, (bool, np.bool_)):
        raise TypeError(f"{name} must be {expected}, got the boolean {x!r}")
    if isinstance(x, numbers.Real):
        return float(x)
    if isinstance(x, (np.ndarray, Tensor)) and x.ndim == 0:
        return real_number(name, x.item(), expected)
    if isinstance(x, numbers.Complex):
        raise TypeError(f"{name} must be {expected}, got the complex number {x!r}")
    raise TypeError(f"{name} must be {expected}, got {describe(x)}")


def integer(name: str, x, low: int, high: int, error=ValueError) -> int:
    """An integer in ``[low, high]`` (bool, floats, strings refused): ``error`` naming ``name`` and the range."""
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, np.integer)) or not low <= x <= high:
        raise error(f"{name} must be an integer in [{low}, {high}], got {describe(x)}")
    return int(x)


# ---- memory ---------------------------------------------------------------------------------------
DENSE_CHUNK_BYTES = 64 << 20
"""Where a solver reads the dense form one QP at a time (DAQP), the QPs are put in dense form in
chunks of at most this many bytes (at least one QP per chunk): see :func:`dense_chunk`."""


def dense_qp_bytes(nz: int, m: int) -> int:
    """Bytes of the dense form of one QP of ``nz`` variables and ``m`` rows
    (:func:`~torch_rlmpc.qp.condensed.dense_form`): ``Hd (nz, nz)`` and ``Gd (m, nz)`` in float64."""
    return 8 * int(nz) * (int(nz) + int(m))


def dense_bytes(problem, fixed_action: bool = False) -> int:
    """:func:`dense_qp_bytes` of one QP of ``problem``: ``nz = n_u + N nb`` and ``m`` the rows of
    :meth:`~torch_rlmpc.problem.LinearMPCProblem.rows` (absent rows included). It is dense in the
    ``N nb`` slacks (``3 N nb`` rows by ``N nb`` columns): the largest allocation of any path that takes it."""
    rows = problem.rows(fixed_action)
    return dense_qp_bytes(rows.n_u + rows.m2, rows.m)


def dense_chunk(n: int, per_qp: int) -> int:
    """How many of ``n`` QPs of ``per_qp`` dense bytes each a solver that reads the dense form one QP
    at a time puts in dense form at once: as many as fit :data:`DENSE_CHUNK_BYTES`, at least 1, at most ``n``."""
    return max(1, min(int(n), DENSE_CHUNK_BYTES // max(1, int(per_qp))))


def solve_bytes(problem, n: int, fixed_action: bool = False, dense: int = 0) -> int:
    """Estimated peak memory (bytes) of one batched solve of ``n`` problems, ``dense`` of them held
    in dense form at once.

    Per problem, in float64: the condensed prediction ``Tfull (N+1, nx, n_u)`` and the state rows
    ``T (N nb, n_u)`` of :func:`~torch_rlmpc.qp.condensed.build_qp`, the Hessian ``(n_u, n_u)``, and a dense
    KKT / Schur-complement block of the ``n_u + N nb`` variables (the active-set and interior-point
    solvers factor one); plus :func:`dense_bytes` for each QP in dense form (the backends that read
    it: DAQP, qpth, and the small path's residual; ``Backend.dense_qps`` says how many); all times 2
    for the temporaries of the solve. ``n_u = N nu`` (``(N-1) nu`` for Q(s, a)). An estimate to the
    factor of 2, meant to refuse absurd sizes, not to budget tight ones.
    """
    N, nx, nu, nb = problem.horizon, problem.nx, problem.nu, problem.nb
    n_u = (N - 1 if fixed_action else N) * nu
    m2 = N * nb
    per = (N + 1) * nx * n_u + m2 * n_u + n_u * n_u + (n_u + m2) ** 2
    return 2 * (8 * int(n) * per + int(dense) * dense_bytes(problem, fixed_action))


def _gib(b: float) -> str:
    return f"{b / 2 ** 30:.3g} GiB"


def check_solve_memory(problem, n: int, what: str = "the solve", dense: Optional[int] = None) -> None:
    """ValueError when :func:`solve_bytes` of ``n`` problems, ``dense`` of them in dense form at once
    (None: the default backend's :func:`dense_chunk`), exceeds :data:`MAX_SOLVE_BYTES`."""
    dense = dense_chunk(n, dense_bytes(problem)) if dense is None else dense
    need = solve_bytes(problem, n, dense=dense)
    if need > MAX_SOLVE_BYTES:
        form = f", {_gib(2 * dense * dense_bytes(problem))} of it for the dense form of {dense} QP(s)" if dense else ""
        raise ValueError(f"{what} of {n} problem(s) with horizon {problem.horizon} (nx={problem.nx}, nu={problem.nu}) "
                         f"would need about {_gib(need)} of memory{form}, over the limit of {_gib(MAX_SOLVE_BYTES)} "
                         f"(torch_rlmpc.validation.MAX_SOLVE_BYTES): use a smaller batch or horizon")


def machine_memory() -> Optional[int]:
    """Physical memory of this machine in bytes, or None where the OS does not say."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return None


def record_bytes(steps: int, runs: int, nx: int, nu: int, n_records: int) -> int:
    """Estimated memory (bytes) of a trainer's records: per step and run ``n_records`` floats, the
    action and the state (float64), plus about 112 bytes of numpy overhead per array per step; times 2
    for the stacked :class:`~torch_rlmpc.learning.history.History` made at the end."""
    per_step = 8 * runs * (n_records + nu + nx) + 112 * (n_records + 2)
    return 2 * int(steps) * per_step


def check_record_memory(steps: int, runs: int, nx: int, nu: int, n_records: int) -> None:
    """ValueError when the records of ``steps`` steps of ``runs`` runs would not fit in half this
    machine's physical memory (4 GiB where the OS does not say)."""
    need = record_bytes(steps, runs, nx, nu, n_records)
    total = machine_memory()
    limit = total // 2 if total else 4 << 30
    if need > limit:
        raise ValueError(f"steps={steps} for {runs} run(s) would keep about {_gib(need)} of per-step records, more "
                         f"than half this machine's memory ({_gib(limit)}): run fewer steps (or in chunks with "
                         f"checkpoints)")


# ---- boxes and models -----------------------------------------------------------------------------
def check_box(name: str, box, nx: int) -> Optional[Tuple[Tuple[float, ...], Tuple[float, ...]]]:
    """A safety box ``(low, high)``: two sequences of ``nx`` real numbers (``+-inf`` allowed, NaN not)
    with ``low < high``; returned as two float tuples, or None for ``box=None``. Raises TypeError /
    ValueError naming ``name``."""
    if box is None:
        return None
    if isinstance(box, (str, bytes)) or not hasattr(box, "__len__") or len(box) != 2:
        raise ValueError(f"{name} must be a pair (low, high) of {nx} numbers each, got {describe(box)}")
    lo, hi = (real_array(f"{name}[{k}]", box[k], f"{nx} numbers") for k in (0, 1))
    for k, c in enumerate((lo, hi)):
        if c.shape != (nx,):
            raise ValueError(f"{name}[{k}] must hold {nx} numbers (the problem's nx), got shape {c.shape}")
        if np.isnan(c).any():
            raise ValueError(f"{name}[{k}] contains NaN (use -inf / +inf for an open side)")
    if not (lo < hi).all():
        raise ValueError(f"{name} must have low < high in every coordinate, got low {lo.tolist()} and high {hi.tolist()}")
    return tuple(float(v) for v in lo), tuple(float(v) for v in hi)


def check_true_model(true_model, nx: int, nu: int) -> Optional[Tensor]:
    """``(A (nx, nx), B (nx, nu), b (nx,))`` of finite real numbers as one flat float64 tensor, or None."""
    if true_model is None:
        return None
    if isinstance(true_model, (str, bytes)) or not hasattr(true_model, "__len__") or len(true_model) != 3:
        raise ValueError(f"true_model must be (A (nx, nx), B (nx, nu), b (nx,)) of the problem's sizes or None, "
                         f"got {describe(true_model)}")
    parts = []
    for label, v, shape in zip("ABb", true_model, ((nx, nx), (nx, nu), (nx,))):
        arr = real_array(f"true_model's {label}", v, f"an array of shape {shape}")
        if arr.shape != shape and not (len(shape) == 1 and arr.size == shape[0] and arr.ndim <= 1):
            raise ValueError(f"true_model's {label} must have shape {shape} (the problem's sizes), got {arr.shape}")
        if not np.isfinite(arr).all():
            raise ValueError(f"true_model's {label} contains NaN or inf")
        parts.append(torch.from_numpy(np.ascontiguousarray(arr).reshape(-1)))
    return torch.cat(parts)


# ---- the entries of a checkpoint (each part of the trainer checks its own: see torch_rlmpc.learning.checkpoint) ----
def entry_error(entry: str, why: str) -> ValueError:
    """The ValueError for a checkpoint entry that is wrong: ``entry 'buffer.s' must be ...``."""
    return ValueError(f"entry {entry!r} {why}")


def check_entry_tensor(entry: str, value, shape, dtype, finite: bool = False) -> None:
    """Raise :func:`entry_error` unless ``value`` is a dense CPU tensor of ``dtype`` and ``shape`` (finite if asked)."""
    if not isinstance(value, Tensor):
        raise entry_error(entry, f"must be a tensor, got {type(value).__name__}")
    if value.dtype != dtype or tuple(value.shape) != tuple(shape):
        raise entry_error(entry, f"must be a {dtype} tensor of shape {tuple(shape)}, got {value.dtype} "
                                 f"{tuple(value.shape)}")
    if value.layout != torch.strided or value.device.type != "cpu":
        raise entry_error(entry, "must be a dense CPU tensor")
    if finite and not bool(torch.isfinite(value).all()):
        raise entry_error(entry, "holds NaN or infinite values")


def check_entry_integer(entry: str, value, low: int = 0) -> None:
    """Raise :func:`entry_error` unless ``value`` is an int (not a bool) ``>= low``."""
    if type(value) is not int or value < low:
        raise entry_error(entry, f"must be an integer >= {low}, got {value!r}")


def check_entry_dict(entry: str, value) -> dict:
    """``value`` if it is a dict, else raise :func:`entry_error`."""
    if not isinstance(value, dict):
        raise entry_error(entry, "must be a dict")
    return value


def check_warm_start(n: int, m: int, warm_start) -> None:
    """Raise ValueError unless ``warm_start`` is a tensor of shape ``(n, m)`` (one active set per QP)."""
    if not isinstance(warm_start, Tensor) or tuple(warm_start.shape) != (n, m):
        shape = tuple(warm_start.shape) if isinstance(warm_start, Tensor) else type(warm_start).__name__
        raise ValueError(f"warm_start must be a bool tensor of shape ({n}, {m}) (one active set per QP), got {shape}")
