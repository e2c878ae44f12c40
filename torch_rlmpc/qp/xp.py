"""Array-namespace adapters: the few operations whose spelling differs between numpy and torch.

A formula shared by the torch path and the small (numpy) path is written once and infers its namespace,
:data:`NP` or :data:`TORCH`, from its arrays (:func:`namespace_of`; no formula takes one as an argument or
tests which one it has: what differs is an attribute here); everything that is spelled alike (``@``, ``+``, ``abs``,
indexing with ``None``, ``.sum(-1)``, ``.reshape``, ``.swapaxes``) is written directly. On numpy the
adapters are the plain numpy calls (no torch in the loop of the small path); on torch plain torch
calls (differentiable where the formula is). ``sum_last`` is ``.sum(-1)`` for a formula on the host
path's every solve: numpy's method goes through a Python frame (``_methods._sum``) to ``np.add.reduce``,
which it calls directly (the same floats); ``all_last`` is ``.all(-1)`` alike.
"""
from __future__ import annotations

import contextlib
import functools

import numpy as np
import torch

from torch_rlmpc.transforms import numpy_of


_NULL = contextlib.nullcontext()
_EYES = {}
"""``(k, dtype) -> (k, k)`` read-only identities of :meth:`_Numpy.eye`."""
_CACHE_MAX = 64


class _Cuts(dict):
    """``sizes -> `` the indices ``(:, i:i + s)`` of :meth:`_Numpy.split_cols`, made at the first ask."""

    def __missing__(self, sizes):
        out, i = [], 0
        for s in sizes:
            out.append((slice(None), slice(i, i + s)))
            i += s
        out = tuple(out)
        if len(self) < _CACHE_MAX:
            self[sizes] = out
        return out


_CUTS = _Cuts()


class _Numpy:
    """The numpy spelling."""

    name = "numpy"
    branch_free = False
    """A data-dependent branch (``if bad.any():``) is cheap here: take it to skip work."""
    where = staticmethod(np.where)
    maximum = staticmethod(np.maximum)
    minimum = staticmethod(np.minimum)
    isfinite = staticmethod(np.isfinite)
    tile = staticmethod(np.tile)
    broadcast_to = staticmethod(np.broadcast_to)
    zeros_like = staticmethod(np.zeros_like)
    sum_last = functools.partial(np.add.reduce, axis=-1)
    """``v.sum(-1)``: what the method calls."""
    all_last = functools.partial(np.logical_and.reduce, axis=-1)
    """``v.all(-1)``: what the method calls, without its frame (``_methods._all``); ``any_last`` alike."""
    any_last = functools.partial(np.logical_or.reduce, axis=-1)

    @staticmethod
    def no_grad():
        """A context without autograd (nothing to do on numpy)."""
        return _NULL

    cat = staticmethod(np.concatenate)
    """``cat(arrays, axis)``: every caller gives the axis (numpy's own default, 0, is not torch's)."""
    stack = staticmethod(np.stack)
    """``stack(arrays, axis)``: the axis given, as for ``cat``."""
    bmm = staticmethod(np.matmul)
    """``bmm(a (n, i, j), b (n, j, k))``: the batched matrix product."""

    @staticmethod
    def unbind(a, axis):
        """The views along ``axis`` (``a[:, i]`` for axis 1) as a tuple (``swapaxes``: a method, where
        ``np.moveaxis`` normalises its axes in Python)."""
        return tuple(a.swapaxes(0, axis))

    @staticmethod
    def flatnonzero(b):
        """The indices ``(k,)`` (int64) of the true entries of a 1-d bool array (the method ``np.flatnonzero``
        calls, without its Python frame)."""
        return b.nonzero()[0]

    copy = staticmethod(np.ndarray.copy)

    @staticmethod
    def full(shape, value, like):
        """``shape`` filled with ``value`` in ``like``'s float dtype."""
        return np.full(shape, value, dtype=like.dtype)

    @staticmethod
    def full_int(shape, value, like):
        """``shape`` filled with ``value``, int64."""
        return np.full(shape, value, dtype=np.int64)

    @staticmethod
    def falses(shape, like):
        return np.zeros(shape, dtype=bool)

    @staticmethod
    def to_torch(a):
        """A tensor viewing ``a`` (the model, a torch module, takes tensors)."""
        return torch.from_numpy(a)

    @staticmethod
    def from_torch(t):
        """A CPU tensor ``t`` (made without autograd) as an array viewing it; inside a grad-type
        ``torch.func`` transform, whose wrappers ``numpy()`` refuses, its values
        (:func:`~torch_rlmpc.transforms.numpy_of`)."""
        try:
            return t.numpy()
        except RuntimeError:
            return numpy_of(t)

    @staticmethod
    def amax(v):
        """Max over the last axis, 0 for an empty one (``np.maximum.reduce``: what ``v.max(-1)`` calls,
        without its two Python frames)."""
        return np.maximum.reduce(v, -1) if v.shape[-1] else np.zeros(v.shape[:-1], dtype=v.dtype)

    @staticmethod
    def clamp_min(v, lo):
        return np.maximum(v, lo)

    @staticmethod
    def floats(b, like):
        """A bool array as ``like``'s float dtype."""
        return b.astype(like.dtype)

    @staticmethod
    def eye(k, like):
        """The ``(k, k)`` identity in ``like``'s float dtype: made once per (k, dtype) and kept read-only
        (the formulas only multiply by it; a write raises)."""
        key = (k, like.dtype)
        e = _EYES.get(key)
        if e is None:
            e = np.eye(k, dtype=like.dtype)
            e.setflags(write=False)
            if len(_EYES) < _CACHE_MAX:
                _EYES[key] = e
        return e

    @staticmethod
    def stable_desc_order(E):
        """Column indices sorting each row of E descending, ties in their order (the method
        ``np.argsort`` calls)."""
        return (-E).argsort(axis=-1, kind="stable")

    @staticmethod
    def take_cols(a, idx):
        """``a[i, idx[i]]`` along axis 1 (trailing axes kept): ``a (n, m, ...)``, ``idx (n, k)`` int ->
        ``(n, k, ...)``. Plain fancy indexing, the index ``np.take_along_axis`` builds."""
        return a[np.arange(a.shape[0])[:, None], idx]

    @staticmethod
    def split_cols(a, sizes):
        """``a (n, sum(sizes), ...)`` cut along axis 1 into views ``(n, s, ...)``, one per size, in order."""
        return tuple(map(a.__getitem__, _CUTS[sizes]))

    @staticmethod
    def arange(k, like):
        return np.arange(k)

    @staticmethod
    def powers(base, k, like):
        """``base ** [0, 1, .., k-1]`` in ``like``'s float dtype."""
        return base ** np.arange(k, dtype=like.dtype)

    @staticmethod
    def field(problem, name, like):
        """A problem's field (a number list, infinities kept) as an array of ``like``'s float dtype."""
        return np.array(getattr(problem, name), dtype=like.dtype)

    @staticmethod
    def index(seq, like):
        """Indices ``seq`` (ints) as this namespace indexes with them: an int64 array."""
        return np.array(seq, dtype=np.int64)

    @staticmethod
    def kron_diag(d, M):
        """``kron(diag(d), M)`` of ``d (k,)``, ``M (r, s)``: ``(k r, k s)``."""
        return np.kron(np.diag(d), M)

    @staticmethod
    def zeros(shape, like):
        return np.zeros(shape, dtype=like.dtype)

    @staticmethod
    def fill_diagonal(block, value):
        """Set the diagonal of every matrix of the view ``block (..., k, k)`` to ``value``, in place (by
        fancy indexing: ``np.einsum``'s writable diagonal view costs its dispatcher's Python frames)."""
        i = np.arange(block.shape[-1])
        block[..., i, i] = value

    @staticmethod
    def asarray(a, like):
        """A numpy array ``a`` (fixed data, bool or float) in ``like``'s kind and float dtype (no copy if it is one)."""
        return np.asarray(a, dtype=like.dtype)


def no_grad():
    """``torch.no_grad()`` where autograd is on, else a null context: the same effect (entering
    ``torch.no_grad`` with autograd already off changes nothing), without its two calls of a nested entry."""
    return torch.no_grad() if torch.is_grad_enabled() else _NULL


class _Torch:
    """The torch spelling."""

    name = "torch"
    branch_free = True
    """A data-dependent branch costs a host sync (on a GPU): write the branch-free form."""
    no_grad = staticmethod(no_grad)
    where = staticmethod(torch.where)
    maximum = staticmethod(torch.maximum)
    minimum = staticmethod(torch.minimum)
    isfinite = staticmethod(torch.isfinite)
    tile = staticmethod(torch.tile)
    broadcast_to = staticmethod(torch.broadcast_to)
    zeros_like = staticmethod(torch.zeros_like)
    sum_last = functools.partial(torch.sum, dim=-1)
    all_last = functools.partial(torch.all, dim=-1)
    any_last = functools.partial(torch.any, dim=-1)

    cat = staticmethod(torch.cat)
    """``cat(tensors, axis)`` (torch's own function: every caller gives the axis, positionally)."""
    stack = staticmethod(torch.stack)
    bmm = staticmethod(torch.bmm)
    """matmul's own kernel for 3-d batches, without its reshapes."""
    unbind = staticmethod(torch.unbind)
    copy = staticmethod(torch.clone)

    @staticmethod
    def flatnonzero(b):
        return torch.nonzero(b).flatten()

    @staticmethod
    def full(shape, value, like):
        return torch.full(shape, value, dtype=like.dtype, device=like.device)

    @staticmethod
    def full_int(shape, value, like):
        return torch.full(shape, value, dtype=torch.int64, device=like.device)

    @staticmethod
    def falses(shape, like):
        return torch.zeros(shape, dtype=torch.bool, device=like.device)

    @staticmethod
    def to_torch(t):
        """``t`` itself."""
        return t

    @staticmethod
    def from_torch(t):
        return t

    @staticmethod
    def amax(v):
        """Max over the last axis, 0 for an empty one (torch refuses that reduction: asked only then)."""
        try:
            return v.amax(-1)
        except IndexError:
            if v.shape[-1]:
                raise
            return v.new_zeros(v.shape[:-1])

    clamp_min = staticmethod(torch.clamp_min)
    """``clamp_min(v, lo)``: ``v.clamp(min=lo)``, the same floats and gradient, without a Python frame."""
    floats = staticmethod(torch.Tensor.type_as)
    """``floats(b, like)``: ``b.to(like.dtype)`` on ``like``'s device (``b.type_as(like)``, one call)."""

    @staticmethod
    def eye(k, like):
        return torch.eye(k, dtype=like.dtype, device=like.device)

    @staticmethod
    def stable_desc_order(E):
        return torch.sort(E, dim=-1, descending=True, stable=True).indices

    @staticmethod
    def take_cols(a, idx):
        d = a.dim()
        return torch.take_along_dim(a, idx if d == 2 else idx.view(*idx.shape, *([1] * (d - 2))), 1)

    split_cols = functools.partial(torch.Tensor.split_with_sizes, dim=1)
    """``split_cols(a, sizes)``: one call for all the views."""

    @staticmethod
    def arange(k, like):
        return torch.arange(k, device=like.device)

    @staticmethod
    def powers(base, k, like):
        return base ** torch.arange(k, dtype=like.dtype, device=like.device)

    @staticmethod
    def field(problem, name, like):
        """The problem's cached tensor of the field (read-only by convention)."""
        return problem.tensor(name, like.dtype, like.device)

    @staticmethod
    def index(seq, like):
        """A list (torch indexes with it as with a tensor of it)."""
        return list(seq)

    @staticmethod
    def kron_diag(d, M):
        return torch.kron(torch.diag(d), M)

    @staticmethod
    def zeros(shape, like):
        return torch.zeros(shape, dtype=like.dtype, device=like.device)

    @staticmethod
    def fill_diagonal(block, value):
        block.diagonal(dim1=-2, dim2=-1).fill_(value)

    @staticmethod
    def asarray(a, like):
        return torch.as_tensor(a, dtype=like.dtype, device=like.device)


NP = _Numpy()
"""numpy."""
TORCH = _Torch()
"""torch."""


def namespace_of(a):
    """The namespace of an array: :data:`TORCH` for a tensor, :data:`NP` for a numpy array (the exact
    types are told apart by ``type``; a subclass by ``isinstance``)."""
    t = type(a)
    if t is np.ndarray:
        return NP
    return TORCH if t is torch.Tensor or isinstance(a, torch.Tensor) else NP
