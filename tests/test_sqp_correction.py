"""The SQP's second-order correction of a rejected full step (torch_rlmpc/sqp/merit.py, loop.py).

Near a solution the l1 merit rejects the full Gauss-Newton step of a curved model (the Maratos
effect: the cost falls by O(|D|^2) along the step, the defects the curvature leaves weigh the
penalty mu ~ 2 x the slack weights), and the SQP crawls with alpha = 1/16 .. 1/32. The correction
re-simulates the states from the step's inputs and takes that point if the same Armijo test passes.

- the line search takes the corrected point only where the full step is rejected and the corrected
  one passes, and backtracks as before otherwise;
- a warm-started closed loop of an affine + tanh-MLP model on the pendulum's problem converges in
  few iterations with the correction, and needs at least twice as many without it.
"""
import numpy as np
import torch
from torch import nn

from torch_rlmpc import LinearMPCProblem, ParametricMPC
from torch_rlmpc.cases import pendulum as pd
from torch_rlmpc.sqp.merit import ARMIJO_ETA, line_search
from torch_rlmpc.sqp.nlp import Iterate


def _iterate(u):
    u = torch.as_tensor(u, dtype=torch.float64).view(-1, 1, 1)
    return Iterate(X=torch.zeros(u.shape[0], 2, 1, dtype=torch.float64), U=u, sigma=torch.zeros(u.shape[0], 1, dtype=torch.float64))


def test_the_line_search_takes_the_correction_only_where_the_full_step_fails():
    """phi(u) = u^2 - 2u + 3 |x - u^2| (x: the state, a defect of the 'model' x = u^2) from u = 0 with
    slope -2: the full step u = 1 with x = 0 is rejected (phi = 2 > 0 - 2 eta); its correction x = 1
    has phi = -1: taken (alpha 1). A sample whose full step passes is not corrected; one whose
    correction fails too backtracks."""
    def merit(t):
        u, x = t.U[:, 0, 0], t.X[:, 1, 0]
        return u * u - 2 * u + 3 * (x - u * u).abs()

    calls = []

    def correct(t):
        calls.append(t.U.shape[0])
        X = t.X.clone()
        X[:, 1, 0] = t.U[:, 0, 0] ** 2 + torch.tensor([0.0, 0.0, 5.0], dtype=torch.float64)   # sample 2: a bad fix
        return Iterate(X=X, U=t.U, sigma=t.sigma)

    p = _iterate([0.0, 0.0, 0.0])
    q = _iterate([1.0, 1.0, 1.0])
    q.X[1, 1, 0] = 1.0                                # sample 1: the full step is feasible, phi = -1
    phi0, slope = merit(p), torch.full((3,), -2.0, dtype=torch.float64)
    active = torch.ones(3, dtype=torch.bool)
    nxt, alpha, ok = line_search(merit, p, q, phi0, slope, active, correct)
    assert calls == [3] and bool(ok.all())
    assert alpha.tolist()[:2] == [1.0, 1.0] and alpha[2] < 1.0
    assert float(nxt.X[0, 1, 0]) == 1.0 and float(nxt.U[0, 0, 0]) == 1.0      # the corrected point
    assert float(merit(nxt)[2]) <= float(phi0[2] + ARMIJO_ETA * alpha[2] * slope[2])
    plain, alpha_plain, _ = line_search(merit, p, q, phi0, slope, active)     # without: sample 0 backtracks
    assert float(alpha_plain[0]) < 1.0 and float(alpha_plain[1]) == 1.0


class AffineTanh(nn.Module):
    """``A x + B u + b + W2 tanh(W1 [x; u] + b1)`` with fixed, seeded weights (an MLP-corrected pendulum)."""

    def __init__(self, scale=0.2, seed=3, hidden=16):
        super().__init__()
        a, c, k, d = pd.TRUE_PARAMS
        dt = pd.DT
        g = torch.Generator().manual_seed(seed)
        self.A = nn.Parameter(torch.tensor([[1.0, dt], [-dt * a, 1.0 - dt * c]], dtype=torch.float64))
        self.B = nn.Parameter(torch.tensor([[0.0], [dt * k]], dtype=torch.float64))
        self.b = nn.Parameter(torch.tensor([0.0, dt * d], dtype=torch.float64))
        self.W1 = nn.Parameter((2 * torch.rand(hidden, 3, generator=g, dtype=torch.float64) - 1) / np.sqrt(3))
        self.b1 = nn.Parameter((2 * torch.rand(hidden, generator=g, dtype=torch.float64) - 1) / np.sqrt(3))
        self.W2 = nn.Parameter(scale * torch.randn(2, hidden, generator=g, dtype=torch.float64) / 4)

    def forward(self, x, u):
        h = torch.tanh(torch.cat([x, u], -1) @ self.W1.T + self.b1)
        return x @ self.A.T + u @ self.B.T + self.b + h @ self.W2.T


def _closed_loop(correction, steps=12):
    problem = LinearMPCProblem(**{**pd.PROBLEM.to_dict(), "horizon": 10})
    model = AffineTanh()
    mpc = ParametricMPC(problem, model=model, tol=1e-9, max_iter=50)
    mpc.settings.correction = correction
    s = torch.tensor([[0.5, 0.0]], dtype=torch.float64)
    res = mpc(s)
    its, ok = [], []
    for _ in range(steps):
        with torch.no_grad():
            s = model(s, res.action)
        res = mpc(s, inputs=res.shifted())
        its.append(int(res.iterations[0]))
        ok.append(bool(res.ok[0]))
    return its, ok


def test_a_warm_started_closed_loop_of_a_curved_model_converges_fast():
    its, ok = _closed_loop(True)
    plain, plain_ok = _closed_loop(False)
    # measured: with the correction 1-17 iterations per solve, 90 in all; without it 1-24, 195 in all,
    # and 2 of the 12 solves not converged (one at max_iter = 50)
    assert all(ok) and max(its) <= 25, its
    assert sum(plain) >= 1.5 * sum(its) and not all(plain_ok), (its, plain)
