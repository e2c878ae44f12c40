"""The terminal cost's helpers, shared by the linear and the nonlinear MPC modules: the DARE's S and the PSD projection.

(Moved out of :mod:`torch_rlmpc.mpc`, which re-exports them, so that :mod:`torch_rlmpc.nonlinear`
uses them without importing the linear module.)
"""
from __future__ import annotations

import numpy as np
import scipy.linalg
import torch
from torch import Tensor


DARE_RESIDUAL_TOL = 1e-8
"""Largest relative residual of the Riccati equation that :func:`dare_terminal_cost` accepts."""


def dare_terminal_cost(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """S, the stabilising solution of the discrete-time algebraic Riccati equation for (A, B, Q, R).

    The solver's answer is checked, not trusted: it must be finite, symmetric positive semi-definite,
    satisfy the equation to a relative residual of :data:`DARE_RESIDUAL_TOL`, and stabilise the
    closed loop ``A - B K`` (spectral radius below 1, ``K = (R + B'SB)^-1 B'SA``). Where (A, B) is not
    stabilisable no such S exists, and whether a LAPACK build returns a number anyway depends on its
    rounding: the check makes the refusal the same on every machine.

    Args:
        A: ``(nx, nx)``; B: ``(nx, nu)``; Q: ``(nx, nx)``; R: ``(nu, nu)``.
    Returns:
        ``(nx, nx)`` symmetric positive semi-definite S. Raises ValueError when the DARE has no
        stabilising solution (then pass ``S=`` explicitly).
    """
    hint = "pass S= explicitly"
    try:
        S = scipy.linalg.solve_discrete_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ValueError(f"the DARE for the initial (A, B) has no stabilising solution ({exc}); {hint}") from None
    S = 0.5 * (S + S.T)
    if not np.isfinite(S).all():
        raise ValueError(f"the DARE for the initial (A, B) has no stabilising solution (non-finite S); {hint}")
    G = R + B.T @ S @ B
    K = np.linalg.solve(G, B.T @ S @ A)
    rho = float(np.abs(np.linalg.eigvals(A - B @ K)).max()) if A.size else 0.0
    residual = A.T @ S @ A - S - (A.T @ S @ B) @ K + Q
    scale = max(1.0, float(np.abs(S).max()), float(np.abs(Q).max()))
    rel = float(np.abs(residual).max()) / scale
    min_eig = float(np.linalg.eigvalsh(S).min()) if S.size else 0.0
    if not (rho < 1.0 and rel <= DARE_RESIDUAL_TOL and min_eig >= -DARE_RESIDUAL_TOL * scale):
        raise ValueError(f"the DARE for the initial (A, B) has no stabilising solution ((A, B) is not stabilisable: "
                         f"closed-loop spectral radius {rho:.4g}, Riccati residual {rel:.2g}, smallest eigenvalue "
                         f"of S {min_eig:.3g}); {hint}")
    return S


def project_psd(S: Tensor, min_eig: float = 0.0) -> Tensor:
    """Nearest symmetric matrix with eigenvalues >= ``min_eig`` (Frobenius norm): ``(..., nx, nx)``."""
    sym = 0.5 * (S + S.transpose(-1, -2))
    evals, evecs = torch.linalg.eigh(sym)
    evals = evals.clamp(min=min_eig)
    return (evecs * evals.unsqueeze(-2)) @ evecs.transpose(-1, -2)
