"""Reliability: guarded updates, the fault drill, checkpoints and exact resume, safe checkpoint loading,
atomic writes, determinism, the safety rollback."""
import dataclasses
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from .helpers import PROBLEM, make_trainer
from torch_rlmpc import TrainerConfig
from torch_rlmpc.mpc import project_psd
from torch_rlmpc.learning.checkpoint import load_checkpoint
from torch_rlmpc.learning.trainer import Trainer, apply_update

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
P = PROBLEM.num_params
S_SL = PROBLEM.param_slices["S"]


def test_adversarial_steps_keep_S_psd_and_theta_finite():
    g = torch.Generator().manual_seed(0)
    R = 200
    theta = torch.randn(R, P, generator=g, dtype=torch.float64)
    theta[:, S_SL] = project_psd(theta[:, S_SL].view(R, 2, 2)).reshape(R, 4)
    step = torch.randn(R, P, generator=g, dtype=torch.float64) * 10.0 ** torch.randint(
        0, 300, (R, 1), generator=g).double()
    step[::7] = float("nan")
    step[3::11, 5] = float("inf")
    ok = torch.ones(R, dtype=torch.bool)
    for cap in (float("inf"), 1.0):
        new, accepted = apply_update(theta, step, ok, PROBLEM, cap)
        assert torch.isfinite(new).all()
        S = new[:, S_SL].view(R, 2, 2)
        rejected = ~accepted
        assert torch.equal(new[rejected], theta[rejected])      # a rejected step changes nothing
        S_acc = S[accepted]
        assert torch.allclose(S_acc, S_acc.transpose(-1, -2))
        assert torch.linalg.eigvalsh(S_acc).min() >= -1e-9 * (1 + S_acc.abs().amax())
        assert rejected[::7].all()
        if cap == 1.0:
            assert (torch.linalg.norm(new - theta, dim=-1) <= 1.0 + 1e-9).all()
    new, accepted = apply_update(theta, torch.zeros_like(theta), torch.zeros(R, dtype=torch.bool), PROBLEM)
    assert not accepted.any() and torch.equal(new, theta)


def test_model_trust_region_caps_the_model_part_first():
    """A step's (A, B, b) part is scaled to at most max_model_step_norm, the rest is left alone."""
    R = 3
    theta = torch.zeros(R, P, dtype=torch.float64)
    step = torch.zeros(R, P, dtype=torch.float64)
    ms = PROBLEM.model_slice
    step[:, ms] = torch.tensor([1.0, 0.01, 3.0])[:, None]           # 8 entries: norms 2.8, 0.028, 8.5
    step[:, PROBLEM.param_slices["f"]] = 0.5
    new, accepted = apply_update(theta, step, torch.ones(R, dtype=torch.bool), PROBLEM, math.inf, 0.05)
    assert accepted.all()
    dm = torch.linalg.norm(new[:, ms] - theta[:, ms], dim=-1)
    assert torch.allclose(dm, torch.tensor([0.05, 0.01 * math.sqrt(8), 0.05], dtype=torch.float64))
    assert torch.allclose(new[:, PROBLEM.param_slices["f"]], torch.full((R, 3), 0.5, dtype=torch.float64))


def test_fault_drill_counts_failures_and_keeps_learning_finite():
    cfg = TrainerConfig(steps=60, fault_rate=0.05)
    runs = [("nominal", "rl", 0), ("poor", "sum", 1), ("poor", "svd", 2)]
    h = make_trainer(runs, cfg).run()
    assert np.isfinite(h.theta).all() and np.isfinite(h.stage_cost).all()
    # 60 policy solves and 11 updates per run at 5%: about 3.5 failures per run
    assert h.solver_failures.sum() >= 3
    clean = make_trainer(runs, TrainerConfig(steps=60)).run()
    assert clean.solver_failures.sum() == 0


def test_trainer_resume_is_bit_exact(tmp_path):
    runs = [("nominal", "parallel", 0), ("poor", "hierarchical", 1)]
    cfg = TrainerConfig(steps=40, exploration="gaussian", exploration_scale=0.05, fault_rate=0.05)
    full = make_trainer(runs, cfg).run()
    first = make_trainer(runs, cfg)
    first.run(23)
    path = first.save_checkpoint(str(tmp_path / "ck" / "trainer.pt"))
    assert sorted(os.listdir(tmp_path / "ck")) == ["trainer.pt"]      # no temporary file left behind
    second = make_trainer(runs, cfg)
    second.load_state_dict(load_checkpoint(path))
    assert second.t == 23
    resumed = second.run()
    for name in ("stage_cost", "param_error", "states", "theta", "solver_failures", "actions", "td_abs",
                 "step_norm", "rollbacks", "terminated_at"):
        assert np.array_equal(getattr(full, name), getattr(resumed, name), equal_nan=True), name
    assert load_checkpoint(str(tmp_path / "ck"))["t"] == 23          # a folder means its trainer.pt
    with pytest.raises(ValueError, match="runs"):
        make_trainer([("nominal", "rl", 5)], cfg).load_state_dict(load_checkpoint(path))
    other = dataclasses.replace(PROBLEM, horizon=5)
    tr_other = Trainer(other, first.theta.clone(), [type(e)() for e in first.plants.envs], [r[1] for r in runs],
                       [r[2] for r in runs], cfg)
    with pytest.raises(ValueError, match="another MPC problem"):
        tr_other.load_state_dict(load_checkpoint(path))


class _Payload:
    """Unpickling this object would call ``open(marker, "w")``: code run from a data file."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_load_checkpoint_refuses_pickled_code(tmp_path):
    marker = str(tmp_path / "payload-ran")
    path = str(tmp_path / "evil.pt")
    torch.save({"format": 2, "t": 0, "payload": _Payload(marker)}, path)
    with pytest.raises(ValueError, match="not a readable trainer checkpoint"):
        load_checkpoint(path)
    assert not os.path.exists(marker)                                  # the payload never ran
    # the payload is real: an unrestricted unpickler runs it
    torch.load(path, weights_only=False)
    assert os.path.exists(marker)


def test_load_checkpoint_refuses_missing_damaged_and_foreign_files(tmp_path):
    with pytest.raises(ValueError, match="no checkpoint"):
        load_checkpoint(str(tmp_path / "nowhere.pt"))
    tr = make_trainer([("nominal", "rl", 0)], TrainerConfig(steps=3))
    tr.run()
    path = tr.save_checkpoint(str(tmp_path / "ok.pt"))
    data = open(path, "rb").read()
    damaged = tmp_path / "damaged.pt"
    damaged.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="damaged.pt"):
        load_checkpoint(str(damaged))
    foreign = str(tmp_path / "foreign.pt")
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(ValueError, match="format"):
        load_checkpoint(foreign)
    with pytest.raises(ValueError, match="format"):
        tr.load_state_dict({"format": 1})


def cli(*args):
    return subprocess.run([sys.executable, "-m", "experiments.compare", "--no-progress", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)


@pytest.mark.slow
def test_cli_resume_gives_a_byte_identical_summary_and_runs_are_deterministic(tmp_path):
    common = ["--steps", "30", "--seeds", "1", "--strategies", "rl,orthogonal", "--scenarios", "poor",
              "--batch-size", "5", "--fault-rate", "0.05", "--workers", "2"]
    a, b, c = (str(tmp_path / k) for k in "abc")
    assert cli(*common, "--out", a, "--checkpoint-every", "10").returncode == 0
    for shard in (0, 1):    # two worker processes, one run each: one checkpoint file per shard
        assert os.path.isfile(os.path.join(a, "checkpoints", "step20", f"trainer-{shard}.pt"))
    proc = cli(*common, "--resume", os.path.join(a, "checkpoints", "step20"), "--out", b)
    assert proc.returncode == 0, proc.stderr
    summary = lambda d: open(os.path.join(d, "summary.csv"), "rb").read()  # noqa: E731
    assert summary(a) == summary(b)
    assert cli(*common, "--out", c).returncode == 0
    assert summary(a) == summary(c)                     # same arguments and seed: same bytes
    bad = cli(*common, "--resume", str(tmp_path / "nowhere"), "--out", str(tmp_path / "d"))
    assert bad.returncode == 2 and "no checkpoint" in bad.stderr and "Traceback" not in bad.stderr


WRITER = r"""
import sys, itertools
sys.path.insert(0, {root!r})
from experiments.study.outdir import atomic_write_text
path, n = sys.argv[1], int(sys.argv[2])
print("ready", flush=True)
for k in itertools.count():
    atomic_write_text(path, "BC"[k % 2] * n)
"""


@pytest.mark.slow
def test_atomic_writer_survives_a_kill(tmp_path):
    from experiments.study.outdir import atomic_write_text
    target = str(tmp_path / "summary.csv")
    n = 2_000_000
    atomic_write_text(target, "A" * n)
    script = tmp_path / "writer.py"
    script.write_text(WRITER.format(root=ROOT))
    rng = np.random.default_rng(0)
    for _ in range(5):
        proc = subprocess.Popen([sys.executable, str(script), target, str(n)], stdout=subprocess.PIPE)
        proc.stdout.readline()
        time.sleep(float(rng.uniform(0.01, 0.3)))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        text = open(target).read()
        assert len(text) == n and len(set(text)) == 1      # the old file or a new one, never half


def test_safety_rollback_restores_the_certified_theta_shrinks_the_steps_and_pauses_learning():
    # the poor scenario starts by violating x_1 >= 0 (its model pushes the state below the bound):
    # a safety box just under that bound makes the first violation trigger a rollback
    cfg = TrainerConfig(steps=80, guard_low=(-0.02, -math.inf), guard_high=(math.inf, math.inf),
                        guard_window=40, guard_shrink=0.5)
    tr = make_trainer([("poor", "sum", 0), ("nominal", "rl", 0)], cfg)
    theta0 = tr.theta.clone()
    fired = None
    for _ in range(80):
        safe_before = tr.guard.theta_best.clone()
        tr.step()
        if tr.guard.rollbacks[0] == 1 and fired is None:
            fired = tr.t
            assert tr.state[0, 0] < -0.02
            assert torch.equal(tr.theta[0], safe_before[0])          # back to the certified theta
            assert tr.guard.step_scale[0] == 0.5 and tr.guard.cooldown[0] == cfg.guard_window // 2
            paused = tr.theta[0].clone()
        elif fired is not None and tr.t < fired + cfg.guard_window // 2 and tr.guard.rollbacks[0] == 1:
            assert torch.equal(tr.theta[0], paused)                  # no learning while paused
    assert fired is not None and fired + cfg.guard_window // 2 < 80
    h = tr.history()
    assert h.rollbacks[0] >= 1 and np.isfinite(tr.theta.numpy()).all()
    # a disabled guard never rolls back, and the same run then learns
    inf = (math.inf, math.inf)
    tr2 = make_trainer([("poor", "sum", 0)], TrainerConfig(steps=80, guard_low=(-math.inf, -math.inf), guard_high=inf,
                                                           guard_cost_factor=math.inf))
    assert not tr2.guard.enabled
    tr2.run(80)
    assert tr2.guard.rollbacks[0] == 0
    assert not torch.equal(tr2.theta[0], theta0[0])
