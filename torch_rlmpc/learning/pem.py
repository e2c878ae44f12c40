"""The data of the prediction error method (PEM): a window over all past transitions with
exponential forgetting, kept as the sufficient statistics of the linear model's regression.

The MPC's model is linear in its parameters: ``f(s, a) = A s + B a + b = W z`` with
``W = [A, B, b] (nx, d)`` and the regressor ``z = (s, a, 1) (d,)``, ``d = nx + nu + 1``. The PEM loss
over the window, with weight ``w_k = lam^(n - k)`` on transition k of n (``lam = 1 - 1 / memory``),

    phi(W) = sum_k w_k ||s'_k - W z_k||^2 = sum_i (W_i G W_i^T - 2 W_i g_i) + const,

depends on the data only through ``G = sum_k w_k z_k z_k^T (d, d)`` and ``Y = sum_k w_k z_k s'_k^T
(d, nx)`` (``g_i`` its column i): two small matrices per run, updated in O(d^2) per step however long
the memory. This is recursive least squares in its information form; a Gauss-Newton step on phi
is the step towards the weighted least-squares fit.

The strategies take a Jacobian ``J_f (M, p)`` and residuals ``e (M,)``. :meth:`PEMWindow.compressed`
gives a square-root form with exactly the same normal equations: with ``G = C C^T``
(``C = U diag(sqrt(l))`` from the eigendecomposition), for each output i the rows
``J_i = C^T`` (placed in the columns of W_i's entries of theta) and ``e_i = C^+ g_i - C^T W_i^T``,
so that ``J^T J = blockdiag(G)`` and ``J^T e = g_i - G W_i^T`` (= ``sum_k w_k z_k (s'_k - W z_k)_i``,
since g_i lies in range(G)). M = nx d rows, whatever the memory. ``||e||^2`` is the excess
``phi(W) - phi*`` over the least-squares fit, whose own loss ``phi* = sum_k w_k ||s'_k||^2 - sum_i g_i' G^+ g_i``
(:meth:`PEMWindow.fit_loss`) needs one more statistic, the forgotten output energy ``Syy (R,)``.
"""
from __future__ import annotations

import math
from typing import Dict, Tuple

import numpy as np
import torch
from torch import Tensor

from torch_rlmpc.problem import LinearMPCProblem
from torch_rlmpc.qp.xp import namespace_of
from torch_rlmpc.validation import check_entry_dict, check_entry_tensor


def model_index(problem: LinearMPCProblem) -> Tensor:
    """``(nx, d)`` the index in theta of ``W[i, j]``, ``W = [A, B, b]``."""
    nx, nu, sl = problem.nx, problem.nu, problem.param_slices
    rows = []
    for i in range(nx):
        rows.append([sl["A"].start + i * nx + j for j in range(nx)] + [sl["B"].start + i * nu + j for j in range(nu)]
                    + [sl["b"].start + i])
    return torch.tensor(rows, dtype=torch.long)


def regressors(s, a):
    """``z = (s, a, 1)``: ``(..., nx), (..., nu) -> (..., d)`` (tensors, or numpy arrays alike)."""
    xp = namespace_of(s)
    return xp.cat([s, a, xp.full((*s.shape[:-1], 1), 1.0, s)], -1)


_total = np.add.reduce
_QUIET = np.errstate(over="ignore", invalid="ignore")


def psd_root(G: Tensor, rtol: float) -> Tuple[Tensor, Tensor, Tensor]:
    """``U (R, d, d)``, ``sqrt(l) (R, d)`` and its pseudo-inverse ``(R, d)`` of a symmetric PSD
    ``G (R, d, d) = U diag(l) U^T`` (eigenvalues at most ``rtol`` times the largest dropped: 0 in both)."""
    lam, U = torch.linalg.eigh(G)
    keep = lam > rtol * lam.amax(-1, keepdim=True).clamp(min=0.0)
    root = torch.where(keep, lam.clamp(min=0.0).sqrt(), torch.zeros_like(lam))
    inv_root = torch.where(keep, 1.0 / torch.where(keep, root, torch.ones_like(root)), torch.zeros_like(root))
    return U, root, inv_root


class PEMWindow:
    """The exponentially forgotten regression statistics of R runs.

    Args:
        runs: R; problem: the MPC problem (sizes and the layout of theta);
        memory: the effective number of transitions remembered, ``>= 1`` (the forgetting factor is
            ``1 - 1 / memory``; ``inf``: no forgetting).
    """

    def __init__(self, runs: int, problem: LinearMPCProblem, memory: float, dtype=torch.float64):
        if not (memory >= 1):
            raise ValueError(f"memory must be >= 1 transition (inf: no forgetting), got {memory!r}")
        self.problem = problem
        self.forgetting = 1.0 - 1.0 / float(memory) if math.isfinite(memory) else 1.0
        d = problem.nx + problem.nu + 1
        self.G = torch.zeros(runs, d, d, dtype=dtype)
        self.Y = torch.zeros(runs, d, problem.nx, dtype=dtype)
        self.Syy = torch.zeros(runs, dtype=dtype)
        self._fit = None           # fit_loss of the current statistics, kept by compressed (one eigh)
        self.index = model_index(problem)

    def add(self, s: Tensor, a: Tensor, s2: Tensor, live: Tensor) -> None:
        """Take one transition per run: ``s (R, nx)``, ``a (R, nu)``, ``s2 (R, nx)``; runs with
        ``live (R,)`` False keep their statistics (CPU tensors).

        The update is elementwise, made on the tensors' numpy views: the same floats, without torch's
        per-operation cost, which dominates at a step's sizes (at R = 1: 25 us a call, 40 in torch)."""
        s, a, s2 = s.numpy(), a.numpy(), s2.numpy()
        z = regressors(s, a)
        lam = self.forgetting
        with _QUIET:                    # (a lost run's NaN or overflow is tested below, as torch does)
            G = lam * self.G.numpy() + z[:, :, None] * z[:, None, :]
            Y = lam * self.Y.numpy() + z[:, :, None] * s2[:, None, :]
            # (torch's own sum over the coordinates: from 5 of them on, numpy's order of summation differs)
            Syy = lam * self.Syy.numpy() + torch.from_numpy(s2 * s2).sum(-1).numpy()
            # every run live and every statistic finite (a finite total says so; NaN, inf or an
            # overflowing total take the run-by-run test): all of them are taken
            every = bool(live.all()) and math.isfinite(_total(G, None) + _total(Y, None) + _total(Syy))
        G, Y, Syy = torch.from_numpy(G), torch.from_numpy(Y), torch.from_numpy(Syy)
        self._fit = None
        if every:
            self.G, self.Y, self.Syy = G, Y, Syy
            return
        ok = (live & torch.isfinite(G).flatten(1).all(-1) & torch.isfinite(Y).flatten(1).all(-1)
              & torch.isfinite(Syy))
        self.G = torch.where(ok[:, None, None], G, self.G)
        self.Y = torch.where(ok[:, None, None], Y, self.Y)
        self.Syy = torch.where(ok, Syy, self.Syy)

    def _root(self, rtol: float):
        """``U (R, d, d)``, ``sqrt(l) (R, d)`` and its pseudo-inverse ``(R, d)`` of ``G = U diag(l) U^T``,
        and ``C^+ Y (R, d, nx)`` (eigenvalues below ``rtol`` times the largest dropped: no data in that direction)."""
        U, root, inv_root = psd_root(self.G, rtol)
        return U, root, inv_root, inv_root.unsqueeze(-1) * (U.transpose(-1, -2) @ self.Y)       # C^+ Y

    def fit_loss(self, rtol: float = 1e-12) -> Tensor:
        """``(R,)`` the window's PEM loss at its least-squares fit, ``phi* = Syy - ||C^+ Y||_F^2`` (>= 0)."""
        if self._fit is None or self._fit[0] != rtol:
            self._fit = (rtol, self._fit_of(self._root(rtol)[3]))
        return self._fit[1]

    def _fit_of(self, data: Tensor) -> Tensor:
        return (self.Syy - data.pow(2).flatten(1).sum(-1)).clamp(min=0.0)

    def _excess(self, theta: Tensor, U: Tensor, root: Tensor, data: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        """``C^T = diag(sqrt l) U^T (R, d, d)``, ``W (R, nx, d)`` of ``theta (R, p)`` and the square-root
        residual ``e = C^+ Y - C^T W^T (R, d, nx)`` (``||e||^2``: the excess loss of W), from :meth:`_root`."""
        R = theta.shape[0]
        nx, d = self.index.shape
        Ct = root.unsqueeze(-1) * U.transpose(-1, -2)
        W = theta[:, self.index.reshape(-1)].reshape(R, nx, d)
        return Ct, W, data - Ct @ W.transpose(-1, -2)

    def compressed(self, theta: Tensor, rtol: float = 1e-12) -> Tuple[Tensor, Tensor]:
        """The square-root PEM problem at ``theta (R, p)``: ``(J_f (R, nx d, p), e (R, nx d))`` with
        ``J_f^T J_f`` and ``J_f^T e`` those of the whole forgotten window (see the module doc).
        Eigenvalues of G below ``rtol`` times the largest are dropped (no data in that direction)."""
        R, p = theta.shape
        nx, d = self.index.shape
        U, root, _, data = self._root(rtol)
        self._fit = (rtol, self._fit_of(data))                                # fit_loss needs no second eigh
        Ct, _, e = self._excess(theta, U, root, data)
        e = e.transpose(-1, -2).reshape(R, nx * d)
        J = torch.zeros(R, nx, d, p, dtype=theta.dtype)
        for i in range(nx):
            J[:, i][..., self.index[i]] = Ct
        return J.reshape(R, nx * d, p), e

    def least_squares(self, theta: Tensor, rtol: float = 1e-12) -> Tensor:
        """``(R, p)``: ``theta (R, p)`` with its model's entries moved to the window's least-squares fit,
        the full Gauss-Newton step on phi (``W^T + G^+ (Y - G W^T)``); entries along directions without
        data (eigenvalues of G below ``rtol`` times the largest) keep theta's values. What any
        identification could reach with these data."""
        R = theta.shape[0]
        nx, d = self.index.shape
        U, root, inv_root, data = self._root(rtol)
        _, W, e = self._excess(theta, U, root, data)
        W_fit = W + (U @ (inv_root.unsqueeze(-1) * e)).transpose(-1, -2)                  # (C^T)^+ e = U diag(1/sqrt l) e
        out = theta.clone()
        out[:, self.index.reshape(-1)] = W_fit.reshape(R, nx * d)
        return out

    def information(self) -> Tensor:
        """``(R,)`` the smallest eigenvalue of ``G (R, d, d)``: how well the window's data determine the
        model's worst-determined direction (0: some direction has no data)."""
        return torch.linalg.eigvalsh(self.G)[:, 0].clamp(min=0.0)

    def state_dict(self) -> Dict[str, Tensor]:
        return {"G": self.G.clone(), "Y": self.Y.clone(), "Syy": self.Syy.clone()}

    @staticmethod
    def check_state(sd, runs: int, nx: int, nu: int) -> None:
        """Validate a :meth:`state_dict` of R runs' windows: finite float64 ``G (R, d, d)`` and
        ``Y (R, d, nx)``, ``d = nx + nu + 1``, and ``Syy (R,)``. Raises ValueError naming the entry
        (``pem.G``, ``pem.Y``, ``pem.Syy``)."""
        pem = check_entry_dict("pem", sd)
        d = nx + nu + 1
        check_entry_tensor("pem.G", pem.get("G"), (runs, d, d), torch.float64, finite=True)
        check_entry_tensor("pem.Y", pem.get("Y"), (runs, d, nx), torch.float64, finite=True)
        check_entry_tensor("pem.Syy", pem.get("Syy"), (runs,), torch.float64, finite=True)

    def load_state_dict(self, sd: Dict[str, object]) -> None:
        """Restore a :meth:`state_dict` of a window of the same sizes (checked first: :meth:`check_state`)."""
        self.check_state(sd, self.G.shape[0], self.problem.nx, self.problem.nu)
        for k in ("G", "Y", "Syy"):
            setattr(self, k, sd[k].clone())
        self._fit = None
