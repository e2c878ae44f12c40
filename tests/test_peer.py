"""The peer the benchmark times (experiments/peer.py): its MPC is the library's MPC, and it runs.

The peer's MPC is written from the problem's numbers in CasADi and solved by fatrop, an interior
point NLP solver: an independent formulation (uncondensed, no slack ridge) of the same MPC, so its
pi(s) must be the library's to the solvers' tolerances, and so V(s): fatrop's reported objective
sits 1.3e-5 below the cost of its own point, on every state tried (the point's cost is the
library's value to 1e-12), so V is compared at 1e-4."""
import math

import numpy as np
import pytest
import torch

from experiments import peer
from torch_rlmpc import ParametricMPC

pytestmark = pytest.mark.skipif(not peer.available(), reason="the peer (mpcrl, csnlp, casadi with fatrop) is not installed")


def test_the_peers_mpc_is_the_librarys_mpc():
    mpc, init = peer._mpc()
    lib = ParametricMPC("nominal")
    rng = np.random.default_rng(0)
    states = np.concatenate([[[0.0, 0.15], [0.5, 0.0]], rng.uniform([0.0, -1.0], [1.0, 1.0], (8, 2))])
    with torch.no_grad():
        res = lib(torch.as_tensor(states))
    assert bool(res.ok.all())
    for s, v, a in zip(states, res.value.numpy(), res.action.numpy()[:, 0]):
        sol = mpc.solve(pars={**init, "x_0": s.reshape(-1, 1)})
        assert sol.success
        assert abs(float(sol.f) - v) <= 1e-4 * (1.0 + abs(v)), (s, float(sol.f), v)
        assert abs(float(sol.vals["u"][0]) - a) <= 1e-6, (s, float(sol.vals["u"][0]), a)


def test_the_peer_learns_and_is_timed_without_failures():
    seconds, failed = peer._episode_seconds(13, 0)
    assert seconds > 0.0 and failed == 0
    t = peer.peer_timing(short=3, long=13)            # (a difference of two timings: its sign is noise's)
    assert t is not None and t.steps == 13 and t.failed == 0 and math.isfinite(t.ms_per_step)
