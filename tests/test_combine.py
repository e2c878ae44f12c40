"""Gauss-Newton steps and the algebra of the seven strategies, by their defining equations."""
import numpy as np
import pytest
import scipy.linalg
import torch

from .helpers import PROBLEM, scenario_theta
from torch_rlmpc.functional import model_jacobian
from torch_rlmpc.learning.combine import (BUILTIN_STRATEGIES, STRATEGIES, get_strategy, nullspace_projector, smallest_singular_projector,
                                          _parallel_projector)
from torch_rlmpc.learning.steps import gauss_newton_step, model_residuals

P = PROBLEM.num_params     # 20
MODEL = PROBLEM.model_slice  # the (A, B, b) block of theta: entries 8..15
KW = dict(alpha=1.0, beta=1.0, lambda_q=1e-12, lambda_f=1e-12)


def random_problem(seed, B=6, M=10, runs=None):
    g = torch.Generator().manual_seed(seed)
    lead = () if runs is None else (runs,)
    J_Q = torch.randn(*lead, B, P, generator=g, dtype=torch.float64)
    delta = torch.randn(*lead, B, generator=g, dtype=torch.float64)
    J_f = torch.zeros(*lead, M, P, dtype=torch.float64)
    J_f[..., MODEL] = torch.randn(*lead, M, 8, generator=g, dtype=torch.float64)  # a model block, as in the MPC
    e = torch.randn(*lead, M, generator=g, dtype=torch.float64)
    return J_Q, delta, J_f, e


def test_pem_step_on_a_linear_model_is_least_squares():
    """beta = 1, lambda_f -> 0: one Gauss-Newton PEM step lands on the least-squares (A, B, b)."""
    g = torch.Generator().manual_seed(0)
    n = 40
    x = torch.randn(n, 2, generator=g, dtype=torch.float64)
    u = torch.rand(n, 1, generator=g, dtype=torch.float64) * 2 - 1
    x_next = x @ torch.tensor([[0.9, 0.35], [0, 1.1]]).double().T + 0.2 * u - 0.05 \
        + 0.01 * torch.randn(n, 2, generator=g, dtype=torch.float64)
    theta = scenario_theta("poor")
    f, J = model_jacobian(theta.expand(n, -1), x, u, PROBLEM)
    assert f.shape == (n, 2) and J.shape == (n, 2, P)
    e = model_residuals(x_next, f)
    step = gauss_newton_step(J.reshape(2 * n, -1), e, 1e-10)
    new = theta + step
    # closed-form least squares: x_next = [x, u, 1] W
    X = torch.cat([x, u, torch.ones(n, 1, dtype=torch.float64)], dim=1)
    W = torch.linalg.lstsq(X, x_next).solution            # (4, 2)
    A_ls, B_ls, b_ls = W[:2].T, W[2:3].T, W[3]
    sl = PROBLEM.param_slices
    assert torch.allclose(new[sl["A"]].view(2, 2), A_ls, atol=1e-8)
    assert torch.allclose(new[sl["B"]].view(2, 1), B_ls, atol=1e-8)
    assert torch.allclose(new[sl["b"]], b_ls, atol=1e-8)
    assert (sl["A"].start, sl["b"].stop) == (MODEL.start, MODEL.stop)
    # nothing else moved, because J_f is zero there (autograd, no mask)
    others = torch.ones(P, dtype=torch.bool)
    others[MODEL] = False
    assert float(J[..., others].abs().max()) == 0.0
    assert torch.allclose(new[others], theta[others])


def test_gauss_newton_step_solves_the_regularised_normal_equations():
    J_Q, delta, _, _ = random_problem(1)
    lam = 0.3
    d = gauss_newton_step(J_Q, delta, lam)
    assert torch.allclose((J_Q.T @ J_Q + lam * torch.eye(P, dtype=torch.float64)) @ d, J_Q.T @ delta)
    with pytest.raises(ValueError, match="lambda"):
        gauss_newton_step(J_Q, delta, -1.0)


def dq_df(J_Q, delta, J_f, e, kw=KW):
    return gauss_newton_step(J_Q, delta, kw["lambda_q"]), gauss_newton_step(J_f, e, kw["lambda_f"])


@pytest.mark.parametrize("seed", [2, 12, 22])
def test_parallel_and_orthogonal_parts_are_the_projections_of_df(seed):
    """Each part against an independent computation of its defining property: the parallel part is
    the multiple of dQ closest to df (least squares, numpy's lstsq), the orthogonal part is df
    projected on the orthogonal complement of dQ (an orthonormal basis of it from scipy's null_space)."""
    prob = random_problem(seed)
    dQ, df = dq_df(*prob)
    par = (STRATEGIES["parallel"](*prob, **KW) - dQ).numpy()
    orth = (STRATEGIES["orthogonal"](*prob, **KW) - dQ).numpy()
    q, f = dQ.numpy(), df.numpy()
    c = np.linalg.lstsq(q[:, None], f, rcond=None)[0]
    np.testing.assert_allclose(par, c * q, rtol=0, atol=1e-12 * np.abs(f).max())
    N = scipy.linalg.null_space(q[None, :])             # (p, p - 1), orthonormal, N^T dQ = 0
    np.testing.assert_allclose(orth, N @ (N.T @ f), rtol=0, atol=1e-12 * np.abs(f).max())
    assert np.linalg.norm(par) > 1e-3 and np.linalg.norm(orth) > 1e-3   # neither part is trivially 0


def test_projections_guard_zero_rl_step():
    J_Q, _, J_f, e = random_problem(3)
    zero = torch.zeros(J_Q.shape[0], dtype=torch.float64)
    df = gauss_newton_step(J_f, e, KW["lambda_f"])
    assert torch.allclose(STRATEGIES["parallel"](J_Q, zero, J_f, e, **KW), torch.zeros(P, dtype=torch.float64))
    assert torch.allclose(STRATEGIES["orthogonal"](J_Q, zero, J_f, e, **KW), df)
    assert torch.isfinite(_parallel_projector(torch.zeros(P, dtype=torch.float64))).all()


def test_nullspace_part_lies_in_null_of_JQ():
    prob = random_problem(4)
    J_Q = prob[0]
    dQ, df = dq_df(*prob)
    part = STRATEGIES["nullspace"](*prob, **KW) - dQ
    assert part.norm() > 1e-3
    assert (J_Q @ part).abs().max() < 1e-10 * part.norm()
    # it is the orthogonal projection of df on null(J_Q): the residual is in the row space
    resid = df - part
    assert (part @ resid).abs() < 1e-10
    Pn = nullspace_projector(J_Q)
    assert torch.allclose(Pn @ Pn, Pn) and torch.allclose(Pn, Pn.T)
    assert int(round(float(torch.trace(Pn)))) == P - J_Q.shape[0]


def test_svd_part_is_a_projection_and_equals_nullspace_when_only_zeros_kept():
    prob = random_problem(5)
    J_Q, B = prob[0], prob[0].shape[0]
    dQ, df = dq_df(*prob)
    for opts in ({"svd_k": 17}, {"svd_rtol": 0.05}):
        Pk = smallest_singular_projector(J_Q, **opts)
        assert torch.allclose(Pk @ Pk, Pk, atol=1e-12) and torch.allclose(Pk, Pk.T, atol=1e-12)
        part = STRATEGIES["svd"](*prob, **KW, **opts) - dQ
        assert torch.allclose(part, Pk @ df, atol=1e-10)
    zeros_only = STRATEGIES["svd"](*prob, **KW, svd_k=P - B)
    assert torch.allclose(zeros_only, STRATEGIES["nullspace"](*prob, **KW), atol=1e-10)
    # with more directions kept the projection is larger (nested subspaces)
    more = STRATEGIES["svd"](*prob, **KW, svd_k=P - B + 3) - dQ
    assert more.norm() >= (zeros_only - dQ).norm() - 1e-12


def test_hierarchical_satisfies_its_defining_equations():
    prob = random_problem(6)
    J_Q, delta, J_f, e = prob
    step = STRATEGIES["hierarchical"](*prob, **KW)
    Hpsi, grad_psi = 2 * J_Q.T @ J_Q, -2 * J_Q.T @ delta
    Hphi, grad_phi = 2 * J_f.T @ J_f, -2 * J_f.T @ e
    assert torch.allclose(Hpsi @ step, -grad_psi, atol=1e-8)
    U, s, Vh = torch.linalg.svd(J_Q, full_matrices=True)
    N = Vh[J_Q.shape[0]:].T
    assert (N.T @ (Hphi @ step + grad_phi)).abs().max() < 1e-8
    # the exact (pseudo-inverse) form with lambda_f = 0 satisfies them too, and the regularised
    # form approaches it as lambda_f -> 0
    exact = STRATEGIES["hierarchical"](*prob, alpha=1.0, beta=1.0, lambda_q=1e-12, lambda_f=0.0)
    assert torch.allclose(Hpsi @ exact, -grad_psi, atol=1e-8)
    assert (N.T @ (Hphi @ exact + grad_phi)).abs().max() < 1e-8
    gaps = [float((STRATEGIES["hierarchical"](*prob, alpha=1.0, beta=1.0, lambda_q=1e-12, lambda_f=lf) - exact).norm())
            for lf in (1e-2, 1e-4, 1e-6)]
    assert gaps[0] > gaps[1] > gaps[2] and gaps[2] < 1e-3


@pytest.mark.parametrize("name", list(STRATEGIES))       # every registered strategy, a user's own included
def test_strategies_accept_leading_run_dimensions(name):
    prob = random_problem(7, runs=3)
    fn = STRATEGIES[name]
    batched = fn(*prob, alpha=0.3, beta=0.7, lambda_q=0.1, lambda_f=0.01)
    assert batched.shape == (3, P) and bool(torch.isfinite(batched).all())
    for r in range(3):
        single = fn(*(t[r] for t in prob), alpha=0.3, beta=0.7, lambda_q=0.1, lambda_f=0.01)
        assert torch.allclose(batched[r], single, atol=1e-10), name


@pytest.mark.parametrize("name", list(STRATEGIES))
def test_every_strategy_steps_along_dq_when_beta_is_0_and_its_options_are_checked(name):
    """beta = 0 leaves the RL step alone, whatever the strategy; an option no strategy declares is refused."""
    prob = random_problem(10)
    kw = dict(alpha=0.3, beta=0.0, lambda_q=0.1, lambda_f=0.01)
    dQ, _ = dq_df(*prob, kw=kw)
    assert torch.allclose(STRATEGIES[name](*prob, **kw), 0.3 * dQ, atol=1e-12)
    with pytest.raises(ValueError, match="unknown strategy option 'svd_kk'.*options"):
        STRATEGIES[name](*prob, **kw, svd_kk=3)


def test_rl_is_alpha_dq_and_sum_is_alpha_dq_plus_beta_df():
    prob = random_problem(8)
    kw = dict(alpha=0.2, beta=0.5, lambda_q=0.1, lambda_f=0.01)
    dQ, df = dq_df(*prob, kw=kw)
    assert torch.allclose(STRATEGIES["rl"](*prob, **kw), 0.2 * dQ)
    assert torch.allclose(STRATEGIES["sum"](*prob, **kw), 0.2 * dQ + 0.5 * df)


def test_registry_names_and_errors():
    assert BUILTIN_STRATEGIES == ("rl", "sum", "hierarchical", "parallel", "orthogonal", "nullspace", "svd")
    assert list(STRATEGIES)[:7] == list(BUILTIN_STRATEGIES)     # the built-in ones first, then a user's own
    with pytest.raises(ValueError, match="valid strategies"):
        get_strategy("newton")
    prob = random_problem(9)
    for bad in (dict(alpha=-1.0), dict(lambda_q=-0.1), dict(beta=float("nan"))):
        kw = dict(KW, **bad)
        with pytest.raises(ValueError):
            STRATEGIES["sum"](*prob, **kw)
    with pytest.raises(ValueError, match="svd_k"):
        STRATEGIES["svd"](*prob, **KW, svd_k=99)


def test_builtin_strategies_take_the_callers_gauss_newton_steps():
    """Given (dQ, df) of their own arguments (the trainer's, made once per update), the built-in
    strategies return the same bits as when they make them; a strategy that does not take them
    is called without."""
    g = torch.Generator().manual_seed(3)
    J_Q, delta = torch.randn(3, 10, 9, generator=g, dtype=torch.float64), torch.randn(3, 10, generator=g, dtype=torch.float64)
    J_f, e = torch.randn(3, 20, 9, generator=g, dtype=torch.float64), torch.randn(3, 20, generator=g, dtype=torch.float64)
    kw = dict(alpha=0.7, beta=0.3, lambda_q=0.1, lambda_f=0.01)
    steps = (gauss_newton_step(J_Q, delta, kw["lambda_q"]), gauss_newton_step(J_f, e, kw["lambda_f"]))
    for name in BUILTIN_STRATEGIES:
        st = STRATEGIES[name]
        assert st.takes_steps
        own, given = st(J_Q, delta, J_f, e, **kw), st(J_Q, delta, J_f, e, gn_steps=steps, **kw)
        assert own.numpy().tobytes() == given.numpy().tobytes(), name
    from torch_rlmpc.learning.combine import Strategy
    plain = Strategy("plain", lambda J_Q, delta, J_f, e, *, alpha, beta, lambda_q, lambda_f: alpha * delta[..., :1])
    assert torch.equal(plain(J_Q, delta, J_f, e, gn_steps=steps, **kw), 0.7 * delta[..., :1])
