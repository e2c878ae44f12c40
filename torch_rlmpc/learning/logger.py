"""TensorBoard logging: the only owner of SummaryWriter (one writer per learning run).

Tags are grouped by prefix: ``charts/`` (closed-loop performance), ``counters/`` (solver failures,
rejected steps, rollbacks), ``losses/`` (TD and model errors), ``params/`` (every parameter entry by
name, e.g. ``params/A[0,1]``; the lower triangle of the symmetric S is left out), ``steps/`` (step norms),
``hparams/`` (each run's finals, at its last step). Every tag carries a description. A run's
hyperparameters go into its hparams session; a study writes one hparams experiment for all its runs
(:meth:`RunLoggers.experiment`).
"""
from __future__ import annotations

import os
import warnings
from typing import Dict, Iterable, List, Mapping, Optional

import numpy as np


DESCRIPTIONS = {
    "charts/stage_cost": "stage cost of the step (the plant's baseline cost, violation term included)",
    "charts/stage_cost_ma100": "headline: mean stage cost of the last 100 steps",
    "charts/param_error": "headline: norm of the model parameters [A, B, b] minus the true model (when known)",
    "losses/td_abs_ma100": "mean |TD error| of the newest transition over the last 100 steps with an update",
    "losses/model_residual": "RMS one-step prediction error of the model over the update's batch",
    "steps/dq_norm": "norm of the RL Gauss-Newton step dQ (computed for every strategy, applied as each strategy says)",
    "steps/df_norm": "norm of the PEM Gauss-Newton step df (computed for every strategy; the rl strategy never applies it)",
    "steps/step_norm": "norm of the parameter step actually applied (after the trust regions; 0 without an update)",
    "steps/model_fraction": "fraction of the model part of the step that the data-consistency safeguard kept (1: all)",
    "counters/solver_failures": "solves that were not OK so far (their update was skipped)",
    "counters/rejected_steps": "updates rejected so far (non-finite step or result)",
    "counters/rollbacks": "safety rollbacks so far (state left the safety box, or the cost blew up)",
    "counters/box_fallbacks": "bounded steps whose box QP did not settle and took the clamp to the bounds instead",
    "hparams/final_cost_ma100": "the run's mean stage cost over its last 100 steps (a metric column of the HPARAMS tab)",
    "hparams/final_param_error": "the run's parameter error at its last step (a metric column of the HPARAMS tab)",
    "hparams/final_td_ma100": "the run's mean |TD error| over its last 100 steps (a metric column of the HPARAMS tab)",
}


FINAL_METRICS = {"hparams/final_cost_ma100": "final cost (ma100)", "hparams/final_param_error": "final param error",
                 "hparams/final_td_ma100": "final |TD| (ma100)"}
"""The metric columns of the HPARAMS tab: tag -> column title."""


class RunLoggers:
    """One ``torch.utils.tensorboard.SummaryWriter`` per run.

    Args:
        logdirs: one directory per run (created if missing).
        problem: the MPC problem (for the parameter names), or None.
        descriptions: descriptions of tags of the caller's own (tag -> text), beside :data:`DESCRIPTIONS`.
    """

    def __init__(self, logdirs: Iterable[str], problem=None, descriptions: Optional[Mapping[str, str]] = None):
        from torch.utils.tensorboard import SummaryWriter  # lazy: tensorboard is slow to import
        self.logdirs: List[str] = [str(d) for d in logdirs]
        self.param_tags = []
        if problem is not None:
            labels = problem.param_labels()
            self.param_tags = [(j, f"params/{lab}") for j, lab in enumerate(labels)
                               if not (lab.startswith("S[") and int(lab[2:-1].split(",")[0]) > int(lab[2:-1].split(",")[1]))]
        self._described = set()
        self.descriptions = {**DESCRIPTIONS, **dict(descriptions or {})}
        self.writers = []
        for d in self.logdirs:
            os.makedirs(d, exist_ok=True)
            self.writers.append(SummaryWriter(log_dir=d))

    def scalars(self, step: int, values: Mapping[str, np.ndarray]) -> None:
        """Write ``values[tag][r]`` for every run r at ``step``; NaN entries are skipped.

        All tags of one step go into one event (one Summary with many values), which is about ten
        times cheaper than one ``add_scalar`` call per tag; TensorBoard reads them the same way.
        """
        from tensorboard.compat.proto.summary_pb2 import Summary, SummaryMetadata
        R = len(self.writers)
        tags = list(values)
        table = np.stack([np.asarray(values[t], dtype=np.float64).reshape(R) for t in tags], axis=1)
        finite = np.isfinite(table)
        for r, w in enumerate(self.writers):
            vals = []
            for j, t in enumerate(tags):
                if not finite[r, j]:
                    continue
                v = Summary.Value(tag=t, simple_value=float(table[r, j]))
                if (r, t) not in self._described:   # the first event of a tag carries its description
                    self._described.add((r, t))
                    v.metadata.CopyFrom(SummaryMetadata(
                        plugin_data=SummaryMetadata.PluginData(plugin_name="scalars"),
                        summary_description=self.descriptions.get(t, _param_description(t))))
                vals.append(v)
            w._get_file_writer().add_summary(Summary(value=vals), int(step))

    def log(self, step: int, recorder, counters: Mapping[str, np.ndarray], theta: np.ndarray) -> None:
        """The trainer's scalars at ``step``: the newest records, 100-step averages, counters, parameters."""
        last = {k: recorder.last(k)[:, 0] for k in ("stage_cost", "model_residual", "param_error",
                                                     "dq_norm", "df_norm", "step_norm", "model_fraction")}
        cost100, td100 = recorder.last("stage_cost", 100), recorder.last("td_abs", 100)
        with np.errstate(invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)   # all-NaN windows (lost runs, no update yet)
            vals: Dict[str, np.ndarray] = {
                "charts/stage_cost": last["stage_cost"], "charts/stage_cost_ma100": cost100.mean(1),
                "charts/param_error": last["param_error"],
                "losses/td_abs_ma100": np.nanmean(td100, 1), "losses/model_residual": last["model_residual"],
                "steps/dq_norm": last["dq_norm"], "steps/df_norm": last["df_norm"], "steps/step_norm": last["step_norm"],
                "steps/model_fraction": last["model_fraction"],
            }
        for k, v in counters.items():
            vals[f"counters/{k}"] = np.asarray(v, dtype=np.float64)
        for j, tag in self.param_tags:
            vals[tag] = theta[:, j]
        self.scalars(step, vals)

    def hparams(self, per_run: List[Mapping[str, object]], metrics: Mapping[str, np.ndarray], step: int = 0) -> None:
        """Hyperparameters of each run (one dict per run) with its final metrics (logged at ``step``,
        the last step), for the hparams plugin.

        Only each run's session start and end are written, not torch's per-run experiment summary
        (which made TensorBoard show the first five hyperparameters by name, identical in every run):
        the study writes one experiment for all its runs with :meth:`experiment`.
        """
        from torch.utils.tensorboard.summary import hparams as hparams_summary
        for r, w in enumerate(self.writers):
            hp = {k: _primitive(v) for k, v in per_run[r].items()}
            final = {f"hparams/{k}": float(np.asarray(v).reshape(-1)[r]) for k, v in metrics.items()}
            _, ssi, sei = hparams_summary(hp, final)
            fw = w._get_file_writer()
            fw.add_summary(ssi)
            fw.add_summary(sei)
        # the finals as scalars too (at the last step, with their descriptions; NaN ones left out)
        self.scalars(step, {f"hparams/{k}": np.asarray(v, dtype=np.float64).reshape(-1) for k, v in metrics.items()})

    def experiment(self, per_run: List[Mapping[str, object]], discrete: Iterable[str] = ("seed",), run: int = 0) -> None:
        """One hparams experiment summary (into run ``run``) for the sessions of ``per_run`` (one dict
        per learning run, as given to :meth:`hparams`): every hyperparameter with its domain (strings,
        booleans and the ``discrete`` names as their list of values, other numbers as an interval;
        ``differs`` where the runs disagree) and the FINAL_METRICS as the only metric columns.

        TensorBoard then shows and filters scenario, strategy and seed by value, lists the
        hyperparameters that differ first, and shows the final metrics rather than every scalar tag.
        """
        from tensorboard.compat.proto.summary_pb2 import Summary, SummaryMetadata
        from tensorboard.plugins.hparams import api_pb2, metadata, plugin_data_pb2
        names = sorted({k for hp in per_run for k in hp})
        infos = []
        for name in names:
            vals = [_primitive(hp[name]) for hp in per_run if name in hp]
            distinct = sorted(set(vals), key=lambda v: (str(type(v)), v))
            kinds = {type(v) for v in vals}
            info = api_pb2.HParamInfo(name=name, differs=len(distinct) > 1)
            if kinds == {bool}:
                info.type = api_pb2.DATA_TYPE_BOOL
                info.domain_discrete.extend(distinct)
            elif kinds <= {int, float} and name in discrete:
                info.type = api_pb2.DATA_TYPE_FLOAT64
                info.domain_discrete.extend([float(v) for v in distinct])
            elif kinds <= {int, float}:
                info.type = api_pb2.DATA_TYPE_FLOAT64
                info.domain_interval.min_value, info.domain_interval.max_value = float(min(vals)), float(max(vals))
            else:
                info.type = api_pb2.DATA_TYPE_STRING
                info.domain_discrete.extend(sorted({str(v) for v in vals}))
            infos.append(info)
        metrics = [api_pb2.MetricInfo(name=api_pb2.MetricName(tag=tag), display_name=title,
                                      description=DESCRIPTIONS.get(tag, "")) for tag, title in FINAL_METRICS.items()]
        content = plugin_data_pb2.HParamsPluginData(version=metadata.PLUGIN_DATA_VERSION, experiment=api_pb2.Experiment(
            hparam_infos=infos, metric_infos=metrics)).SerializeToString()
        md = SummaryMetadata(plugin_data=SummaryMetadata.PluginData(plugin_name=metadata.PLUGIN_NAME, content=content))
        self.writers[run]._get_file_writer().add_summary(Summary(value=[Summary.Value(tag=metadata.EXPERIMENT_TAG,
                                                                                      metadata=md)]))

    def image(self, tag: str, image_hwc: np.ndarray, step: int = 0, run: int = 0, description: str = "") -> None:
        """Log an RGB(A) image ``(H, W, C)`` uint8 to one run's writer, with its description."""
        from torch.utils.tensorboard.summary import image as image_summary
        summary = image_summary(tag, image_hwc, dataformats="HWC")
        summary.value[0].metadata.summary_description = description
        self.writers[run]._get_file_writer().add_summary(summary, int(step))

    def custom_scalars(self, layout: Mapping[str, Mapping[str, list]], run: int = 0) -> None:
        """A Custom Scalars layout (``{category: {chart: ["Margin", [value, low, high]] or ["Multiline",
        [tags]]}}``, as ``SummaryWriter.add_custom_scalars``) written into one run's event file."""
        self.writers[run].add_custom_scalars(dict(layout))

    def flush(self) -> None:
        for w in self.writers:
            w.flush()

    def close(self) -> None:
        for w in self.writers:
            w.close()


def _primitive(v):
    """A hyperparameter value as TensorBoard stores it: a number, string or boolean (else its str)."""
    if isinstance(v, (bool, str)):
        return v
    if isinstance(v, (int, float, np.integer, np.floating)):
        return v.item() if isinstance(v, np.generic) else v
    return str(v)


def _param_description(tag: str) -> str:
    if tag.startswith("params/"):
        return f"the learned parameter entry {tag[len('params/'):]} (theta's layout: V0, f, S, A, B, b, x_lb, x_ub)"
    if tag.startswith("hparams/final_"):
        return "a run's final value, also shown in the HPARAMS tab"
    return ""
