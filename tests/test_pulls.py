"""experiments.pulls: the split of each step into its RL and PEM parts, and its command line."""
import math

import pytest
import torch

from experiments import pulls
from torch_rlmpc import TrainerConfig
from torch_rlmpc.learning import combine


def test_pulls_split_the_applied_step_and_restore_the_registry(capsys):
    before = dict(combine.STRATEGIES)
    rows = pulls.measure("paper", "nominal", ["rl", "sum"], 1, TrainerConfig(steps=40))
    assert combine.STRATEGIES == before                       # the wrapped strategies are put back
    rl, sm = rows
    assert rl["pem_first"] == 0.0 and rl["pem_second"] == 0.0  # the baseline has no PEM part
    assert math.isfinite(sm["pem_first"]) and sm["pem_first"] != 0.0
    assert sm["param_error_start"] == pytest.approx(0.194, abs=1e-3)
    assert pulls.main(["--steps", "20", "--seeds", "1", "--strategies", "svd"]) == 0
    assert "| svd |" in capsys.readouterr().out


def test_the_applied_factor_is_the_trainer_s_trust_region():
    from .helpers import PROBLEM
    from torch_rlmpc.learning.trainer import apply_update
    cfg = TrainerConfig()
    g = torch.Generator().manual_seed(1)
    step = torch.randn(3, PROBLEM.num_params, generator=g, dtype=torch.float64)
    step[:, PROBLEM.param_slices["S"]] = 0.0                  # no PSD projection in the way
    scale = torch.tensor([1.0, 0.5, 0.25], dtype=torch.float64)
    theta = torch.zeros(3, PROBLEM.num_params, dtype=torch.float64)
    new, _ = apply_update(theta, step * scale[:, None], torch.ones(3, dtype=torch.bool), PROBLEM,
                          cfg.max_step_norm, cfg.max_model_step_norm)
    ms = PROBLEM.model_slice
    c = pulls._applied_factor(step, scale, PROBLEM, cfg)
    torch.testing.assert_close(new[:, ms], c[:, None] * step[:, ms], rtol=0, atol=1e-14)


def test_bad_arguments_are_one_line(capsys):
    with pytest.raises(SystemExit):
        pulls.main(["--strategies", "nope"])
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope" in err[0]
