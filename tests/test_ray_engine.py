"""The study on Ray (--engine ray): the same summary as the local engine for the same shards,
checkpoints and resume through it, and one-line errors for a missing Ray or an unreachable cluster.

One local Ray instance (2 CPUs, loopback only, no dashboard) is shared by the module's tests."""
import glob
import os
import subprocess
import sys

import pytest

ray = pytest.importorskip("ray")

from experiments.compare import load_study_checkpoint, parse, run_study  # noqa: E402
from experiments.study.engines import LocalEngine, RayEngine  # noqa: E402
from torch_rlmpc.learning.trainer import TrainerConfig  # noqa: E402

pytestmark = pytest.mark.slow      # every test here starts Ray

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STUDY = dict(strategies=["rl", "svd"], scenarios=["nominal", "poor"], seeds=2, workers=2, progress=False)


@pytest.fixture(scope="module")
def ray_session():
    info = ray.init(address="local", num_cpus=2, include_dashboard=False, _node_ip_address="127.0.0.1",
                    logging_level="warning", log_to_driver=False)
    yield info.address_info["gcs_address"]
    ray.shutdown()


def _csv(out):
    with open(os.path.join(out, "summary.csv"), "rb") as fh:
        return fh.read()


def _study(out, engine, **kw):
    from experiments.study.outdir import prepare_out
    prepare_out("test", out, False, "compare", [])      # the study folder, with its marker, as the CLI makes it
    with engine:
        return run_study(TrainerConfig(steps=20, log_every=5), out=out, engine=engine, **{**STUDY, **kw})


@pytest.fixture(scope="module")
def studies(ray_session, tmp_path_factory):
    root = tmp_path_factory.mktemp("engines")
    outs = {k: str(root / k) for k in ("local", "ray")}
    _study(outs["local"], LocalEngine(), checkpoint_every=10)
    _study(outs["ray"], RayEngine(), checkpoint_every=10)
    return outs


def test_ray_gives_the_local_engines_summary_byte_for_byte(studies):
    assert _csv(studies["ray"]) == _csv(studies["local"])
    assert _csv(studies["ray"]).count(b"\n") == 1 + 8


def test_ray_tasks_write_the_runs_and_every_checkpoint_step_is_complete(studies):
    for sc in ("nominal", "poor"):
        for st in ("rl", "svd"):
            for seed in (0, 1):
                assert glob.glob(os.path.join(studies["ray"], sc, st, f"seed{seed}", "events.out.tfevents.*"))
    for step in (10, 20):
        folder = os.path.join(studies["ray"], "checkpoints", f"step{step}")
        assert sorted(os.listdir(folder)) == ["manifest.json", "trainer-0.pt", "trainer-1.pt"]
    assert not glob.glob(os.path.join(studies["ray"], "checkpoints", "**", ".tmp-*"), recursive=True)


def test_resume_through_ray_from_a_checkpoint_gives_the_same_summary(studies, tmp_path):
    ckpts, _ = load_study_checkpoint(os.path.join(studies["ray"], "checkpoints", "step10"))
    out = str(tmp_path / "resumed")
    cfg = TrainerConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in ckpts[0]["config"].items()})
    from experiments.study.outdir import prepare_out
    prepare_out("test", out, False, "compare", [])
    engine = RayEngine()
    with engine:
        run_study(cfg, STUDY["strategies"], STUDY["scenarios"], STUDY["seeds"], out, progress=False,
                  checkpoint=ckpts, engine=engine)
    assert _csv(out) == _csv(studies["local"])


def test_a_task_that_does_not_see_the_study_folder_is_one_line(ray_session, tmp_path, monkeypatch):
    from experiments.study import engines
    from experiments.compare import StudyError
    real = engines._ray_shard
    monkeypatch.setattr(engines, "_ray_shard", lambda progress, shard, args, token: real(progress, shard, args, "gone"))
    engine = RayEngine()
    with engine, pytest.raises(StudyError, match="not visible on the Ray node"):
        run_study(TrainerConfig(steps=5), out=str(tmp_path / "s"), engine=engine, **STUDY)


def test_the_cli_runs_a_study_on_its_own_local_ray_and_resumes_on_a_running_cluster(ray_session, studies, tmp_path):
    def cli(*args):
        return subprocess.run([sys.executable, "-m", "experiments.compare", "--strategies", "rl,svd", "--seeds", "2",
                               "--no-progress", "--engine", "ray", *args], cwd=ROOT, capture_output=True, text=True,
                              timeout=300)
    out = str(tmp_path / "cli")
    # --bounds none: the studies fixture runs run_study(TrainerConfig(...)), which has no bounds, where the
    # CLI takes the paper's own (B >= 0)
    r = cli("--steps", "10", "--log-every", "5", "--checkpoint-every", "10", "--workers", "2", "--bounds", "none",
            "--out", out)
    assert r.returncode == 0, r.stderr
    resumed = str(tmp_path / "cli_resumed")
    r = cli("--resume", out, "--steps", "20", "--out", resumed, "--ray-address", ray_session)
    assert r.returncode == 0, r.stderr
    assert "resuming to step 20" in r.stderr and "Traceback" not in r.stderr
    assert _csv(resumed) == _csv(studies["local"])


def test_an_unreachable_address_is_one_line_and_quick(tmp_path):
    out = str(tmp_path / "x")
    r = subprocess.run([sys.executable, "-m", "experiments.compare", "--engine", "ray", "--ray-address",
                        "127.0.0.1:1", "--out", out], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "no Ray cluster answers at --ray-address 127.0.0.1:1" in lines[0], r.stderr
    assert not os.path.exists(out)


@pytest.mark.parametrize("argv,needle", [
    (["--engine", "ray"], 'pip install -e ".[ray]"'),
    (["--engine", "spark"], "valid engines: local,ray"),
    (["--ray-address", "10.0.0.5:6379"], "--ray-address is for --engine ray"),
    (["--engine", "ray", "--ray-address", "head"], "--ray-address must be HOST:PORT"),
])
def test_engine_errors_are_one_line_before_any_file(argv, needle, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)       # `import ray` raises ImportError: Ray not installed
    out = str(tmp_path / "x")
    with pytest.raises(SystemExit) as exc:
        parse([*argv, "--out", out, "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 2 and len(err) == 1 and needle in err[0], err
    assert not os.path.exists(out)


def test_sensitivity_takes_the_engine_flags(tmp_path, monkeypatch, capsys):
    from experiments import sensitivity
    monkeypatch.setitem(sys.modules, "ray", None)
    monkeypatch.setattr(sensitivity, "sigterm_as_interrupt", lambda: None)   # leave pytest's SIGTERM alone
    with pytest.raises(SystemExit) as exc:
        sensitivity.main(["--engine", "ray", "--out", str(tmp_path / "s")])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and 'pip install -e ".[ray]"' in err and "Traceback" not in err
