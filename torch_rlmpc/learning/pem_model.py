"""PEM for a model of one's own: Gauss-Newton on the model's Jacobian over a forgotten window of transitions.

A model ``f_w(s, a)`` that is any ``nn.Module`` has no sufficient statistics (the linear model's
``G, Y`` of :mod:`torch_rlmpc.learning.pem`), so the window keeps the transitions themselves: the
last ``K`` of every run (a ring; :func:`window_capacity`), transition k of n weighted by
``w_k = lam^(n - 1 - k)`` (``lam = 1 - 1 / memory``). The PEM loss at the model part ``w`` of theta,

    phi(w) = sum_k w_k ||s'_k - f_w(s_k, a_k)||^2,

is linearised at the current parameters on every call of :meth:`ModelWindow.compressed`: with
``J_k = df/dw (s_k, a_k) (nx, pm)`` (autograd of the model) and ``r_k = s'_k - f_w(s_k, a_k)``,
the Gauss-Newton normal equations are ``H = sum_k w_k J_k^T J_k (pm, pm)`` and ``g = sum_k w_k J_k^T r_k``.
The strategies get them in the square-root form of the linear window: ``H = U diag(l) U^T``,
rows ``C^T = diag(sqrt l) U^T`` in the model's columns of theta and ``e = diag(1/sqrt l) U^T g``,
so that ``J^T J = H`` and ``J^T e = g`` (eigenvalues below ``rtol`` of the largest dropped: no data
in that direction). ``||e||^2`` is the decrease of the Gauss-Newton model of phi at its minimum,
and :meth:`ModelWindow.fit_loss` that minimum ``phi(w) - ||e||^2``: for a model linear in its
parameters (:class:`~torch_rlmpc.sqp.models.LinearModel`, or physics with unknown linear
coefficients) both are exact, and one full step is the least-squares fit of the window.

Cost: one ``vmap(jacrev)`` over the stored transitions per update, ``O(K)``. A model that declares
itself affine in its parameters (``affine_in_parameters = True``: ``f_w(s, a) = c(s, a) + J(s, a) w``,
:class:`~torch_rlmpc.sqp.models.LinearModel`, the pendulum case) has ``J_k`` independent of ``w``, so
the window keeps the exact forgotten statistics ``G = sum w_k J_k^T J_k``, ``h = sum w_k J_k^T y_k``
and ``yy = sum w_k ||y_k||^2`` of ``y_k = s'_k - c_k`` (``c_k = f_0(s_k, a_k)``), updated per
transition (forgotten by ``lam``; the transition leaving the ring subtracted with its weight
``lam^K``): then ``H = G``, ``g = h - G w`` and ``phi(w) = yy - 2 w^T h + w^T G w``, ``O(1)`` per
update (one model Jacobian per new transition, and one per transition leaving the ring).
"""
from __future__ import annotations

import math
from typing import Callable, Dict, Optional, Tuple

import torch
from torch import Tensor

from torch_rlmpc.learning.pem import psd_root
from torch_rlmpc.validation import check_entry_dict, check_entry_tensor, entry_error

WINDOW_SPAN = 5.0
"""The window keeps ``WINDOW_SPAN x memory`` transitions (older ones weigh below ``e^-5``) ..."""
MAX_WINDOW = 2048
"""... but at most this many per run (and this many without forgetting)."""


def window_capacity(memory: float) -> int:
    """``K``, the transitions a run's window keeps for a ``memory`` (``>= 1``, or inf)."""
    if not (memory >= 1):
        raise ValueError(f"memory must be >= 1 transition (inf: no forgetting), got {memory!r}")
    return MAX_WINDOW if not math.isfinite(memory) else int(min(MAX_WINDOW, math.ceil(WINDOW_SPAN * memory)))


class ModelWindow:
    """The forgotten transitions of R runs and their Gauss-Newton PEM problem.

    Args:
        runs: R; nx, nu: the sizes; num_params: p (the length of theta);
        model_slice: the model's part of theta (``pm`` entries);
        jacobian: ``(params (n, pm), x (n, nx), u (n, nu)) -> (f (n, nx), J (n, nx, pm))``, the model's
            prediction and its parameter Jacobian (:meth:`~torch_rlmpc.sqp.models.ModelFunction.parameter_jacobian`);
        memory: the effective number of transitions remembered (``>= 1``; inf: no forgetting).
        affine: the model is affine in its parameters: keep the exact statistics (see the module doc).
    """

    def __init__(self, runs: int, nx: int, nu: int, num_params: int, model_slice: slice,
                 jacobian: Callable[[Tensor, Tensor, Tensor], Tuple[Tensor, Tensor]], memory: float,
                 dtype=torch.float64, affine: bool = False):
        self.capacity = K = window_capacity(memory)
        self.memory = float(memory)
        self.forgetting = 1.0 - 1.0 / float(memory) if math.isfinite(memory) else 1.0
        self.nx, self.nu, self.num_params, self.model_slice, self.jacobian = nx, nu, num_params, model_slice, jacobian
        self.s = torch.zeros(runs, K, nx, dtype=dtype)
        self.a = torch.zeros(runs, K, nu, dtype=dtype)
        self.s2 = torch.zeros(runs, K, nx, dtype=dtype)
        self.count = torch.zeros(runs, dtype=torch.int64)
        pm = self.pm = model_slice.stop - model_slice.start
        self.stats: Optional[Dict[str, Tensor]] = None if not affine else {
            "G": torch.zeros(runs, pm, pm, dtype=dtype), "h": torch.zeros(runs, pm, dtype=dtype),
            "yy": torch.zeros(runs, dtype=dtype)}
        self._fit: Optional[Tuple[float, Tensor]] = None

    def add(self, s: Tensor, a: Tensor, s2: Tensor, live: Tensor) -> None:
        """Take one transition per run: ``s (R, nx)``, ``a (R, nu)``, ``s2 (R, nx)``; runs with
        ``live (R,)`` False, or a non-finite transition, keep their window."""
        ok = (live & torch.isfinite(s).all(-1) & torch.isfinite(a).all(-1) & torch.isfinite(s2).all(-1))
        rows = torch.nonzero(ok).flatten()
        if rows.numel():
            slot = self.count[rows] % self.capacity
            if self.stats is not None:
                self._forget(rows, slot, s[rows], a[rows], s2[rows])
            self.s[rows, slot], self.a[rows, slot], self.s2[rows, slot] = s[rows], a[rows], s2[rows]
            self.count[rows] += 1
        self._fit = None

    def _terms(self, s: Tensor, a: Tensor, s2: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        """One transition's ``J^T J (k, pm, pm)``, ``J^T y (k, pm)``, ``||y||^2 (k,)`` (affine model)."""
        c, J = self.jacobian(s.new_zeros(s.shape[0], self.pm), s, a)
        y = s2 - c
        return J.mT @ J, (J.mT @ y.unsqueeze(-1)).squeeze(-1), y.pow(2).sum(-1)

    def _forget(self, rows: Tensor, slot: Tensor, s: Tensor, a: Tensor, s2: Tensor) -> None:
        """The statistics of ``rows`` one transition on: forgotten by lam, the new one added and the one
        leaving a full ring (weight ``lam^K`` by now) subtracted."""
        lam, K = self.forgetting, self.capacity
        new = self._terms(s, a, s2)
        full = (self.count[rows] >= K).to(s.dtype)
        old = self._terms(self.s[rows, slot], self.a[rows, slot], self.s2[rows, slot])
        leave = full * lam ** K
        for key, n_, o_ in zip(("G", "h", "yy"), new, old):
            w = leave.view(-1, *([1] * (o_.dim() - 1)))
            self.stats[key][rows] = lam * self.stats[key][rows] + n_ - w * o_

    def weights(self) -> Tensor:
        """``(R, K)`` the forgetting weight of every slot (0 where empty)."""
        K = self.capacity
        j = torch.arange(K, dtype=torch.int64)
        n = self.count.unsqueeze(-1)
        age = torch.remainder(n - 1 - j, K)
        w = torch.pow(torch.tensor(self.forgetting, dtype=self.s.dtype), age.to(self.s.dtype))
        return torch.where(age < n, w, torch.zeros_like(w))

    def _normal_equations(self, theta: Tensor):
        """``H (R, pm, pm)``, ``g (R, pm)`` and the loss ``phi (R,)`` at ``theta (R, p)``."""
        if self.stats is not None:
            m = theta[:, self.model_slice].detach()
            G, h = self.stats["G"], self.stats["h"]
            Gm = (G @ m.unsqueeze(-1)).squeeze(-1)
            return G.clone(), h - Gm, self.stats["yy"] - 2.0 * (m * h).sum(-1) + (m * Gm).sum(-1)
        R, nx, nu = theta.shape[0], self.nx, self.nu
        used = int(min(self.capacity, int(self.count.max()) if R else 0))
        pm = self.model_slice.stop - self.model_slice.start
        if used == 0:
            z = theta.new_zeros
            return z(R, pm, pm), z(R, pm), z(R)
        w = self.weights()[:, :used]
        params = theta[:, self.model_slice].detach().unsqueeze(1).expand(R, used, pm).reshape(R * used, pm)
        f, J = self.jacobian(params, self.s[:, :used].reshape(-1, nx), self.a[:, :used].reshape(-1, nu))
        f, J = f.reshape(R, used, nx), J.reshape(R, used, nx, pm)
        has = (w > 0).unsqueeze(-1)
        r = torch.where(has, self.s2[:, :used] - f, torch.zeros_like(f))
        J = torch.where(has.unsqueeze(-1), J, torch.zeros_like(J))
        H = torch.einsum("rk,rkip,rkiq->rpq", w, J, J)
        g = torch.einsum("rk,rkip,rki->rp", w, J, r)
        return H, g, (w * r.pow(2).sum(-1)).sum(-1)

    def compressed(self, theta: Tensor, rtol: float = 1e-12) -> Tuple[Tensor, Tensor]:
        """The square-root Gauss-Newton PEM problem at ``theta (R, p)``: ``(J_f (R, pm, p), e (R, pm))``
        with ``J_f^T J_f = H`` and ``J_f^T e = g`` of the window (see the module doc)."""
        R, p = theta.shape
        H, g, loss = self._normal_equations(theta)
        U, root, inv_root = psd_root(H, rtol)
        Ct = root.unsqueeze(-1) * U.transpose(-1, -2)                                   # (R, pm, pm)
        e = inv_root * (U.transpose(-1, -2) @ g.unsqueeze(-1)).squeeze(-1)              # (R, pm)
        J = theta.new_zeros(R, Ct.shape[1], p)
        J[:, :, self.model_slice] = Ct
        self._fit = (rtol, (loss - e.pow(2).sum(-1)).clamp(min=0.0))
        return J, e

    def fit_loss(self, rtol: float = 1e-12) -> Tensor:
        """``(R,)`` the minimum of the Gauss-Newton model of the window's loss at the parameters of the
        last :meth:`compressed` call (``>= 0``)."""
        if self._fit is None or self._fit[0] != rtol:
            raise RuntimeError("ModelWindow.fit_loss needs compressed(theta) first (it linearises the model there)")
        return self._fit[1]

    def state_dict(self) -> Dict[str, Tensor]:
        stats = {} if self.stats is None else {k: v.clone() for k, v in self.stats.items()}
        return {"s": self.s.clone(), "a": self.a.clone(), "s2": self.s2.clone(), "count": self.count.clone(), **stats}

    @staticmethod
    def check_state(sd, runs: int, nx: int, nu: int, memory: float) -> None:
        """Validate a :meth:`state_dict` of R runs' windows: float64 ``s (R, K, nx)``, ``a (R, K, nu)``,
        ``s2 (R, K, nx)`` (``K = window_capacity(memory)``) and int64 ``count (R,) >= 0``. Raises
        ValueError naming the entry (``pem.s``, ...)."""
        pem = check_entry_dict("pem", sd)
        K = window_capacity(memory)
        for key, width in (("s", nx), ("a", nu), ("s2", nx)):
            check_entry_tensor(f"pem.{key}", pem.get(key), (runs, K, width), torch.float64, finite=True)
        check_entry_tensor("pem.count", pem.get("count"), (runs,), torch.int64)
        if bool((pem["count"] < 0).any()):
            raise entry_error("pem.count", "must hold non-negative transition counts")
        if "G" in pem:                  # the statistics of a model affine in its parameters
            G = pem["G"]
            pm = G.shape[-1] if isinstance(G, torch.Tensor) and G.dim() == 3 else 0
            for key, shape in (("G", (runs, pm, pm)), ("h", (runs, pm)), ("yy", (runs,))):
                check_entry_tensor(f"pem.{key}", pem.get(key), shape, torch.float64, finite=True)

    def load_state_dict(self, sd: Dict[str, object]) -> None:
        """Restore a :meth:`state_dict` of a window of the same sizes (checked first: :meth:`check_state`)."""
        self.check_state(sd, self.count.shape[0], self.nx, self.nu, self.memory)
        if ("G" in sd) != (self.stats is not None) or ("G" in sd and sd["G"].shape[-1] != self.pm):
            raise entry_error("pem.G", "must be present exactly for a model affine in its parameters, "
                                       f"of shape (R, {self.pm}, {self.pm})")
        for k in ("s", "a", "s2", "count"):
            setattr(self, k, sd[k].clone())
        if self.stats is not None:
            self.stats = {k: sd[k].clone() for k in ("G", "h", "yy")}
        self._fit = None
