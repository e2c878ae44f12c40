"""experiments/sqp_speed.py --quick: the SQP and IPOPT solve the same problem (values, first inputs),
every solve succeeds, the JSON holds every key and the table every row. No timing is asserted
(the quick sizes mean nothing); about 10 s."""
import json
import math

import pytest

pytest.importorskip("casadi")

from experiments import sqp_speed  # noqa: E402  (needs casadi)
from torch_rlmpc.learning.trainer import TrainerConfig  # noqa: E402


def _timing(d):
    assert set(d) == {"min", "median"} and 0 < d["min"] <= d["median"] < math.inf, d


def test_quick_run_agrees_with_ipopt_and_reports_every_number(tmp_path, capsys):
    path = tmp_path / "speed.json"
    assert sqp_speed.main(["--quick", "--json", str(path)]) == 0
    out = json.loads(path.read_text())
    assert set(sqp_speed.REQUIRED_KEYS) <= set(out)
    su, ag = out["setup"], out["agreement"]
    B = su["batch"]
    assert su["quick"] is True and B == sqp_speed.QUICK["batch"]
    assert su["bound_active"] >= B // 2                   # the angle bound binds on most states
    # the same problem: the SQP at tol 1e-10 and IPOPT at 1e-10 (a wrong sign in either model: ~1e-1)
    for mode in ("cold", "warm"):
        assert ag[f"max_abs_dv_{mode}"] <= 1e-6 and ag[f"max_abs_du0_{mode}"] <= 1e-5, ag
        for who in ("sqp", "ipopt"):
            r = out[who]
            assert r["ok"][mode] == B, (who, mode, r["ok"])
            assert 1 <= r["iterations"][mode] < 50
            _timing(r["batch1_ms"][mode])
            _timing(r["batch_ms_per_sample"][mode])
        assert out["sqp"]["iterations"][mode] < out["ipopt"]["iterations"][mode]   # counts do not depend on load
    assert out["sqp"]["iterations"]["warm"] < out["sqp"]["iterations"]["cold"]
    cfg = TrainerConfig()
    assert [lr["runs"] for lr in out["learning"]] == list(sqp_speed.QUICK["runs"])
    for lr in out["learning"]:
        assert lr["ipopt_solves_per_step"] == lr["runs"] * (1 + 2 * cfg.batch_size / cfg.update_every)
        _timing(lr["sqp_ms_per_step"])
        _timing(lr["ipopt_ms_per_step"])
    text = capsys.readouterr().out
    assert text == sqp_speed.table(out) + "\n"
    for row in ("iterations per solve, cold", "ms per solve, batch 1", f"ms per sample, batch {B}",
                "ms per learning step, R = 1 ", "max \\|V_sqp - V_ipopt\\|"):
        assert row in text, row


def test_bad_reps_is_one_line_before_any_work(capsys):
    with pytest.raises(SystemExit) as exc:
        sqp_speed.main(["--reps", "0"])
    assert exc.value.code == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.startswith("experiments.sqp_speed: error: --reps")
