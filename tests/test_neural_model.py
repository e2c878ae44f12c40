"""The neural-model example (experiments/neural_model.py): ``A x + B u + b + MLP(x, u)`` identified
online on the pendulum, on a small setting (horizon 3, 60 steps: about 10 s).

- the model starts as its affine part (the MLP's output layer is zero) and is a NonlinearMPC's model;
- learning with a SYSID strategy lowers the one-step prediction error on both held-out sets (true-plant
  transitions never seen by the learning) well below the start, with no failed solve and no lost run;
- the curve is measured on the way, and its last point is the final model's;
- docs/nonlinear.md's AffineMLP is the example's.
"""
import os
import re

import numpy as np
import torch
from torch import nn

from experiments import neural_model as nm
from torch_rlmpc import LinearModel, NonlinearMPC, ParametricMPC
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


def test_the_docs_model_is_the_examples():
    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "docs", "nonlinear.md")
    block = next(b for b in re.findall(r"```python\n(.*?)```", open(path, encoding="utf-8").read(), re.S)
                 if "class AffineMLP" in b)
    ns = {"torch": torch, "nn": nn, "LinearModel": LinearModel}
    exec(compile(block, "docs/nonlinear.md", "exec"), ns)
    torch.manual_seed(3)
    docs = ns["AffineMLP"](*nm.nominal_linearisation())
    torch.manual_seed(3)
    ours = nm.AffineMLP(*nm.nominal_linearisation())
    assert [n for n, _ in docs.named_parameters()] == [n for n, _ in ours.named_parameters()]
    with torch.no_grad():
        for p, q in zip(docs.parameters(), ours.parameters()):
            q.add_(0.1)                                  # a model that is not affine any more
            p.copy_(q)
        x, u, _ = nm.held_out(n=20)
        np.testing.assert_allclose(docs(x, u).numpy(), ours(x, u).numpy(), rtol=0, atol=1e-15)
