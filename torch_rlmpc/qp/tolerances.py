"""Every numerical tolerance of the solve, once: the torch path and the small (numpy) path import them.

A status must not depend on which path solved a QP, so neither path restates a number of another.
"""

RANK_TOL = 1e-12
"""Inverse condition number (estimated, :func:`torch_rlmpc.qp.reduced.well_conditioned`) of the Hessian
or of the Schur complement of the equality rows below which a reduced KKT system counts as singular:
its active set is degenerate, or the QP too ill-conditioned for its derivative to mean anything."""

RESOLVE_TOL = 10.0 * 2.0 ** -52 / RANK_TOL
"""Largest scaled KKT residual of a re-solve (in :func:`torch_rlmpc.qp.kkt.polish`) on a system that
passed the conditioning gates: an exact solve with condition number kappa <= 1 / RANK_TOL rounds to
about kappa eps (eps = 2^-52, float64); a larger residual means the system is not the certified one."""

LOOSE_RANK_TOL = 1e-9
"""The dependency tolerance of the crossover for a point whose own active set gives no passing exact
solution: rows that are numerically dependent at this level (an interior point's active set on a
plan that rides a bound for many steps) make the exact solve meaningless."""

S_PSD_TOL = 1e-10
"""S counts as positive semidefinite when ``S_sym + S_PSD_TOL max(1, |S|_max) I`` has a Cholesky factor."""

BOUND_TOL = 1e-9
"""A constant state row sits on its bound when ``|h| <= BOUND_TOL`` (the canonical duals, the half mode)."""

SCHUR_REG = 1e-10
"""Relative ridge added to a singular Schur complement (dependent equality rows): its solve gives huge
multipliers that send the offending rows to penalty mode at the next update, never a passing point."""

FAST_ACCEPT = 0.5
"""An exact active-set solution whose largest absolute KKT violation is at most ``FAST_ACCEPT *
accept_tol`` passes the scaled check without computing it (that violation bounds every term of it)."""


def fast_accepts(bound, accept_tol: float):
    """The test of :data:`FAST_ACCEPT`: ``bound <= FAST_ACCEPT * accept_tol``, ``(n,)`` bool for a largest
    violation ``bound (n,)`` (a tensor: :func:`torch_rlmpc.qp.kkt.certify`'s fast path; a numpy array:
    the small path's host entries, which decline what it does not accept)."""
    return bound <= FAST_ACCEPT * accept_tol

DAQP_INF = 1e30
"""DAQP's infinity (a bound it treats as absent)."""
