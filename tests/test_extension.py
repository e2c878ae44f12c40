"""A strategy and a backend of a user's own (tests/extension_example.py, registered from outside the
package) run through learn(), a two-strategy study and the registries' checks."""
import csv
import dataclasses
import os

import numpy as np
import pytest
import torch

from experiments import compare
from experiments.figures import strategy_color
from experiments.study.runner import run_study
from torch_rlmpc import (BACKENDS, STRATEGIES, Backend, ParametricMPC, TrainerConfig, learn, register_backend,
                         register_strategy, unregister_backend, unregister_strategy)
from torch_rlmpc.cases import paper
from torch_rlmpc.cases.paper import PaperPlant
from torch_rlmpc.learning.combine import BUILTIN_STRATEGIES

from . import extension_example as ext

needs_quadprog = pytest.mark.skipif(ext.quadprog is None, reason="quadprog (an optional solver) is not installed")


def _learn(strategy, steps=40, **config):
    cfg = TrainerConfig(steps=steps, **config)
    return learn(ParametricMPC("poor"), [PaperPlant(), PaperPlant()], strategy=strategy, steps=steps, config=cfg,
                 true_model=paper.true_model())


def test_the_user_strategy_runs_in_learn_and_its_option_reaches_it():
    """ratio = 0 cuts the PEM part away: the runs are those of the rl strategy, bit for bit; ratio = 1 is not."""
    assert "capped" in STRATEGIES and "capped" not in BUILTIN_STRATEGIES
    rl = _learn("rl").history
    cut = _learn("capped", extra_options={"ratio": 0.0}).history
    full = _learn("capped").history
    np.testing.assert_array_equal(cut.stage_cost, rl.stage_cost)
    np.testing.assert_array_equal(cut.param_error, rl.param_error)
    assert np.isfinite(full.stage_cost).all()
    assert not np.array_equal(full.param_error, rl.param_error)          # its PEM part moved the model


@needs_quadprog
def test_the_user_backend_runs_in_learn_and_matches_the_default_backend():
    """The quadprog backend finds the same active sets: learning is the active backend's to rounding."""
    assert "quadprog" in BACKENDS
    ref = learn(ParametricMPC("poor"), PaperPlant(), strategy="svd", steps=25).history
    mpc = ParametricMPC("poor", backend="quadprog")
    out = learn(mpc, PaperPlant(), strategy="svd", steps=25).history
    np.testing.assert_allclose(out.stage_cost, ref.stage_cost, rtol=1e-8, atol=1e-10)
    with torch.no_grad():
        res = mpc(torch.tensor([[0.5, 0.2], [1.3, -0.4]], dtype=torch.float64))
    assert bool(res.ok.all())


def test_a_two_strategy_study_runs_the_user_strategy(tmp_path):
    """The study's python API, in this process (one shard): summary rows, the summary file and the figures."""
    out = str(tmp_path / "study")
    config = TrainerConfig(steps=30, extra_options={"ratio": 0.5})
    rows, history, _ = run_study(config, ["rl", "capped"], ["nominal"], 1, out, progress=False, workers=1)
    assert sorted(r["strategy"] for r in rows) == ["capped", "rl"]
    with open(os.path.join(out, "summary.csv")) as fh:
        assert {r["strategy"] for r in csv.DictReader(fh)} == {"rl", "capped"}
    assert np.isfinite(history.stage_cost).all()
    assert os.path.getsize(os.path.join(out, "figures", "fig2_stage_cost_nominal.png")) > 0
    assert strategy_color("capped") not in {strategy_color(s) for s in BUILTIN_STRATEGIES}


@pytest.mark.slow
@needs_quadprog
def test_the_cli_study_carries_the_user_strategy_and_backend_to_its_worker_processes(tmp_path, monkeypatch):
    """experiments.compare's main called from a script that registered them: two spawned workers
    register them too (they travel with each shard's job) and the study ends with every run."""
    monkeypatch.setattr(compare, "sigterm_as_interrupt", lambda: None)
    out = str(tmp_path / "cli")
    assert compare.main(["--strategies", "rl,capped", "--scenarios", "poor", "--seeds", "1", "--steps", "15",
                         "--workers", "2", "--backend", "quadprog", "--no-progress", "--out", out]) == 0
    with open(os.path.join(out, "summary.csv")) as fh:
        rows = list(csv.DictReader(fh))
    assert sorted(r["strategy"] for r in rows) == ["capped", "rl"]
    assert all(np.isfinite(float(r["final_cost_ma100"])) for r in rows)


# ---- the registries check what they take ---------------------------------------------------------------
def _step(J_Q, delta, J_f, e, *, alpha, beta, lambda_q, lambda_f, width=1.0):
    return torch.zeros(J_Q.shape[:-2] + J_Q.shape[-1:], dtype=J_Q.dtype)


@pytest.mark.parametrize("args,needle", [
    (("rl", _step), "built-in"),
    (("two words", _step), "letters, digits"),
    (("x,y", _step), "letters, digits"),
    (("bad", 3), "callable"),
    (("bad", _step, {"alpha": 1.0}), "identifier other than alpha"),
    (("bad", _step, {"width": [1.0]}), "must be None, a bool, int, float"),
    (("bad", _step, {"depth": 1.0}), "must take"),                     # _step has no option 'depth'
    (("bad", lambda J_Q, delta: J_Q), "must take"),
])
def test_register_strategy_refuses_what_cannot_run(args, needle):
    with pytest.raises(ValueError, match=needle):
        register_strategy(*args)
    assert "bad" not in STRATEGIES


def test_a_registered_strategy_can_be_replaced_and_removed_and_its_options_are_checked():
    register_strategy("zero", _step, options={"width": 1.0})
    try:
        with pytest.raises(ValueError, match="registered already"):
            register_strategy("zero", lambda *a, **k: None, options={"width": 1.0})
        assert register_strategy("zero", _step, options={"width": 1.0}) is STRATEGIES["zero"]   # the same: no-op
        with pytest.raises(ValueError, match=r"unknown strategy option 'widht'; strategy 'zero' takes \['width'\]"):
            STRATEGIES["zero"](*(torch.zeros(1, 2),) * 2 + (torch.zeros(1, 2), torch.zeros(1)), alpha=1.0, beta=1.0,
                               lambda_q=1.0, lambda_f=1.0, widht=2.0)
        with pytest.raises(ValueError, match=r"unknown strategy option 'widht'; the registered .*'width'"):
            TrainerConfig(extra_options={"widht": 2.0})
        with pytest.raises(ValueError, match="is a TrainerConfig field"):
            TrainerConfig(extra_options={"svd_k": 2})
        assert TrainerConfig(extra_options={"width": 2.0}).strategy_options()["width"] == 2.0
    finally:
        unregister_strategy("zero")
    assert "zero" not in STRATEGIES
    with pytest.raises(ValueError, match="built in"):
        unregister_strategy("svd")


def test_register_backend_refuses_what_cannot_run():
    class NotADataclass(Backend):
        name = "plain"

        def _solve(self, qp, warm_start=None):
            raise NotImplementedError

    @dataclasses.dataclass
    class NoSolve(Backend):
        name = "nosolve"

    @dataclasses.dataclass
    class NoName(Backend):
        def _solve(self, qp, warm_start=None):
            raise NotImplementedError

    @dataclasses.dataclass
    class Taken(NoName):
        name = "active"

    @dataclasses.dataclass
    class BadDefault(NoName):
        name = "baddefault"
        max_iter: int = 0

    for cls, needle in ((int, "subclass of torch_rlmpc.Backend"), (NotADataclass, "dataclass"),
                        (NoSolve, "_solve"), (NoName, "own name"), (Taken, "built-in"),
                        (BadDefault, "max_iter must be a positive integer")):
        with pytest.raises(ValueError, match=needle):
            register_backend(cls)
    assert set(BACKENDS) >= {"active", "ipm", "qpth", "daqp"} and "baddefault" not in BACKENDS
    with pytest.raises(ValueError, match="built in"):
        unregister_backend("daqp")


def test_unknown_backend_names_the_registered_ones():
    with pytest.raises(ValueError, match="valid backends"):
        ParametricMPC(backend="nope")
    with pytest.raises(ValueError, match="valid backends"):
        TrainerConfig(backend="nope")
