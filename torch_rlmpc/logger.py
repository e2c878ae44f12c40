"""TensorBoard logging: the only owner of SummaryWriter (one writer per learning run).

Tags are grouped by prefix: ``charts/`` (closed-loop performance), ``counters/`` (solver failures,
rejected steps, rollbacks), ``losses/`` (TD and model errors), ``params/`` (every parameter entry by
name, e.g. ``params/A[0,1]``; the lower triangle of the symmetric S is left out), ``steps/`` (step norms).
"""
from __future__ import annotations

import os
import warnings
from typing import Dict, Iterable, List, Mapping

import numpy as np


class RunLoggers:
    """One ``torch.utils.tensorboard.SummaryWriter`` per run.

    Args:
        logdirs: one directory per run (created if missing).
        problem: the MPC problem (for the parameter names), or None.
    """

    def __init__(self, logdirs: Iterable[str], problem=None):
        from torch.utils.tensorboard import SummaryWriter  # lazy: tensorboard is slow to import
        self.logdirs: List[str] = [str(d) for d in logdirs]
        self.param_tags = []
        if problem is not None:
            labels = problem.param_labels()
            self.param_tags = [(j, f"params/{lab}") for j, lab in enumerate(labels)
                               if not (lab.startswith("S[") and int(lab[2:-1].split(",")[0]) > int(lab[2:-1].split(",")[1]))]
        self.writers = []
        for d in self.logdirs:
            os.makedirs(d, exist_ok=True)
            self.writers.append(SummaryWriter(log_dir=d))

    def scalars(self, step: int, values: Mapping[str, np.ndarray]) -> None:
        """Write ``values[tag][r]`` for every run r at ``step``; NaN entries are skipped.

        All tags of one step go into one event (one Summary with many values), which is about ten
        times cheaper than one ``add_scalar`` call per tag; TensorBoard reads them the same way.
        """
        from tensorboard.compat.proto.summary_pb2 import Summary
        R = len(self.writers)
        tags = list(values)
        table = np.stack([np.asarray(values[t], dtype=np.float64).reshape(R) for t in tags], axis=1)
        finite = np.isfinite(table)
        for r, w in enumerate(self.writers):
            summary = Summary(value=[Summary.Value(tag=t, simple_value=float(table[r, j]))
                                     for j, t in enumerate(tags) if finite[r, j]])
            w._get_file_writer().add_summary(summary, int(step))

    def log(self, step: int, recorder, counters: Mapping[str, np.ndarray], theta: np.ndarray) -> None:
        """The trainer's scalars at ``step``: the newest records, 100-step averages, counters, parameters."""
        last = {k: recorder.last(k)[:, 0] for k in ("stage_cost", "model_residual", "param_error",
                                                     "dq_norm", "df_norm", "step_norm")}
        cost100, td100 = recorder.last("stage_cost", 100), recorder.last("td_abs", 100)
        with np.errstate(invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)   # all-NaN windows (lost runs, no update yet)
            vals: Dict[str, np.ndarray] = {
                "charts/stage_cost": last["stage_cost"], "charts/stage_cost_ma100": cost100.mean(1),
                "charts/param_error": last["param_error"],
                "losses/td_abs_ma100": np.nanmean(td100, 1), "losses/model_residual": last["model_residual"],
                "steps/dq_norm": last["dq_norm"], "steps/df_norm": last["df_norm"], "steps/step_norm": last["step_norm"],
            }
        for k, v in counters.items():
            vals[f"counters/{k}"] = np.asarray(v, dtype=np.float64)
        for j, tag in self.param_tags:
            vals[tag] = theta[:, j]
        self.scalars(step, vals)

    def hparams(self, per_run: List[Mapping[str, object]], metrics: Mapping[str, np.ndarray]) -> None:
        """Hyperparameters of each run (one dict per run) with its final metrics, for the hparams plugin."""
        for r, w in enumerate(self.writers):
            hp = {k: (v if isinstance(v, (int, float, str, bool)) else str(v)) for k, v in per_run[r].items()}
            w.add_hparams(hp, {f"hparams/{k}": float(np.asarray(v).reshape(-1)[r]) for k, v in metrics.items()},
                          run_name=".")

    def image(self, tag: str, image_hwc: np.ndarray, step: int = 0, run: int = 0) -> None:
        """Log an RGB(A) image ``(H, W, C)`` uint8 to one run's writer."""
        self.writers[run].add_image(tag, image_hwc, step, dataformats="HWC")

    def flush(self) -> None:
        for w in self.writers:
            w.flush()

    def close(self) -> None:
        for w in self.writers:
            w.close()
