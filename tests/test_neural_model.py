"""The neural-model example (experiments/neural_model.py): ``A x + B u + b + MLP(x, u)`` identified
online on the pendulum, on a small setting (horizon 3, 60 steps: about 10 s).

- the model starts as its affine part (the MLP's output layer is zero) and is a NonlinearMPC's model;
- learning with a SYSID strategy lowers the one-step prediction error on both held-out sets (true-plant
  transitions never seen by the learning) well below the start, with no failed solve and no lost run;
- the curve is measured on the way, and its last point is the final model's.
"""
import numpy as np
import torch

from experiments import neural_model as nm
from torch_rlmpc import NonlinearMPC, ParametricMPC
from torch_rlmpc.cases import pendulum as pd


def test_the_model_starts_as_its_affine_part():
    A, B, b = nm.nominal_linearisation()
    model = nm.AffineMLP(A, B, b)
    x, u, _ = nm.held_out(n=20)
    with torch.no_grad():
        np.testing.assert_allclose(model(x, u).numpy(), model.affine(x, u).numpy(), rtol=0, atol=0)
    assert sum(p.numel() for p in model.parameters()) == 8 + 16 * 3 + 16 + 2 * 16
    assert isinstance(ParametricMPC(pd.PROBLEM, model=model), NonlinearMPC)


def test_learning_lowers_the_held_out_prediction_error():
    r = nm.run(steps=60, horizon=3, every=30)
    h = r.history
    assert (h.solver_failures == 0).all() and (h.terminated_at == -1).all() and (h.rejected_steps == 0).all()
    # measured: broad 0.141 -> 0.055, near 0.154 -> 0.035 (the true model's 0.021)
    for k in ("broad", "near"):
        assert r.after[k][0] < 0.6 * r.before[k], (k, r.before[k], r.after[k])
        assert r.truth[k] < r.after[k][0]
    assert r.steps == [30, 60] and r.curve["near"].shape == (2, 1)
    np.testing.assert_array_equal(r.curve["near"][-1], r.after["near"])
    assert np.isfinite(r.cost_first).all() and np.isfinite(r.cost_last).all()
