"""General problem sizes: ParametricMPC on random LinearMPCProblems against an independent cvxpy oracle.

The oracle (``tests/oracle_cvxpy.py``) writes the MPC in its natural unconsensed form in cvxpy,
solves it with Clarabel at tight tolerances and polishes the result by an exact active-set KKT
solve (values exact to ~1e-13 relative). It does not use torch_rlmpc.

Checked for every size in :data:`CASES` (random stable-ish A, random B, PSD Q, PD R, a non-symmetric
S, finite / one-sided / infinite state bounds, states inside and outside the bounds, inputs that
saturate) and every backend:

- values, first actions, predicted states and inputs of V(s) and Q(s, a) against the oracle;
- per-sample parameters (``theta`` of shape ``(B, p)`` and ``(p,)``) against the oracle;
- ``mpc.jacobian`` (both methods) against central finite differences of the oracle's values, and
  (all p entries) of the library's own values;
- the problem's parameter layout, the shapes of every result field, the zero slacks of unbounded
  coordinates, and the ValueError for a state of the wrong width.

``python -m tests.test_general_problems`` prints the table of the largest errors per size and backend.
Test ids carry the size (``1x1x3``, ``3x1x8``, ``4x2x20``, ``6x3x30``): deselect the largest with
``-k "not 6x3x30"``.
"""
from __future__ import annotations

import functools
import time
from dataclasses import dataclass
from typing import Dict, List

import numpy as np
import pytest
import scipy.linalg
import torch

from torch_rlmpc import BACKENDS as REGISTERED_BACKENDS
from .oracle_cvxpy import MPCSpec, OracleSolution, solve_oracle

BACKENDS = tuple(REGISTERED_BACKENDS)  # every registered backend, a user's own included (tests/extension_example.py)
INTERIOR_POINT = ("ipm", "qpth")     # interior points: a few samples may end INACCURATE, looser tolerances
EXACT_BACKENDS = tuple(b for b in BACKENDS if b not in INTERIOR_POINT)
"""Active-set backends (every registered one but the interior points): exact solutions, clean finite differences."""
JAC_METHODS = ("lagrangian", "autograd")

# Tolerances (relative to 1 + |reference|): the oracle is exact to ~1e-13 and its central differences
# to ~1e-8, so these measure the backends. The active-set backends are exact (measured ~1e-13); the
# interior points get the oracle's nominal accuracy (they are accepted at a KKT residual of 1e-6).
TOL_VALUE = {b: 1e-6 if b in INTERIOR_POINT else 1e-9 for b in BACKENDS}
TOL_PRIMAL = {b: 1e-5 if b in INTERIOR_POINT else 1e-7 for b in BACKENDS}   # actions, states, inputs, slacks
TOL_JAC = {b: 1e-4 if b in INTERIOR_POINT else 1e-6 for b in BACKENDS}      # J vs central differences
FD_EPS_ORACLE = 1e-5
FD_EPS_LIB = 1e-6


# ----------------------------------------------------------------------------------------------------
# random problems
# ----------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CaseDef:
    nx: int
    nu: int
    N: int
    seed: int
    bounds: str             # one letter per state coordinate: b (both finite), l (lower only), u (upper only), n (none)
    n_states: int           # samples of V(s) and Q(s, a)
    n_qpth: int             # samples solved by the qpth backend (slow at long horizons)
    n_fd: int               # samples whose J is checked against finite differences of the oracle
    fd_full: bool           # oracle finite differences in every entry of theta (else a subset covering each block)
    slack_ridge: float = 1e-6
    gamma: float = 0.95


CASES: Dict[str, CaseDef] = {
    "1x1x3": CaseDef(1, 1, 3, seed=101, bounds="b", n_states=12, n_qpth=12, n_fd=4, fd_full=True),
    "3x1x8": CaseDef(3, 1, 8, seed=202, bounds="bln", n_states=9, n_qpth=9, n_fd=3, fd_full=True,
                     slack_ridge=1e-3, gamma=1.0),
    "4x2x20": CaseDef(4, 2, 20, seed=303, bounds="bunb", n_states=8, n_qpth=4, n_fd=2, fd_full=True),
    "6x3x30": CaseDef(6, 3, 30, seed=404, bounds="blbunb", n_states=6, n_qpth=2, n_fd=2, fd_full=False,
                      gamma=0.9),
}
SIZES = list(CASES)


@dataclass
class Case:
    name: str
    d: CaseDef
    spec: MPCSpec
    params: Dict[str, np.ndarray]
    states: np.ndarray       # (n, nx)
    actions: np.ndarray      # (n, nu)


def _random_A(rng, nx):
    A = rng.normal(size=(nx, nx))
    rho = max(abs(np.linalg.eigvals(A)))
    return A * rng.uniform(0.9, 1.1) / rho


def random_params(rng, spec: MPCSpec, A=None, B=None) -> Dict[str, np.ndarray]:
    """Random parameters: S = DARE(A, B, Q + eps I, R) plus a random skew part (only S_sym matters)."""
    nx, nu = spec.nx, spec.nu
    A = _random_A(rng, nx) if A is None else A
    B = rng.normal(size=(nx, nu)) if B is None else B
    P = scipy.linalg.solve_discrete_are(A, B, spec.state_cost + 1e-2 * np.eye(nx), spec.input_cost)
    K = rng.normal(size=(nx, nx))
    S = 0.5 * (P + P.T) + 0.3 * (K - K.T) * (nx > 1)
    return dict(V0=rng.normal(size=1), f=0.2 * rng.normal(size=nx + nu), S=S, A=A, B=B,
                b=0.05 * rng.normal(size=nx), x_lb=0.05 * rng.normal(size=nx), x_ub=0.05 * rng.normal(size=nx))


@functools.lru_cache(maxsize=None)
def make_case(name: str) -> Case:
    d = CASES[name]
    nx, nu, N = d.nx, d.nu, d.N
    rng = np.random.default_rng(d.seed)
    M = rng.normal(size=(nx, max(nx - 1, 1)))          # rank-deficient PSD Q for nx > 1
    Q = M @ M.T / nx
    M = rng.normal(size=(nu, nu))
    R = M @ M.T / nu + 0.2 * np.eye(nu)
    width = rng.uniform(0.6, 1.6, nx)
    centre = rng.uniform(-0.2, 0.2, nx)
    xl, xu = centre - width / 2, centre + width / 2
    for k, c in enumerate(d.bounds):
        if c in "un":
            xl[k] = -np.inf
        if c in "ln":
            xu[k] = np.inf
    ul = -rng.uniform(0.3, 1.0, nu)
    uu = rng.uniform(0.3, 1.0, nu)
    w = rng.uniform(5.0, 60.0, nx)
    spec = MPCSpec(nx, nu, N, d.gamma, Q, R, xl, xu, w, ul, uu, slack_ridge=d.slack_ridge)
    params = random_params(rng, spec)
    # states: a third inside the bounds, a third outside some bound (active slacks), a third large (saturation)
    lo = np.where(np.isfinite(xl), xl, centre - width / 2)
    hi = np.where(np.isfinite(xu), xu, centre + width / 2)
    states = np.zeros((d.n_states, nx))
    for k in range(d.n_states):
        kind = k % 3
        if kind == 0:
            states[k] = lo + (hi - lo) * rng.uniform(0.15, 0.85, nx)
        elif kind == 1:
            states[k] = lo + (hi - lo) * rng.uniform(0.1, 0.9, nx)
            j = rng.integers(nx)
            over = (hi[j] - lo[j]) * rng.uniform(0.2, 0.8)
            states[k, j] = hi[j] + over if rng.random() < 0.5 else lo[j] - over
        else:
            states[k] = centre + 3.0 * width * rng.uniform(-1, 1, nx)
    actions = ul + (uu - ul) * rng.uniform(0, 1, (d.n_states, nu))
    actions[1, 0] = uu[0]            # an action exactly on its bound
    actions[2, -1] = ul[-1]
    return Case(name, d, spec, params, states, actions)


# ----------------------------------------------------------------------------------------------------
# the library under test (imported lazily, so that the oracle part of this file works without it)
# ----------------------------------------------------------------------------------------------------
def lib():
    import torch_rlmpc
    return torch_rlmpc


def t64(x):
    return torch.as_tensor(np.asarray(x, dtype=np.float64), dtype=torch.float64)


@functools.lru_cache(maxsize=None)
def make_problem(name: str):
    return lib().LinearMPCProblem(**make_case(name).spec.kwargs())


@functools.lru_cache(maxsize=None)
def make_mpc(name: str, backend: str):
    c = make_case(name)
    kw = {k: t64(v) for k, v in c.params.items()}
    return lib().ParametricMPC(make_problem(name), backend=backend, **kw)


def theta_np(c: Case) -> np.ndarray:
    return c.spec.flatten(c.params)


@functools.lru_cache(maxsize=None)
def oracle(name: str, q: bool) -> List[OracleSolution]:
    c = make_case(name)
    return [solve_oracle(c.spec, c.params, c.states[k], c.actions[k] if q else None)
            for k in range(c.d.n_states)]


def n_samples(name: str, backend: str) -> int:
    d = CASES[name]
    return d.n_qpth if backend == "qpth" else d.n_states


# ----------------------------------------------------------------------------------------------------
# error measurements (shared by the tests and the __main__ table)
# ----------------------------------------------------------------------------------------------------
def rel(a, b, scale=None):
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    s = 1.0 + (np.abs(b).max() if scale is None else scale)
    return float(np.abs(a - b).max() / s) if a.size else 0.0


def solve_errors(name: str, backend: str, q: bool, only_ok: bool = True) -> Dict[str, object]:
    """Library vs oracle for the first ``n_samples`` states: max errors over the OK samples (all
    samples with ``only_ok=False``)."""
    c = make_case(name)
    n = n_samples(name, backend)
    mpc = make_mpc(name, backend)
    s = t64(c.states[:n])
    a = t64(c.actions[:n]) if q else None
    with torch.no_grad():
        res = mpc(s, a) if q else mpc(s)
    ok = res.ok.numpy()
    ref = oracle(name, q)[:n]
    out = dict(ok=ok, res=res, value=0.0, action=0.0, states=0.0, inputs=0.0, slacks=0.0, worst={})
    for k in range(n):
        if only_ok and not ok[k]:
            continue
        o = ref[k]
        errs = dict(value=abs(float(res.value[k]) - o.value) / (1 + abs(o.value)),
                    action=rel(res.action[k].numpy(), o.u[0], np.abs(o.u).max()),
                    states=rel(res.states[k].numpy(), o.x),
                    inputs=rel(res.inputs[k].numpy(), o.u),
                    slacks=rel(res.slacks[k].numpy(), o.sigma))
        for key, e in errs.items():
            if e > out[key]:
                out[key] = e
                out["worst"][key] = k
    return out


def fd_entries(c: Case) -> List[int]:
    """theta entries checked against oracle finite differences (all, or a subset covering each block)."""
    nx, nu = c.spec.nx, c.spec.nu
    shapes = c.spec.param_shapes()
    starts, pos = {}, 0
    for k, sh in shapes.items():
        starts[k] = pos
        pos += int(np.prod(sh))
    if c.d.fd_full:
        return list(range(pos))
    idx = [starts["V0"], starts["f"], starts["f"] + nx + nu - 1]
    idx += [starts["S"] + 0, starts["S"] + 1, starts["S"] + (nx - 1) * nx]
    idx += [starts["A"] + 0, starts["A"] + 1 * nx + 2, starts["A"] + nx * nx - 1]
    idx += [starts["B"] + 0, starts["B"] + nx * nu - 1]
    idx += [starts["b"] + 0, starts["b"] + nx - 1]
    idx += [starts["x_lb"] + j for j in range(nx)] + [starts["x_ub"] + j for j in range(nx)]
    return idx


def structurally_zero(c: Case) -> np.ndarray:
    """(p,) bool: entries of theta the value cannot depend on (x_lb / x_ub of an infinite bound)."""
    th = theta_np(c)
    z = np.zeros(th.shape[0], dtype=bool)
    p = c.spec.unflatten(np.arange(th.shape[0], dtype=np.float64))
    z[p["x_lb"].astype(int)] = ~np.isfinite(c.spec.x_lower)
    z[p["x_ub"].astype(int)] = ~np.isfinite(c.spec.x_upper)
    return z


@functools.lru_cache(maxsize=None)
def oracle_fd(name: str, q: bool):
    """Central differences of the oracle's value: (n_fd, len(entries)) and the entries."""
    c = make_case(name)
    th0 = theta_np(c)
    entries = fd_entries(c)
    zero = structurally_zero(c)
    J = np.zeros((c.d.n_fd, len(entries)))
    base = oracle(name, q)
    for k in range(c.d.n_fd):
        a = c.actions[k] if q else None
        for col, j in enumerate(entries):
            if zero[j]:
                continue
            vals = []
            for sgn in (1.0, -1.0):
                th = th0.copy()
                th[j] += sgn * FD_EPS_ORACLE
                # exact: the base problem's active set, accepted only if the KKT check passes
                vals.append(solve_oracle(c.spec, c.spec.unflatten(th), c.states[k], a,
                                         warm_active=base[k].active).value)
            J[k, col] = (vals[0] - vals[1]) / (2 * FD_EPS_ORACLE)
    return J, entries


def jac_errors(name: str, backend: str, method: str, q: bool, only_ok: bool = True) -> Dict[str, object]:
    """J of the library against oracle finite differences on the first n_fd samples (OK ones only,
    unless ``only_ok=False``)."""
    c = make_case(name)
    Jfd, entries = oracle_fd(name, q)
    n = c.d.n_fd
    mpc = make_mpc(name, backend)
    s = t64(c.states[:n])
    a = t64(c.actions[:n]) if q else None
    values, J, res = mpc.jacobian(s, a, method=method)
    ok = res.ok.numpy()
    J = J.numpy()
    err, zero_err = 0.0, 0.0
    zero = structurally_zero(c)
    for k in range(n):
        if only_ok and not ok[k]:
            continue
        err = max(err, rel(J[k, entries], Jfd[k]))
        zero_err = max(zero_err, float(np.abs(J[k, zero]).max()) if zero.any() else 0.0)
    return dict(ok=ok, J=J, err=err, zero_err=zero_err, finite=bool(np.isfinite(J).all()), values=values)


# ----------------------------------------------------------------------------------------------------
# the oracle itself (no library needed)
# ----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", SIZES)
def test_oracle_cases_exercise_bounds(name):
    """The random cases really have active slacks, saturated inputs and unconstrained samples; the
    oracle's polish was accepted everywhere (its values are exact)."""
    c = make_case(name)
    sols = oracle(name, False) + oracle(name, True)
    assert all(o.polished for o in sols)
    assert all(abs(o.value - o.clarabel_value) <= 1e-8 * (1 + abs(o.value)) for o in sols)
    slack = [np.abs(o.sigma).max() > 1e-6 for o in sols]
    sat = [bool(np.any(np.isclose(o.u, c.spec.u_upper, atol=1e-9, rtol=0)
                       | np.isclose(o.u, c.spec.u_lower, atol=1e-9, rtol=0))) for o in sols]
    assert any(slack) and not all(slack)
    assert any(sat) and not all(sat)
    # the sigma of a coordinate without any finite bound is identically zero
    nob = ~c.spec.bounded
    assert all(np.all(o.sigma[:, nob] == 0) for o in sols)


# ----------------------------------------------------------------------------------------------------
# problem layout
# ----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", SIZES)
def test_problem_layout(name):
    c = make_case(name)
    prob = make_problem(name)
    nx, nu, N = c.spec.nx, c.spec.nu, c.spec.horizon
    assert (prob.nx, prob.nu, prob.horizon) == (nx, nu, N)
    assert prob.gamma == pytest.approx(c.spec.gamma)
    assert prob.slack_ridge == pytest.approx(c.spec.slack_ridge)
    expected = c.spec.param_shapes()
    assert list(prob.param_shapes) == list(expected)
    assert {k: tuple(v) for k, v in prob.param_shapes.items()} == expected
    assert prob.num_params == sum(int(np.prod(s)) for s in expected.values())
    th = prob.flatten({k: t64(v) for k, v in c.params.items()})
    assert th.shape == (prob.num_params,)
    np.testing.assert_array_equal(th.numpy(), theta_np(c))     # row-major, in the documented order
    back = prob.unflatten(th)
    for k, v in c.params.items():
        np.testing.assert_array_equal(back[k].numpy(), np.asarray(v).reshape(expected[k]))
    batched = prob.unflatten(th.expand(3, -1))
    assert batched["B"].shape == (3, nx, nu)
    mpc = make_mpc(name, "active")
    np.testing.assert_array_equal(mpc.theta().detach().numpy(), theta_np(c))
    assert mpc.theta().dtype == torch.float64


def test_default_slack_ridge_and_defaults():
    c = make_case("4x2x20")
    kw = c.spec.kwargs()
    kw.pop("slack_ridge")
    prob = lib().LinearMPCProblem(**{k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in kw.items()})
    assert prob.slack_ridge == 1e-6
    A, B = c.params["A"], c.params["B"]
    mpc = lib().ParametricMPC(prob, A=t64(A), B=t64(B))
    P = prob.unflatten(mpc.theta().detach())
    S_ref = scipy.linalg.solve_discrete_are(A, B, c.spec.state_cost, c.spec.input_cost)
    np.testing.assert_allclose(P["S"].numpy(), S_ref, rtol=1e-8, atol=1e-10)
    for k in ("V0", "f", "b", "x_lb", "x_ub"):
        assert torch.all(P[k] == 0), k
    np.testing.assert_array_equal(P["A"].numpy(), A)
    np.testing.assert_array_equal(P["B"].numpy(), B)


# ----------------------------------------------------------------------------------------------------
# values, actions, trajectories against the oracle
# ----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("q", [False, True], ids=["V", "Q"])
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", SIZES)
def test_solution_matches_oracle(name, backend, q):
    c = make_case(name)
    e = solve_errors(name, backend, q)
    ok = e["ok"]
    n = len(ok)
    # exact backends must solve every one of these well-posed problems; the IPMs nearly all
    assert ok.sum() >= (n if backend in EXACT_BACKENDS else max(1, int(np.ceil(0.75 * n)))), \
        f"status {e['res'].status.tolist()}"
    detail = f"worst samples {e['worst']}"
    assert e["value"] < TOL_VALUE[backend], detail
    for key in ("action", "states", "inputs", "slacks"):
        assert e[key] < TOL_PRIMAL[backend], f"{key}: {detail}"
    res = e["res"]
    if q:
        np.testing.assert_allclose(res.action.numpy(), c.actions[:n], rtol=0, atol=1e-12)
        np.testing.assert_allclose(res.inputs[:, 0].numpy(), c.actions[:n], rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.states[:, 0].numpy(), c.states[:n], rtol=0, atol=1e-12)
    # hard input bounds
    assert (res.inputs.numpy() <= c.spec.u_upper + 1e-7).all()
    assert (res.inputs.numpy() >= c.spec.u_lower - 1e-7).all()


@pytest.mark.parametrize("side", ["upper_only", "lower_only"])
@pytest.mark.parametrize("backend", BACKENDS)
def test_one_sided_bound_minimal(backend, side):
    """The smallest problem with a one-sided state bound (nx = nu = 1, N = 3), by hand."""
    inf = np.inf
    xl, xu = ([-inf], [1.0]) if side == "upper_only" else ([-1.0], [inf])
    spec = MPCSpec(1, 1, 3, 0.9, [[1.0]], [[0.5]], xl, xu, [10.0], [-1.0], [1.0])
    params = dict(V0=[0.0], f=[0.0, 0.0], S=[[2.0]], A=[[1.0]], B=[[0.5]], b=[0.0], x_lb=[0.0], x_ub=[0.0])
    prob = lib().LinearMPCProblem(**spec.kwargs())
    mpc = lib().ParametricMPC(prob, backend=backend, A=t64([[1.0]]), B=t64([[0.5]]), S=t64([[2.0]]))
    sgn = 1.0 if side == "upper_only" else -1.0
    states = np.array([[0.5 * sgn], [2.0 * sgn]])       # inside, and outside the finite bound
    with torch.no_grad():
        res = mpc(t64(states))
    for k in range(2):
        o = solve_oracle(spec, params, states[k])
        assert bool(res.ok[k]), f"status {res.status.tolist()}"
        assert abs(float(res.value[k]) - o.value) / (1 + abs(o.value)) < TOL_VALUE[backend]
        assert rel(res.inputs[k].numpy(), o.u) < TOL_PRIMAL[backend]


@pytest.mark.parametrize("name", SIZES)
def test_result_shapes_and_unbounded_slacks(name):
    c = make_case(name)
    nx, nu, N = c.spec.nx, c.spec.nu, c.spec.horizon
    mpc = make_mpc(name, "active")
    n = 3
    s = t64(c.states[:n])
    for a in (None, t64(c.actions[:n])):
        with torch.no_grad():
            res = mpc(s, a)
        assert res.value.shape == (n,)
        assert res.action.shape == (n, nu)
        assert res.states.shape == (n, N + 1, nx)
        assert res.inputs.shape == (n, N, nu)
        assert res.slacks.shape == (n, N, nx)
        assert res.status.shape == (n,)
        assert res.ok.shape == (n,) and res.ok.dtype == torch.bool
        assert not res.status.is_floating_point()
        for t in (res.value, res.action, res.states, res.inputs, res.slacks):
            assert t.dtype == torch.float64
        assert torch.all(res.slacks[:, :, torch.as_tensor(~c.spec.bounded)] == 0)
        assert torch.all(res.slacks >= -1e-9)
        values, J, r2 = mpc.jacobian(s, a)
        assert values.shape == (n,) and J.shape == (n, make_problem(name).num_params)
        assert values.dtype == torch.float64 and J.dtype == torch.float64


@pytest.mark.parametrize("name", SIZES)
def test_wrong_state_width_raises(name):
    c = make_case(name)
    mpc = make_mpc(name, "active")
    nx = c.spec.nx
    for width in {nx + 1, max(nx - 1, 1) if nx > 1 else nx + 2}:
        with pytest.raises(ValueError):
            mpc(torch.zeros(2, width, dtype=torch.float64))
    with pytest.raises(ValueError):
        mpc.jacobian(torch.zeros(2, nx + 1, dtype=torch.float64))


@pytest.mark.parametrize("backend", ["active", "ipm"])
@pytest.mark.parametrize("name", ["3x1x8", "4x2x20"])
def test_per_sample_theta_matches_oracle(name, backend):
    """theta of shape (B, p): each sample its own random parameter set (and the ridge of the problem)."""
    c = make_case(name)
    rng = np.random.default_rng(CASES[name].seed + 7)
    n = 4
    params = [random_params(rng, c.spec) for _ in range(n)]
    prob = make_problem(name)
    TH = torch.stack([t64(c.spec.flatten(p)) for p in params])
    mpc = make_mpc(name, backend)
    s, a = t64(c.states[:n]), t64(c.actions[:n])
    for q in (False, True):
        with torch.no_grad():
            res = mpc(s, a if q else None, theta=TH)
        assert res.ok.all(), res.status
        for k in range(n):
            o = solve_oracle(c.spec, params[k], c.states[k], c.actions[k] if q else None)
            assert abs(float(res.value[k]) - o.value) / (1 + abs(o.value)) < TOL_VALUE[backend]
            assert rel(res.states[k].numpy(), o.x) < TOL_PRIMAL[backend]
            assert rel(res.inputs[k].numpy(), o.u) < TOL_PRIMAL[backend]
    # theta of shape (p,) is the module's own parameters
    with torch.no_grad():
        r1 = mpc(s, theta=t64(theta_np(c)))
        r2 = mpc(s)
    np.testing.assert_allclose(r1.value.numpy(), r2.value.numpy(), rtol=1e-12, atol=1e-12)
    assert prob.num_params == TH.shape[1]


# ----------------------------------------------------------------------------------------------------
# Jacobians
# ----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("q", [False, True], ids=["V", "Q"])
@pytest.mark.parametrize("method", JAC_METHODS)
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", SIZES)
def test_jacobian_matches_oracle_fd(name, backend, method, q):
    e = jac_errors(name, backend, method, q)
    ok = e["ok"]
    assert ok.sum() >= max(1, int(np.ceil(0.5 * len(ok)))), "too few OK samples: the check would be vacuous"
    assert e["finite"], "J has non-finite entries"
    assert e["zero_err"] == 0.0, "J is non-zero in an entry of an infinite bound"
    assert e["err"] < TOL_JAC[backend]


def lib_fd_samples(name: str) -> int:
    return 1 if CASES[name].N >= 30 else 2


@functools.lru_cache(maxsize=None)
def library_fd(name: str, q: bool) -> np.ndarray:
    """Central differences of backend "active"'s values in every entry of theta, one batched call
    with per-sample thetas per sample: (lib_fd_samples(name), p)."""
    c = make_case(name)
    mpc = make_mpc(name, "active")
    p = make_problem(name).num_params
    th0 = t64(theta_np(c))
    E = FD_EPS_LIB * torch.eye(p, dtype=torch.float64)
    TH = torch.cat([th0 + E, th0 - E])                   # (2p, p)
    out = np.zeros((lib_fd_samples(name), p))
    for k in range(out.shape[0]):
        sk = t64(c.states[k]).expand(2 * p, -1)
        ak = t64(c.actions[k]).expand(2 * p, -1) if q else None
        with torch.no_grad():
            r = mpc(sk, ak, theta=TH)
        assert r.ok.all(), f"status {r.status.tolist()}"
        out[k] = ((r.value[:p] - r.value[p:]) / (2 * FD_EPS_LIB)).numpy()
    return out


@pytest.mark.parametrize("q", [False, True], ids=["V", "Q"])
@pytest.mark.parametrize("method", JAC_METHODS)
@pytest.mark.parametrize("name", SIZES)
def test_jacobian_all_entries_vs_library_fd(name, method, q):
    """Every entry of J (backend "active") against central differences of the same backend's values;
    its values are checked against the oracle above. (The oracle differences cover every entry for
    all sizes but the largest, where they cover a subset of each block.)"""
    c = make_case(name)
    mpc = make_mpc(name, "active")
    n = lib_fd_samples(name)
    s, a = t64(c.states[:n]), t64(c.actions[:n])
    values, J, res = mpc.jacobian(s, a if q else None, method=method)
    assert res.ok.all()
    Jfd = library_fd(name, q)
    for k in range(n):
        assert rel(J[k].numpy(), Jfd[k]) < TOL_JAC["active"]
        assert float(J[k, 0]) == pytest.approx(1.0, abs=1e-10)      # V0 enters with coefficient 1


def test_jacobian_methods_agree():
    name = "4x2x20"
    c = make_case(name)
    mpc = make_mpc(name, "active")
    s, a = t64(c.states[:4]), t64(c.actions[:4])
    for act in (None, a):
        v1, J1, r1 = mpc.jacobian(s, act, method="lagrangian")
        v2, J2, r2 = mpc.jacobian(s, act, method="autograd")
        ok = (r1.ok & r2.ok).numpy()
        assert ok.all()
        np.testing.assert_allclose(v1.numpy(), v2.numpy(), rtol=1e-10, atol=1e-10)
        assert rel(J1.numpy(), J2.numpy()) < 1e-7


# ----------------------------------------------------------------------------------------------------
# the table of largest errors: python tests/test_general_problems.py
# ----------------------------------------------------------------------------------------------------
def error_table(sizes=SIZES, backends=BACKENDS) -> List[Dict[str, object]]:
    """Largest errors per size and backend over ALL samples (whatever their status; the tests only
    judge the OK ones), with the OK counts."""
    rows = []
    for name in sizes:
        for backend in backends:
            t0 = time.perf_counter()
            row = dict(size=name, backend=backend)
            for q in (False, True):
                e = solve_errors(name, backend, q, only_ok=False)
                tag = "Q" if q else "V"
                row[f"ok_{tag}"] = f"{int(e['ok'].sum())}/{len(e['ok'])}"
                for key in ("value", "action", "states"):
                    row[f"{key}_{tag}"] = e[key]
                for method in JAC_METHODS:
                    je = jac_errors(name, backend, method, q, only_ok=False)
                    row[f"J_{method[:4]}_{tag}"] = je["err"] if je["finite"] else float("nan")
                    row[f"okJ_{method[:4]}_{tag}"] = f"{int(je['ok'].sum())}/{len(je['ok'])}"
            row["seconds"] = time.perf_counter() - t0
            rows.append(row)
    return rows


def main(argv=None):
    import argparse
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="*", default=SIZES, choices=SIZES)
    ap.add_argument("--backends", nargs="*", default=list(BACKENDS), choices=list(BACKENDS))
    args = ap.parse_args(argv)
    rows = error_table(args.sizes, args.backends)
    cols = ["size", "backend", "ok_V", "ok_Q", "value_V", "value_Q", "action_V", "action_Q", "states_V",
            "states_Q", "J_lagr_V", "J_lagr_Q", "J_auto_V", "J_auto_Q", "seconds"]
    print("Largest errors against the cvxpy/Clarabel oracle over all samples, whatever their status (value: "
          "|v - v*| / (1 + |v*|); action, states: max abs / (1 + max |ref|); J: vs oracle central differences, "
          "max abs / (1 + max |J_fd|)); ok_*: samples with status OK")
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        cells = [f"{r[c]:.1e}" if isinstance(r[c], float) and c != "seconds" else
                 (f"{r[c]:.1f}" if c == "seconds" else str(r[c])) for c in cols]
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
