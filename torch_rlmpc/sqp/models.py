"""The model component: any ``nn.Module`` mapping ``(x (B, nx), u (B, nu)) -> (B, nx)``, as a pure function.

A model owns its parameters (``model.named_parameters()``, in that order); :class:`ModelFunction`
reads them as one flat vector ``(pm,)`` (or one per sample, ``(n, pm)``) and evaluates the model
with ``torch.func.functional_call`` (or calls the module as it is where those are its own parameters
bit for bit and nothing can tell the two apart: :meth:`ModelFunction._own`), so that

- the same module serves a batch whose samples have their own parameters (``torch.func.vmap`` over
  the samples), and autograd reaches the flat parameters (J_Q, J_f, gradients of a loss);
- its linearisation along a trajectory (``A_i = df/dx``, ``B_i = df/du`` at every ``(x_i, u_i)``) is
  one batched reverse pass (:meth:`ModelFunction.jacobians`): the hook from a model to
  the QP (:mod:`torch_rlmpc.sqp.tvqp` condenses it).

:class:`LinearModel` is the linear MPC's ``A x + B u + b`` as such a component: with it the SQP
reproduces the linear MPC (one QP, and a second to confirm it).
"""
from __future__ import annotations

from typing import Dict, List, Optional, Tuple

import torch
from torch import Tensor, nn

from torch_rlmpc.transforms import transform_active


class LinearModel(nn.Module):
    """``f(x, u) = A x + B u + b`` with parameters ``A (nx, nx)``, ``B (nx, nu)``, ``b (nx,)`` (float64).

    Args:
        A, B, b: initial values (arrays, lists or tensors of those shapes).
    """

    affine_in_parameters = True
    """``f`` is affine in ``(A, B, b)``: PEM keeps exact statistics (:mod:`torch_rlmpc.learning.pem_model`)."""

    def __init__(self, A, B, b):
        super().__init__()
        A = torch.as_tensor(A, dtype=torch.float64)
        B = torch.as_tensor(B, dtype=torch.float64)
        b = torch.as_tensor(b, dtype=torch.float64).reshape(-1)
        if A.dim() != 2 or A.shape[0] != A.shape[1] or B.dim() != 2 or B.shape[0] != A.shape[0] or b.shape[0] != A.shape[0]:
            raise ValueError(f"LinearModel needs A (nx, nx), B (nx, nu), b (nx,), got {tuple(A.shape)}, "
                             f"{tuple(B.shape)}, {tuple(b.shape)}")
        self.A, self.B, self.b = nn.Parameter(A.clone()), nn.Parameter(B.clone()), nn.Parameter(b.clone())

    def forward(self, x: Tensor, u: Tensor) -> Tensor:
        """``(B, nx)`` from ``x (B, nx)``, ``u (B, nu)``."""
        return x @ self.A.T + u @ self.B.T + self.b


class _Rollout(nn.Module):
    """A model's states along an input sequence, as one module: a whole simulation is one
    ``functional_call`` (the parameters bound once, not once per step)."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, state: Tensor, U: Tensor) -> Tensor:
        """``(B, N+1, nx)`` from ``state (B, nx)``, ``U (B, N, nu)``: ``x_{i+1} = model(x_i, u_i)``."""
        xs, model = [state] * (U.shape[1] + 1), self.model          # (xs filled below)
        for i in range(U.shape[1]):
            xs[i + 1] = model(xs[i], U[:, i])
        return torch.stack(xs, dim=1)


ROLLOUT_PREFIX = "model."
"""The model's parameter names inside :class:`_Rollout`."""


class ModelFunction:
    """A model as a pure function of its flat parameters.

    Args:
        model: an ``nn.Module`` whose ``forward(x (B, nx), u (B, nu))`` returns ``(B, nx)``; its
            parameters are read in ``named_parameters()`` order, its buffers are used as they are.
        nx, nu: the sizes (checked on one call with zeros: shape, dtype float64, finite).

    A model affine in its parameters may say so with the class attribute ``affine_in_parameters = True``
    (:attr:`affine`): the PEM window then keeps exact statistics instead of relinearising.
    """

    def __init__(self, model: nn.Module, nx: int, nu: int):
        if not isinstance(model, nn.Module):
            raise TypeError(f"model must be a torch.nn.Module with forward(x, u), got {type(model).__name__}")
        self.model, self.nx, self.nu = model, nx, nu
        self.affine = bool(getattr(model, "affine_in_parameters", False))
        """The model declares ``affine_in_parameters = True``: ``f = c(x, u) + J(x, u) w`` (not checked)."""
        named = list(model.named_parameters())
        self.names: List[str] = [n for n, _ in named]
        self.shapes: List[Tuple[int, ...]] = [tuple(p.shape) for _, p in named]
        self.sizes: List[int] = [int(p.numel()) for _, p in named]
        bad = [n for n, p in named if p.dtype != torch.float64]
        if bad:
            raise TypeError(f"the model's parameters must be float64 (call model.double()), got {bad[0]!r} of "
                            f"dtype {dict(named)[bad[0]].dtype}")
        with torch.no_grad():
            y = model(torch.zeros(1, nx, dtype=torch.float64), torch.zeros(1, nu, dtype=torch.float64))
        if not isinstance(y, Tensor) or tuple(y.shape) != (1, nx) or y.dtype != torch.float64:
            got = tuple(y.shape) if isinstance(y, Tensor) else type(y).__name__
            raise ValueError(f"model(x (1, {nx}), u (1, {nu})) must return a float64 tensor of shape (1, {nx}), "
                             f"got {got}")
        self._rollout = _Rollout(model)
        self._cot = None
        """The cotangents of the last plain :meth:`_pullback` (read only, by autograd: kept for the next
        call of the same shape, dtype and device)."""
        self._places: List[Tuple[Tuple[str, ...], str, int, int, Tuple[int, ...]]] = []
        """Per parameter: the submodules' path, its name there, its slice of the flat vector, its shape
        (:meth:`_own` reads the module's parameters by dictionary lookups, no Python call)."""
        start = 0
        for name, shape, size in zip(self.names, self.shapes, self.sizes):
            *path, attr = name.split(".")
            self._places.append((tuple(path), attr, start, start + size, shape))
            start += size
        tensors = [t for _, t in model.named_parameters(remove_duplicate=False)]
        tensors += [t for _, t in model.named_buffers(remove_duplicate=False)]
        self._tied = len({id(t) for t in tensors}) < len(tensors)
        """Some parameter or buffer is shared under two names: ``functional_call`` must tie them (it
        costs a search of the module's names per call, skipped when there is no such tensor)."""

    @property
    def num_params(self) -> int:
        """pm, the length of the model's flat parameter vector."""
        return sum(self.sizes)

    def flat(self) -> Tensor:
        """The model's own parameters as one vector ``(pm,)``, differentiable in them: read by dictionary
        lookups at their places (:attr:`_places`, ``named_parameters()`` order), or by ``parameters()``
        where a place no longer holds a tensor (the module's parameters changed since)."""
        ts = self._placed()
        if ts is None:
            ts = list(self.model.parameters())
        ps = [t.reshape(-1) for t in ts]
        return torch.cat(ps) if ps else torch.zeros(0, dtype=torch.float64)

    def _placed(self):
        """The module's parameters at their places (:attr:`_places`), by dictionary lookups; None where a
        place no longer holds one (the module's parameters changed since)."""
        out = []
        try:
            for path, attr, _, _, _ in self._places:
                m = self.model
                for part in path:
                    m = m._modules[part]
                t = m._parameters[attr]
                if t is None:
                    return None
                out.append(t)
        except (KeyError, AttributeError, TypeError):
            return None
        return out

    def unflatten(self, flat: Tensor) -> Dict[str, Tensor]:
        """Named views of a flat ``(pm,)`` vector."""
        out, start = {}, 0
        for name, shape, size in zip(self.names, self.shapes, self.sizes):
            out[name] = flat[start:start + size].reshape(shape)
            start += size
        return out

    def _own(self, flat: Tensor, graph: bool = False) -> bool:
        """Whether ``flat (pm,)`` holds the module's own parameters bit for bit (the same dtype, shapes and
        strides as the views :meth:`unflatten` makes), so that calling the module as it is computes what
        ``functional_call`` with ``flat`` computes, without its reparametrisation (tens of Python calls
        per call): only where nothing can tell the two apart, i.e. no derivative is asked of ``flat``, no
        ``torch.func`` transform is active, and autograd records nothing (``graph``: it may record, the
        caller reads the derivatives of its own inputs only, not of the module's parameters)."""
        if flat.requires_grad or transform_active() or not (graph or not torch.is_grad_enabled()):
            return False
        ts = self._placed()
        if ts is None:
            return False
        for t, (_, _, start, stop, shape) in zip(ts, self._places):
            if not isinstance(t, Tensor) or t.dtype != torch.float64 or t.shape != shape:
                return False
            v = flat[start:stop].reshape(shape)
            if t.stride() != v.stride() or not torch.equal(t.view(torch.int64), v.view(torch.int64)):
                return False
        return True

    def owns(self, params: Tensor) -> bool:
        """Whether ``params (n, pm)`` is one set for all samples (:meth:`shared`) that is the module's own
        (:meth:`_own`, asked with autograd off): the ``own`` that :meth:`__call__`, :meth:`simulate` and
        :meth:`jacobians` take, for a caller that makes all its calls with these parameters without
        autograd (e.g. the SQP: one test per solve instead of one per call)."""
        return self.shared(params) and self._own(params[0])

    def _one(self, flat: Tensor, x: Tensor, u: Tensor, graph: bool = False, own: Optional[bool] = None) -> Tensor:
        if self._own(flat, graph) if own is None else own:
            return self.model(x, u)
        return torch.func.functional_call(self.model, self.unflatten(flat), (x, u), tie_weights=self._tied)

    def _simulate_one(self, flat: Tensor, state: Tensor, U: Tensor, own: Optional[bool] = None) -> Tensor:
        if self._own(flat) if own is None else own:
            return self._rollout(state, U)
        named = {ROLLOUT_PREFIX + k: v for k, v in self.unflatten(flat).items()}
        return torch.func.functional_call(self._rollout, named, (state, U), tie_weights=self._tied)

    def simulate(self, params: Tensor, state: Tensor, U: Tensor, own: Optional[bool] = None) -> Tensor:
        """States ``(n, N+1, nx)`` of the model from ``state (n, nx)`` under ``U (n, N, nu)`` with
        ``params (n, pm)``: one ``functional_call`` for the whole simulation (per-sample parameters:
        under ``vmap``), each step the same call of the model as :meth:`__call__` at one point per sample.
        ``own``: :meth:`owns` of ``params``, which the caller has, or None (tested here)."""
        if self.shared(params):
            return self._simulate_one(params[0], state, U, own)
        one = lambda th, s, u: self._simulate_one(th, s.unsqueeze(0), u.unsqueeze(0))[0]   # noqa: E731
        return torch.func.vmap(one)(params, state, U)

    @staticmethod
    def shared(params: Tensor) -> bool:
        """Whether a ``(n, pm)`` batch of parameters is one set for all samples (a stride-0 expand or n = 1)."""
        return params.shape[0] == 1 or params.stride(0) == 0

    def __call__(self, params: Tensor, x: Tensor, u: Tensor, graph: bool = False, own: Optional[bool] = None) -> Tensor:
        """``f (n, K, nx)`` at ``x (n, K, nx)``, ``u (n, K, nu)`` with ``params (n, pm)`` (sample i's own).
        ``graph``: the caller differentiates the result in ``x`` and ``u`` only (see :meth:`_own`);
        ``own``: :meth:`owns` of ``params``, which the caller has, or None (tested here)."""
        n, K = x.shape[0], x.shape[1]
        if self.shared(params):
            y = self._one(params[0], x.reshape(n * K, self.nx), u.reshape(n * K, self.nu), graph, own)
            return y.reshape(n, K, self.nx)
        return torch.func.vmap(self._one)(params, x, u)

    def jacobians(self, params: Tensor, x: Tensor, u: Tensor, own: Optional[bool] = None) -> Tuple[Tensor, Tensor, Tensor]:
        """The model and its linearisation at every point of a trajectory, by one reverse pass.

        The model maps each row on its own, so the rows of ``df/d(x, u)`` at all ``n K`` points are one
        vector-Jacobian product: the points repeated ``nx`` times (copy ``j`` for output ``j``), one call
        of the model on the ``nx n K`` rows, one backward with the identity's rows as the cotangents
        (cheaper than ``vmap(jacrev)``, whose batching costs hundreds of small operations per call).

        Args:
            params: ``(n, pm)``; x: ``(n, K, nx)``; u: ``(n, K, nu)``; own: :meth:`owns` of ``params``,
            which the caller has, or None (tested here).
        Returns:
            ``f (n, K, nx)``, ``A = df/dx (n, K, nx, nx)``, ``B = df/du (n, K, nx, nu)`` (detached).
        """
        n, K, nx, nu = x.shape[0], x.shape[1], self.nx, self.nu
        # (detached where they need it: requires_grad is an attribute, detach() a call)
        params = params.detach() if params.requires_grad else params
        x, u = x.detach() if x.requires_grad else x, u.detach() if u.requires_grad else u
        if self.shared(params):           # one parameter set: the rows as one (nx n K, .) batch, copy j first-major
            flat = params[0]
            xr, ur = x.reshape(n * K, nx).repeat(nx, 1), u.reshape(n * K, nu).repeat(nx, 1)
            call = lambda xx, uu, graph=False: self._one(flat, xx, uu, graph, own if graph else None)   # noqa: E731
            # (own holds for the plain pass, graph=True; the vjp pass of _pullback, under a transform, decides again)
        else:                             # per-sample sets: (nx n, K, .), sample i's set on each copy of its rows
            rep = params.repeat(nx, 1)
            xr, ur = x.repeat(nx, 1, 1), u.repeat(nx, 1, 1)
            call = lambda xx, uu, graph=False: self(rep, xx, uu)                  # noqa: E731
        y, gx, gu = self._pullback(call, params, xr, ur)
        f = y[:n * K].view(n, K, nx) if y.dim() == 2 else y[:n]
        A = gx.view(nx, n, K, nx).permute(1, 2, 0, 3)                     # A[i, k, j, :] = d f_j / d x
        B = gu.view(nx, n, K, nu).permute(1, 2, 0, 3)
        return f, A, B

    def _pullback(self, call, params: Tensor, xr: Tensor, ur: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        """``y = call(xr, ur)``, the model with ``params`` on the repeated rows (copy ``j`` first-major;
        ``xr (nx r, nx)``, ``ur (nx r, nu)``, or 3-d ``(nx n, K, .)`` with ``y`` laid out alike), and the
        vector-Jacobian products (``xr``'s and ``ur``'s shapes) of copy ``j``'s output ``j`` (the
        identity's rows as cotangents).

        ``torch.autograd.grad`` in ordinary code (a few Python calls); ``torch.func.vjp`` (the same
        backward, hundreds of Python calls of its own) where autograd cannot: under
        ``torch.inference_mode()``, inside the caller's ``torch.func`` transforms (``requires_grad_``
        is refused in both) or on inference tensors."""
        nx = self.nx
        # (xr and ur are the caller's fresh repeats: outside inference mode never inference tensors)
        plain = not (torch.is_inference_mode_enabled() or transform_active() or params.is_inference())
        if plain:
            with torch.set_grad_enabled(True):     # (enable_grad's own: one Python call fewer)
                xr, ur = xr.requires_grad_(), ur.requires_grad_()
                y = call(xr, ur, graph=True)
        else:
            y, pullback = torch.func.vjp(lambda xx, uu: call(xx, uu), xr, ur)
        cot = self._cot if plain else None        # (the last plain call's, where it fits: the SQP's repeat it)
        if cot is None or cot.shape != y.shape or cot.dtype != y.dtype or cot.device != y.device:
            eye = torch.eye(nx, dtype=y.dtype, device=y.device).view(nx, 1, nx)
            cot = eye.expand(nx, y.numel() // (nx * nx), nx).reshape(y.shape)
            if plain:
                self._cot = cot
        if not plain:
            gx, gu = pullback(cot)
        else:                             # unused inputs get zeros, as from vjp (materialize_grads' checks cost calls)
            gx, gu = torch.autograd.grad(y, (xr, ur), cot, allow_unused=True) if y.requires_grad else (None, None)
            gx = torch.zeros_like(xr) if gx is None else gx
            gu = torch.zeros_like(ur) if gu is None else gu
        return y.detach(), gx, gu

    def parameter_jacobian(self, params: Tensor, x: Tensor, u: Tensor) -> Tuple[Tensor, Tensor]:
        """J_f for system identification: ``f (n, nx)`` and ``df/dparams (n, nx, pm)`` at ``x (n, nx)``,
        ``u (n, nu)`` with ``params (n, pm)`` (autograd of the model, per sample)."""
        params, x, u = params.detach(), x.detach(), u.detach()

        def point(th, xi, ui):
            y = self._one(th, xi.unsqueeze(0), ui.unsqueeze(0))[0]
            return y, y
        J, f = torch.func.vmap(torch.func.jacrev(point, has_aux=True))(params.expand(x.shape[0], -1), x, u)
        return f, J
