"""Reliability of the study's command lines (issue 14), each numbered item of the issue as a regression test.

1. checkpoints never run code (a malicious pickle's payload would create a marker file), carry their
   format version and config, and a damaged, truncated, empty, random, non-dict, key-missing, foreign
   or NaN checkpoint is one clear error line;
2. a study whose every run is lost still writes its summaries (the figures cope with no data); the
   summaries are written first, atomically, and an OSError is one line naming the path and the cause,
   with no temporary file left behind;
3. a study checkpoint is one consistent set (a manifest marks a complete step): a partial, mixed or
   altered set is refused; workers exit when the parent is killed, and a resume from the newest
   complete checkpoint gives a byte-identical summary.csv;
4. --resume refuses flags that conflict with its checkpoint, and without --steps runs to the
   checkpoint's own steps (and says so);
5. values that used to give tracebacks are one line, before any work or file (benchmark included);
6. --overwrite removes the old study's files (and refuses a folder no study wrote); duplicated grid
   values are refused; booleans parse as booleans;
7. negative numbers and -inf parse (--guard-low -inf -1.1, -1e3, --guard-low=-inf -1.1);
8. smaller: "unknown strategy", help defaults printed once, --steps 1e30, sensitivity --workers 0.

Most bad inputs go through one subprocess (RUNNER) that calls each command's ``main`` in turn and
records its exit status, its stderr and whether it wrote what it must not: a bad value must exit 2
with one line on stderr and write nothing. The studies here are tiny (10-30 steps, 1-2 runs).
"""
import dataclasses
import glob
import hashlib
import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time

import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ["--steps", "10", "--seeds", "1", "--strategies", "rl", "--scenarios", "nominal", "--workers", "1",
        "--no-progress"]
# two runs in two worker processes, checkpoints every 5 steps
SHARDED = ["--steps", "30", "--seeds", "1", "--strategies", "rl,svd", "--scenarios", "nominal", "--workers", "2",
           "--batch-size", "5", "--checkpoint-every", "5", "--no-progress"]

RUNNER = r"""
import contextlib, io, json, os, sys, traceback
cases = json.load(open(sys.argv[1]))
results = {}
for key, module, argv, watch in cases:
    mod = __import__("experiments." + module, fromlist=["main"])
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        try:
            code = mod.main(argv)
        except SystemExit as exc:
            code = exc.code
        except BaseException:
            code = "traceback"
            err.write(traceback.format_exc())
    results[key] = {"code": code, "stderr": err.getvalue(), "stdout": out.getvalue(),
                    "wrote": [w for w in watch if os.path.exists(w)]}
json.dump(results, open(sys.argv[2], "w"))
"""


def popen(module, *args, **kw):
    return subprocess.Popen([sys.executable, "-m", f"experiments.{module}", *args], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def cli(module, *args, **kw):
    return subprocess.run([sys.executable, "-m", f"experiments.{module}", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=600, **kw)


class _Payload:
    """Unpickling this object calls ``open(marker, "w")``: code run from a data file."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _manifest(folder, step, shards):
    files = {}
    for i in range(shards):
        name = "trainer.pt" if shards == 1 else f"trainer-{i}.pt"
        data = open(os.path.join(folder, name), "rb").read()
        files[name] = {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    with open(os.path.join(folder, "manifest.json"), "w") as fh:
        json.dump({"written_by": "torch_rlmpc experiments", "format": 1, "step": step, "shards": shards,
                   "files": files}, fh)


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("cli")


@pytest.fixture(scope="module")
def studies(work):
    """A one-shard study (10 steps, checkpoints at 5 and 10) and a two-shard one (30 steps, every 5)."""
    single, sharded = str(work / "single"), str(work / "sharded")
    procs = [popen("compare", *TINY, "--checkpoint-every", "5", "--out", single),
             popen("compare", *SHARDED, "--out", sharded)]
    for p in procs:
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err
    return {"single": single, "sharded": sharded}


@pytest.fixture(scope="module")
def crafted(work, studies):
    """Step folders holding crafted checkpoints, each with a manifest that matches it (so that the
    file itself is what gets judged)."""
    good = os.path.join(studies["single"], "checkpoints", "step5")
    good2 = os.path.join(studies["sharded"], "checkpoints", "step5")
    sd = torch.load(os.path.join(good, "trainer.pt"), weights_only=True)
    data = open(os.path.join(good, "trainer.pt"), "rb").read()
    marker = str(work / "PAYLOAD-RAN")
    out = {"marker": marker, "good": good, "good2": good2}

    def make(name, write, src=good, shard_file="trainer.pt", shards=1):
        d = str(work / "ck" / name)
        shutil.copytree(src, d)
        write(os.path.join(d, shard_file))
        _manifest(d, 5, shards)
        out[name] = d

    def changed(fn):
        def write(path):
            d = dict(sd, study=dict(sd["study"]), config=dict(sd["config"]))
            fn(d)
            torch.save(d, path)
        return write

    def nan_theta(d):
        d["theta"] = d["theta"].clone()
        d["theta"][0, 3] = float("nan")

    make("evil_format", changed(lambda d: d.__setitem__("format", _Payload(marker))))
    make("evil_pickle", lambda p: pickle.dump({"format": 2, "payload": _Payload(marker)}, open(p, "wb")))
    make("evil_shard", lambda p: torch.save({"format": _Payload(marker)}, p), src=good2, shard_file="trainer-0.pt",
         shards=2)
    make("empty", lambda p: open(p, "wb").close())
    make("truncated", lambda p: open(p, "wb").write(data[: len(data) // 2]))
    make("random", lambda p: open(p, "wb").write(os.urandom(3000)))
    make("nondict", lambda p: torch.save([1, 2, 3], p))
    make("nokey", changed(lambda d: d.pop("buffer")))
    make("foreign", lambda p: torch.save({"weights": torch.zeros(3)}, p))
    make("nan_theta", changed(nan_theta))
    make("bad_shape", changed(lambda d: d.__setitem__("plan", torch.zeros(3))))
    make("no_study", changed(lambda d: d.pop("study")))
    make("bad_config", changed(lambda d: d["config"].__setitem__("alpha", -1.0)))
    make("bad_env", changed(lambda d: d.__setitem__("envs", [{"state": "abc"}])))
    # a partial set: one shard of two, no manifest; a mixed one: shard 1 from step 10
    partial = str(work / "ck" / "partial")
    os.makedirs(partial)
    shutil.copy(os.path.join(good2, "trainer-0.pt"), partial)
    out["partial"] = partial
    mixed = str(work / "ck" / "mixed")
    shutil.copytree(good2, mixed)
    shutil.copy(os.path.join(studies["sharded"], "checkpoints", "step10", "trainer-1.pt"), mixed)
    _manifest(mixed, 5, 2)
    out["mixed"] = mixed
    altered = str(work / "ck" / "altered")
    shutil.copytree(good2, altered)
    open(os.path.join(altered, "trainer-1.pt"), "ab").write(b"\0")
    out["altered"] = altered
    return out


@pytest.fixture(scope="module")
def batch(work, studies, crafted):
    """Every in-process case of this file, run by RUNNER in one subprocess; key -> result."""
    w = str(work)
    o = lambda k: os.path.join(w, "out", k)  # noqa: E731
    afile = os.path.join(w, "afile")
    open(afile, "w").write("not a folder\n")
    nonstudy = os.path.join(w, "nonstudy")
    os.makedirs(nonstudy, exist_ok=True)
    open(os.path.join(nonstudy, "precious.txt"), "w").write("keep me\n")
    old = os.path.join(w, "old_study")
    shutil.copytree(studies["single"], old)
    cases = []

    def case(key, module, argv, watch=()):
        cases.append((key, module, list(argv), list(watch)))

    def resume(key, folder, *extra):
        case(key, "compare", ["--resume", folder, "--out", o(key), "--no-progress", *extra], [o(key)])

    for name in ("evil_format", "evil_pickle", "evil_shard", "empty", "truncated", "random", "nondict", "nokey",
                 "foreign", "nan_theta", "bad_shape", "no_study", "bad_config", "bad_env", "partial", "mixed",
                 "altered"):
        resume(name, crafted[name])
    resume("nowhere", os.path.join(w, "nowhere"))
    resume("conflict", crafted["good"], "--alpha", "0.01", "--strategies", "rl,svd")
    resume("conflict_workers", crafted["good2"], "--workers", "1")
    resume("conflict_batch", crafted["good"], "--batch-size", "4")
    resume("steps_before", crafted["good"], "--steps", "3")
    resume("no_steps", crafted["good"], "--log-every", "5")            # valid: runs to the checkpoint's 10 steps
    case("into_itself", "compare", ["--resume", crafted["good"], "--out", studies["single"], "--overwrite"])
    for key, argv in {"batch_1e15": ["--batch-size", "1e15"], "seed_neg": ["--seed", "-1"],
                      "window_1e20": ["--guard-window", "1e20"],
                      "window_big": ["--guard-window", "100000000000000000000"],
                      "steps_1e30": ["--steps", "1e30"], "strategie": ["--strategies", "rl,strategie"],
                      "workers_0": ["--workers", "0"], "seeds_huge": ["--seeds", "1000000000"]}.items():
        case(key, "compare", TINY + argv + ["--out", o(key)], [o(key)])
    case("proc", "compare", TINY + ["--out", "/proc/no/such/dir"], ["/proc/no/such/dir"])
    case("out_file", "compare", TINY + ["--out", afile])
    case("out_under_file", "compare", TINY + ["--out", os.path.join(afile, "sub")])
    case("overwrite_nonstudy", "compare", TINY + ["--out", nonstudy, "--overwrite"])
    case("overwrite", "compare", TINY + ["--strategies", "svd", "--out", old, "--overwrite"])
    case("all_lost", "compare", TINY + ["--x0", "100", "100", "--out", o("all_lost")])
    case("faults", "compare", TINY + ["--fault-rate", "0.999", "--out", o("faults")])
    case("help_compare", "compare", ["--help"])
    S = ["--steps", "10", "--strategies", "rl", "--scenarios", "nominal", "--workers", "1", "--no-progress"]
    for key, argv in {"grid_dup": ["--grid", "alpha=0.05,0.05"], "grid_dup_num": ["--grid", "alpha=0.05,5e-2"],
                      "grid_twice": ["--grid", "alpha=1", "--grid", "alpha=2"], "s_workers_0": ["--workers", "0"],
                      "grid_int": ["--grid", "batch_size=1.5"], "s_steps_1e30": ["--steps", "1e30"]}.items():
        case(key, "sensitivity", S + argv + ["--out", o(key)], [o(key)])
    case("s_out_file", "sensitivity", S + ["--grid", "alpha=1", "--out", afile])
    case("s_proc", "sensitivity", S + ["--grid", "alpha=1", "--out", "/proc/no/such"], ["/proc/no/such"])
    case("help_sensitivity", "sensitivity", ["--help"])
    missing = os.path.join(w, "missing", "bench.json")
    for key, argv in {"b_device": ["--device", "foo"], "b_json": ["--json", missing],
                      "b_backends": ["--backends", ","], "b_json_dir": ["--json", w]}.items():
        case(key, "benchmark", ["--quick", *argv], [missing])
    spec, res = work / "cases.json", work / "results.json"
    spec.write_text(json.dumps(cases))
    proc = subprocess.run([sys.executable, "-c", RUNNER, str(spec), str(res)], cwd=ROOT, capture_output=True,
                          text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads(res.read_text())
    results["_paths"] = {"old": old, "nonstudy": nonstudy, "out": o("")}
    return results


def assert_clear(r, *needles):
    """Exit 2, one line on stderr (``prog: error: ...``) holding each needle, no traceback, nothing written."""
    lines = [ln for ln in r["stderr"].splitlines() if ln.strip()]
    assert r["code"] == 2, r
    assert "Traceback" not in r["stderr"], r["stderr"]
    assert len(lines) == 1 and ": error: " in lines[0], r["stderr"]
    for n in needles:
        assert n in lines[0], (n, lines[0])
    assert r["wrote"] == [], r


# ---- 1. checkpoints that never run code, validated on load --------------------------------------------
@pytest.mark.slow
def test_1_malicious_checkpoint_is_refused_and_its_payload_never_runs(batch, crafted):
    marker = crafted["marker"]
    assert_clear(batch["evil_format"], "would run code", "open")
    assert_clear(batch["evil_shard"], "trainer-0.pt", "would run code")
    assert_clear(batch["evil_pickle"], "trainer.pt", "not a readable trainer checkpoint")
    assert not os.path.exists(marker)                       # the payloads never ran
    # the payload is real: an unrestricted unpickler runs it
    torch.load(os.path.join(crafted["evil_format"], "trainer.pt"), weights_only=False)
    assert os.path.exists(marker)
    os.unlink(marker)


@pytest.mark.parametrize("name,needle", [
    ("empty", "empty file"), ("truncated", "damaged, truncated"), ("random", "damaged, truncated"),
    ("nondict", "holds a list"), ("nokey", "lacks the entries ['buffer']"), ("foreign", "no 'format' entry"),
    ("nan_theta", "'theta' holds NaN"), ("bad_shape", "'plan' must be a torch.float64 tensor"),
    ("no_study", "no complete 'study' entry"), ("bad_config", "alpha must be a finite number"),
    ("bad_env", "does not load"), ("nowhere", "no checkpoint at"),
])
@pytest.mark.slow
def test_1_damaged_or_foreign_checkpoints_are_one_clear_line(batch, name, needle):
    assert_clear(batch[name], needle)


@pytest.mark.slow
def test_1_checkpoints_carry_their_format_and_config_and_hold_plain_data(studies):
    from torch_rlmpc.learning.trainer import CHECKPOINT_FORMAT, TrainerConfig, check_checkpoint, load_checkpoint
    from experiments.study.checkpoints import STUDY_FORMAT
    sd = load_checkpoint(os.path.join(studies["sharded"], "checkpoints", "step10", "trainer-1.pt"))
    assert sd["format"] == CHECKPOINT_FORMAT and sd["t"] == 10
    assert set(sd["config"]) == {f.name for f in dataclasses.fields(TrainerConfig)}
    assert sd["config"]["batch_size"] == 5 and sd["config"]["steps"] == 30
    assert sd["study"]["format"] == STUDY_FORMAT and (sd["study"]["shard"], sd["study"]["shards"]) == (1, 2)
    check_checkpoint(sd)
    bad = dict(sd, counters=dict(sd["counters"], rejected_steps=-sd["counters"]["rejected_steps"] - 1))
    with pytest.raises(ValueError, match="rejected_steps"):
        check_checkpoint(bad)
    from .helpers import make_trainer
    tr = make_trainer([("nominal", "rl", 0)], TrainerConfig(steps=3))
    with pytest.raises(TypeError, match="plain data"):
        tr.save_checkpoint(os.path.join(studies["sharded"], "x.pt"), extra={"obj": object()})
    with pytest.raises(ValueError, match="replace"):
        tr.save_checkpoint(os.path.join(studies["sharded"], "x.pt"), extra={"theta": 1})
    assert not os.path.exists(os.path.join(studies["sharded"], "x.pt"))


# ---- 2. summaries always, atomic outputs, one line per OSError -----------------------------------------
def _rows(folder):
    import csv
    with open(os.path.join(folder, "summary.csv")) as fh:
        return list(csv.DictReader(fh))


@pytest.mark.slow
def test_2_a_study_whose_every_run_is_lost_still_writes_its_summaries(batch):
    for key in ("all_lost", "faults"):
        r = batch[key]
        assert r["code"] == 0, r["stderr"]
        out = os.path.join(batch["_paths"]["out"], key)
        rows = _rows(out)
        assert len(rows) == 1
        for name in ("summary.md", "convergence.md", "identification.md", "history.npz", "figures/fig1_baseline.png",
                     "figures/fig2_stage_cost_nominal.png"):
            assert os.path.isfile(os.path.join(out, name)), name
        assert not glob.glob(os.path.join(out, "**", ".tmp-*"), recursive=True)
    assert int(_rows(os.path.join(batch["_paths"]["out"], "all_lost"))[0]["lost_at_step"]) >= 0
    assert int(_rows(os.path.join(batch["_paths"]["out"], "faults"))[0]["solver_failures"]) > 0


def test_2_sensitivity_figure_copes_with_no_data(tmp_path):
    from experiments.sensitivity import figure
    rows = [{"setting": "alpha=1", "strategy": "rl", "scenario": "poor", "final_cost_ma100": float("nan"),
             "final_param_error": float("nan")}]
    figure(str(tmp_path / "s.png"), rows, ["alpha"], "poor")
    figure(str(tmp_path / "t.png"), [], ["alpha"], "poor")
    assert os.path.getsize(tmp_path / "s.png") > 0 and sorted(os.listdir(tmp_path)) == ["s.png", "t.png"]


def _limited(max_bytes):
    """A child whose files may not grow past ``max_bytes`` (a full disk, portably: writes fail with EFBIG)."""
    import resource

    def pre():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (max_bytes, max_bytes))
    return pre


@pytest.mark.skipif(not hasattr(signal, "SIGXFSZ"), reason="needs RLIMIT_FSIZE")
@pytest.mark.parametrize("limit,where", [(10_000, "trainer.pt"), (30_000, ".png")])
@pytest.mark.slow
def test_2_and_5_a_full_disk_is_one_line_naming_the_file_and_leaves_no_temp_file(tmp_path, limit, where):
    out = str(tmp_path / "out")
    proc = cli("compare", *TINY, "--checkpoint-every", "5", "--out", out, preexec_fn=_limited(limit))
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert "File too large" in lines[0] and where in lines[0], lines[0]
    assert not glob.glob(os.path.join(out, "**", ".tmp-*"), recursive=True)
    if where == ".png":     # the summaries came first, and are whole
        assert len(_rows(out)) == 1 and os.path.isfile(os.path.join(out, "summary.md"))


@pytest.mark.parametrize("key,needle", [
    ("proc", "cannot write /proc/no"), ("out_file", "is not a folder"), ("out_under_file", "is a file"),
    ("s_out_file", "is not a folder"), ("s_proc", "cannot write /proc/no"),
])
@pytest.mark.slow
def test_2_unwritable_outputs_are_one_line_naming_the_path(batch, key, needle):
    assert_clear(batch[key], needle)


# ---- 3. consistent study checkpoints, workers that die with their parent ----------------------------------
@pytest.mark.parametrize("key,needle", [
    ("partial", "incomplete checkpoint"), ("mixed", "is at step 10, its manifest says 5"),
    ("altered", "SHA-256 differs"),
])
@pytest.mark.slow
def test_3_partial_mixed_or_altered_checkpoint_sets_are_refused(batch, key, needle):
    assert_clear(batch[key], needle)


@pytest.mark.slow
def test_3_the_newest_complete_step_is_found_and_incomplete_ones_are_skipped(studies, tmp_path):
    from experiments.study.checkpoints import find_step_folder
    root = tmp_path / "checkpoints"
    shutil.copytree(os.path.join(studies["sharded"], "checkpoints"), root)
    os.unlink(root / "step30" / "manifest.json")
    os.unlink(root / "step30" / "trainer-1.pt")
    folder, note = find_step_folder(str(tmp_path))
    assert folder == str(root / "step25") and "step 30" in note and "incomplete" in note
    with pytest.raises(ValueError, match="newest complete one.*step25"):
        find_step_folder(str(root / "step30"))


def _children(pid):
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as fh:
            return [int(k) for k in fh.read().split()]
    except OSError:
        return []


def _alive(pid):
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not os.path.exists(f"/proc/{os.getpid()}/task/{os.getpid()}/children"),
                    reason="needs Linux /proc children lists")
@pytest.mark.slow
def test_3_workers_exit_when_the_parent_is_killed_and_the_resume_is_byte_identical(studies, tmp_path):
    out = str(tmp_path / "killed")
    proc = popen("compare", *[a if a != "30" else "3000" for a in SHARDED], "--out", out)
    deadline = time.time() + 300
    while time.time() < deadline and not glob.glob(os.path.join(out, "checkpoints", "step*", "manifest.json")):
        time.sleep(0.05)
    workers = [k for k in _children(proc.pid) if "spawn_main" in open(f"/proc/{k}/cmdline").read()]
    assert len(workers) == 2, workers
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    t0 = time.time()
    while any(_alive(k) for k in workers) and time.time() - t0 < 15:
        time.sleep(0.1)
    assert not any(_alive(k) for k in workers), "a worker outlived its parent"
    resumed = str(tmp_path / "resumed")
    r = cli("compare", "--resume", out, "--steps", "30", "--out", resumed, "--no-progress")
    assert r.returncode == 0, r.stderr
    assert "newest complete checkpoint" in r.stderr and "resuming to step 30" in r.stderr
    same = lambda d: open(os.path.join(d, "summary.csv"), "rb").read()  # noqa: E731
    assert same(resumed) == same(studies["sharded"])


# ---- 4. honest resume ------------------------------------------------------------------------------
@pytest.mark.slow
def test_4_resume_refuses_flags_that_conflict_with_its_checkpoint(batch):
    assert_clear(batch["conflict"], "--alpha 0.01 (checkpoint: 0.05)", "--strategies rl,svd (checkpoint: rl)")
    assert_clear(batch["conflict_workers"], "--workers 1 (checkpoint: 2")
    assert_clear(batch["conflict_batch"], "--batch-size 4 (checkpoint: 10)")
    assert_clear(batch["steps_before"], "before the checkpoint's step 5")
    assert_clear(batch["into_itself"], "--overwrite would delete")


@pytest.mark.slow
def test_4_resume_without_steps_runs_to_the_checkpoints_own_steps_and_says_so(batch, studies):
    r = batch["no_steps"]
    assert r["code"] == 0, r["stderr"]
    assert "to the checkpoint's own 10 steps" in r["stderr"] and "logging every 5" in r["stderr"]
    out = os.path.join(batch["_paths"]["out"], "no_steps")
    assert open(os.path.join(out, "summary.csv"), "rb").read() == \
        open(os.path.join(studies["single"], "summary.csv"), "rb").read()


# ---- 5. one line, before any work or file -------------------------------------------------------------
@pytest.mark.parametrize("key,needle", [
    ("batch_1e15", "--batch-size 1000000000000000 is too large"), ("seed_neg", "--seed must be >= 0"),
    ("window_1e20", "--guard-window 100000000000000000000 is too large"),
    ("window_big", "--guard-window 100000000000000000000 is too large"), ("seeds_huge", "memory"),
    ("b_device", "--device must be cpu or cuda"), ("b_json", "does not exist"),
    ("b_backends", "--backends must name at least one backend"), ("b_json_dir", "is a folder"),
])
@pytest.mark.slow
def test_5_values_that_crashed_are_one_line_before_any_work(batch, key, needle):
    assert_clear(batch[key], needle)
    assert batch[key]["stdout"] == ""          # the benchmark printed no table: it did no work


# ---- 6. no silently wrong results ----------------------------------------------------------------------
@pytest.mark.slow
def test_6_overwrite_removes_the_old_study_and_refuses_a_folder_no_study_wrote(batch):
    r = batch["overwrite"]
    assert r["code"] == 0, r["stderr"]
    old = batch["_paths"]["old"]
    assert sorted(os.listdir(os.path.join(old, "nominal"))) == ["svd"]     # the old rl run is gone
    assert not os.path.exists(os.path.join(old, "checkpoints"))
    assert [row["strategy"] for row in _rows(old)] == ["svd"]
    assert_clear(batch["overwrite_nonstudy"], "no study wrote")
    assert open(os.path.join(batch["_paths"]["nonstudy"], "precious.txt")).read() == "keep me\n"


@pytest.mark.slow
def test_6_duplicated_grid_values_are_refused_and_booleans_parse_as_booleans(batch):
    assert_clear(batch["grid_dup"], "lists 0.05 twice")
    assert_clear(batch["grid_dup_num"], "lists 0.05 twice")
    assert_clear(batch["grid_twice"], "names alpha twice")
    assert_clear(batch["grid_int"], "invalid integer: '1.5'")
    from experiments.study.cli import bool_value, field_kind

    @dataclasses.dataclass
    class Flags:
        check: bool = True
    kind = field_kind(dataclasses.fields(Flags)[0])
    assert kind("False") is False and kind("true") is True and kind("0") is False and bool_value("yes") is True
    with pytest.raises(Exception, match="invalid boolean"):
        kind("maybe")


# ---- 7. negative numbers and -inf parse ---------------------------------------------------------------------
@pytest.mark.parametrize("argv,low", [
    (["--guard-low", "-inf", "-1.1"], (-float("inf"), -1.1)), (["--guard-low", "-1e3", "-1.1"], (-1e3, -1.1)),
    (["--guard-low=-inf", "-1.1"], (-float("inf"), -1.1)),
])
def test_7_negative_numbers_and_minus_inf_parse(argv, low):
    from experiments.study.checks import fill_guard_box
    from experiments.study.cli import config_from_args
    from experiments.compare import build_parser
    from torch_rlmpc.cases.paper import SAFETY_BOX
    args = build_parser().parse_args(argv + ["--x0", "-0.5", "0.1", "--seed", "0"])
    fill_guard_box(args, SAFETY_BOX)               # the other corner: the plant's own box
    cfg = config_from_args(args)
    assert cfg.guard_low == low and cfg.guard_high == SAFETY_BOX[1] and args.x0 == [-0.5, 0.1]


# ---- 8. smaller ----------------------------------------------------------------------------------------
@pytest.mark.slow
def test_8_smaller_items(batch):
    assert_clear(batch["strategie"], "unknown strategy 'strategie'")
    assert "strategie " not in batch["strategie"]["stderr"].replace("'strategie'", "")
    assert_clear(batch["steps_1e30"], "--steps 1000000000000000019884624838656 is too large")
    assert_clear(batch["s_steps_1e30"], "is too large")
    assert_clear(batch["workers_0"], "--workers must be a positive integer")
    assert_clear(batch["s_workers_0"], "--workers must be a positive integer")
    import re
    for key in ("help_compare", "help_sensitivity"):
        text = " ".join(batch[key]["stdout"].split())
        assert batch[key]["code"] == 0 and "--guard-window" in text, batch[key]
        assert "--guard-restore" not in text                             # removed by the redesign
        assert "(default: 500)" in text                                  # a default is printed ...
        assert not re.search(r"\(default: ([^)]*)\) ?\(default: \1\)", text), key   # ... once
