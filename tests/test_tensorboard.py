"""A tiny study read back the way TensorBoard reads it: its event files through TensorBoard's own
loader (EventAccumulator), and its HPARAMS data through the hparams plugin of a TensorBoard app (the
server's WSGI app, queried in-process, no port): the tags the documentation promises, names, descriptions,
finite values, finals at the last step, the hparams experiment and its filters, readable figures."""
import csv
import math
import os
import re
import subprocess
import sys

import pytest

from tensorboard.backend.event_processing import event_accumulator as ea
from tensorboard.plugins.hparams import metadata as hp_metadata

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STEPS = 30
RUNS = [(sc, st, seed) for sc in ("nominal", "poor") for st in ("rl", "svd") for seed in (0, 1)]


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("tb") / "study")
    r = subprocess.run([sys.executable, "-m", "experiments.compare", "--steps", str(STEPS), "--seeds", "2",
                        "--strategies", "rl,svd", "--no-progress", "--out", out], cwd=ROOT, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    return out


def _acc(path):
    acc = ea.EventAccumulator(path, size_guidance={ea.SCALARS: 0, ea.IMAGES: 0, ea.TENSORS: 0})
    acc.Reload()
    return acc


@pytest.fixture(scope="module")
def runs(study):
    return {run: _acc(os.path.join(study, run[0], run[1], f"seed{run[2]}")) for run in RUNS}


def _readme_tags():
    """The tags named in the set-up page's TensorBoard paragraph (the one that starts 'Each run is')."""
    text = open(os.path.join(ROOT, "docs", "setup.md")).read() + "\n\n"
    para = text[text.index("Each run is `runs/compare-"):]
    para = para[:para.index("\n\n")]
    return re.findall(r"`((?:charts|counters|losses|params|steps|hparams)/[^`]+)`", para)


@pytest.mark.slow
def test_every_tag_the_readme_promises_is_in_every_run(runs):
    promised = _readme_tags()
    assert len(promised) >= 12, promised          # the paragraph was found and lists the tags
    for run, acc in runs.items():
        tags = set(acc.Tags()["scalars"])
        assert set(promised) <= tags, (run, sorted(set(promised) - tags))


@pytest.mark.slow
def test_parameters_are_named_by_entry_without_the_lower_triangle_of_S(runs):
    from torch_rlmpc.cases.paper import PROBLEM
    labels = PROBLEM.param_labels()
    for acc in runs.values():
        params = {t[len("params/"):] for t in acc.Tags()["scalars"] if t.startswith("params/")}
        lower = {lab for lab in params if lab.startswith("S[") and int(lab[2]) > int(lab[4])}
        assert not lower, lower
        assert params == {lab for lab in labels if not (lab.startswith("S[") and int(lab[2]) > int(lab[4]))}
        assert {"A[0,1]", "S[0,1]", "b[0]"} <= params


@pytest.mark.slow
def test_every_scalar_is_finite_and_every_tag_has_a_description(runs):
    for run, acc in runs.items():
        for tag in acc.Tags()["scalars"]:
            events = acc.Scalars(tag)
            assert events and all(math.isfinite(e.value) for e in events), (run, tag)
            assert acc.SummaryMetadata(tag).summary_description.strip(), (run, tag)


@pytest.mark.slow
def test_finals_are_logged_once_at_the_last_step_with_the_summary_values(study, runs):
    with open(os.path.join(study, "summary.csv")) as fh:
        rows = {(r["scenario"], r["strategy"], int(r["seed"])): r for r in csv.DictReader(fh)}
    for run, acc in runs.items():
        for key in ("final_cost_ma100", "final_param_error", "final_td_ma100"):
            events = acc.Scalars(f"hparams/{key}")
            assert [e.step for e in events] == [STEPS], (run, key)
            assert events[0].value == pytest.approx(float(rows[run][key]), rel=1e-6)
        assert acc.Scalars("charts/stage_cost")[-1].step == STEPS


@pytest.mark.slow
def test_each_session_start_carries_scenario_strategy_and_seed(runs):
    for (sc, st, seed), acc in runs.items():
        content = acc.PluginTagToContent(hp_metadata.PLUGIN_NAME)
        assert set(content) == {hp_metadata.SESSION_START_INFO_TAG, hp_metadata.SESSION_END_INFO_TAG}
        hp = hp_metadata.parse_session_start_info_plugin_data(content[hp_metadata.SESSION_START_INFO_TAG]).hparams
        assert (hp["scenario"].string_value, hp["strategy"].string_value, hp["seed"].number_value) == (sc, st, seed)
        assert hp["problem"].string_value == "paper" and hp["alpha"].number_value > 0


@pytest.fixture(scope="module")
def tensorboard_app(study):
    """TensorBoard's own WSGI app over the study (the server's plugins and data provider)."""
    from tensorboard import default, program
    from tensorboard.backend import application
    from tensorboard.backend.event_processing import data_provider, plugin_event_multiplexer
    from werkzeug.test import Client
    tb = program.TensorBoard(plugins=default.get_plugins())
    tb.configure(logdir=study, load_fast="false")
    mux = plugin_event_multiplexer.EventMultiplexer()
    mux.AddRunsFromDirectory(study)
    mux.Reload()
    app = application.TensorBoardWSGIApp(tb.flags, tb.plugin_loaders, data_provider.MultiplexerDataProvider(mux, study),
                                         tb.assets_zip_provider, mux)
    return Client(app)


@pytest.mark.slow
def test_hparams_tab_lists_scenario_seed_strategy_first_with_discrete_domains(tensorboard_app):
    exp = tensorboard_app.post("/data/plugin/hparams/experiment", json={"experimentName": ""}).get_json()
    infos = exp["hparamInfos"]
    assert [h["name"] for h in infos[:3]] == ["scenario", "seed", "strategy"]   # the table shows the first five
    by = {h["name"]: h for h in infos}
    assert sorted(by["scenario"]["domainDiscrete"]) == ["nominal", "poor"]
    assert sorted(by["strategy"]["domainDiscrete"]) == ["rl", "svd"]
    assert sorted(by["seed"]["domainDiscrete"]) == [0, 1]
    assert all(by[k]["differs"] for k in ("scenario", "seed", "strategy"))
    assert not any(h.get("differs") for h in infos[3:])
    assert {"alpha", "lambda_q", "batch_size", "problem"} <= set(by)
    assert [m["name"]["tag"] for m in exp["metricInfos"]] == [
        "hparams/final_cost_ma100", "hparams/final_param_error", "hparams/final_td_ma100"]
    assert all(m["displayName"] and m["description"] for m in exp["metricInfos"])


@pytest.mark.slow
def test_hparams_sessions_filter_by_value(tensorboard_app):
    def groups(*cols):
        body = {"experimentName": "", "allowedStatuses": ["STATUS_UNKNOWN", "STATUS_SUCCESS", "STATUS_FAILURE",
                                                          "STATUS_RUNNING"],
                "colParams": list(cols), "startIndex": 0, "sliceSize": 100}
        return tensorboard_app.post("/data/plugin/hparams/session_groups", json=body).get_json()["sessionGroups"]
    assert len(groups()) == len(RUNS)
    svd1 = groups({"hparam": "strategy", "filterDiscrete": ["svd"]}, {"hparam": "seed", "filterDiscrete": [1]})
    assert sorted(g["name"] for g in svd1) == ["nominal/svd/seed1", "poor/svd/seed1"]
    poor = groups({"hparam": "scenario", "filterDiscrete": ["poor"]})
    assert sorted(g["name"] for g in poor) == sorted(f"poor/{st}/seed{k}" for _, st, k in RUNS[:4])
    metrics = {m["name"]["tag"]: m for m in svd1[0]["metricValues"]}
    assert metrics["hparams/final_cost_ma100"]["trainingStep"] == STEPS


@pytest.mark.slow
def test_the_figures_run_holds_the_six_figures_and_the_profiles_readably_wide_with_descriptions(study):
    acc = _acc(os.path.join(study, "figures"))
    tags = acc.Tags()["images"]
    assert len(tags) == 7 and sum(t.startswith("figures/fig") for t in tags) == 6
    assert "figures/performance_profiles" in tags
    for tag in tags:
        (img,) = acc.Images(tag)
        assert img.width >= 1000 and img.step == STEPS, (tag, img.width)
        assert acc.SummaryMetadata(tag).summary_description.strip(), tag


@pytest.mark.slow
def test_one_aggregate_run_per_scenario_and_strategy_with_its_margin_layout(study):
    from experiments.study.aggregate import TAGS
    agg = os.path.join(study, "aggregate")
    found = sorted(os.path.join(sc, st) for sc in os.listdir(agg) for st in os.listdir(os.path.join(agg, sc)))
    assert found == sorted({os.path.join(sc, st) for sc, st, _ in RUNS})
    for cell in found:
        acc = _acc(os.path.join(agg, cell))
        assert set(acc.Tags()["scalars"]) == set(TAGS), cell
        for tag in TAGS:
            events = acc.Scalars(tag)
            assert events[-1].step == STEPS and all(math.isfinite(e.value) for e in events), (cell, tag)
            assert acc.SummaryMetadata(tag).summary_description.strip(), tag
        mean, lo, hi = (acc.Scalars(f"aggregate/cost_ma100_{k}")[-1].value for k in ("mean", "q10", "q90"))
        assert lo <= mean <= hi, cell                # the mean of 2 seeds lies between their 10/90% quantiles
