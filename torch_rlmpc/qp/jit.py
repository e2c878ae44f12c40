"""numba's ``njit`` where numba is installed (an optional dependency), else the plain functions.

:data:`AVAILABLE` says which: the compiled kernels of the small path's build
(:mod:`torch_rlmpc.qp.small_qp`) and of the active-set loop (:mod:`torch_rlmpc.solvers.pdas_compiled`)
are the same code either way; without numba the backends decline the host path, so the kernels are
not called there.
"""
from __future__ import annotations

try:                                    # an optional dependency: the torch loop is used without it
    from numba import njit
    AVAILABLE = True
except ImportError:                     # pragma: no cover - exercised where numba is not installed
    AVAILABLE = False

    def njit(*args, **kwargs):
        """No compilation: the plain Python functions (the same code, slow)."""
        if args and callable(args[0]):
            return args[0]
        return lambda f: f
