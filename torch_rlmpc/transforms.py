"""The MPC modules under ``torch.func`` transforms (``grad``, ``jacrev``, ``vjp``, ``vmap``, ``functional_call``).

Inside a transform the tensors are functorch wrappers: a ``grad``/``vjp``/``jacrev`` level wraps each
tensor in a tracking tensor that has no storage of its own, a ``vmap`` level in a batched tensor
whose values are not known at that level. The solvers' numpy and C parts (the small-batch path,
DAQP's active sets) read values, so:

- :func:`numpy_of` reads a tensor's values into numpy under grad-type levels too (the wrappers
  peeled off), for code that only reads numbers that carry no derivative (DAQP's active sets, the
  small path's detached arithmetic). Outside a transform it is ``t.detach().cpu().numpy()``:
  ordinary calls run the same operations as before.
- :func:`outside_transforms` makes the caches' tensors (the problem's fields, the condition
  probes) ordinary ones when they are first asked for inside a transform.
- :func:`refuse_vmap` raises one clear error where a solve meets a vmap level (the active-set
  solver and the SQP branch on the data, which vmap cannot trace; the modules take a batch
  dimension natively); :func:`vmap_message` is its text, one message for both MPC kinds.
"""
from __future__ import annotations

import contextlib

import numpy as np
import torch
from torch import Tensor


def transform_active() -> bool:
    """Whether a ``torch.func`` transform is active (one cheap call; False in ordinary code)."""
    return torch._C._functorch.maybe_current_level() is not None


def vmapped(x) -> bool:
    """Whether ``x`` is (or wraps) a ``torch.func.vmap`` batched tensor: its values are not known at
    this level, so no data-dependent check or branch can run on it."""
    f = torch._C._functorch
    if f.maybe_current_level() is None:          # no functorch transform active: one cheap call
        return False
    while isinstance(x, Tensor) and f.is_functorch_wrapped_tensor(x):
        if f.is_batchedtensor(x):
            return True
        x = f.get_unwrapped(x)
    return False


def vmap_message(call: str) -> str:
    """The error of a solve under ``torch.func.vmap``, naming ``call`` and what to use instead."""
    return (f"{call} cannot run under torch.func.vmap: its active-set solver branches on the data (which "
            "constraints are active, whether a solution is certified); it is batched already, so call it on a "
            "(B, nx) batch instead, with theta (B, p) for one parameter set per sample (predict is vmap-able)")


def refuse_vmap(call: str, *tensors) -> None:
    """RuntimeError(:func:`vmap_message`) when any of ``tensors`` (None allowed) is batched by vmap."""
    if transform_active() and any(vmapped(t) for t in tensors):
        raise RuntimeError(vmap_message(call))


def outside_transforms():
    """A context in which tensors are made as ordinary tensors even inside a ``torch.func`` transform
    (functorch's dispatch off; a no-op context outside one): for the values a cache keeps, which
    must not be one transform level's wrappers (dead once the transform returns)."""
    return torch._C._DisableFuncTorch() if transform_active() else contextlib.nullcontext()


def numpy_of(t: Tensor) -> np.ndarray:
    """``t.detach().cpu().numpy()``, also inside a ``torch.func`` grad-type transform (``grad``, ``vjp``,
    ``jacrev``, ``functional_call`` under them), whose tracking tensors have no storage: there the
    wrappers are peeled off with functorch's dispatch off, and the values are read. For numbers that
    carry no derivative (the active sets of DAQP, the small path's detached arithmetic). A
    vmap-batched tensor (its values are not one tensor's) is refused with :func:`vmap_message`."""
    f = torch._C._functorch
    if f.maybe_current_level() is None:
        return t.detach().cpu().numpy()
    with torch._C._DisableFuncTorch():
        while f.is_functorch_wrapped_tensor(t):
            if f.is_batchedtensor(t):
                raise RuntimeError(vmap_message("the MPC's solve"))
            t = f.get_unwrapped(t)
        return t.detach().cpu().numpy()
