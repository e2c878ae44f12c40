"""TensorBoard logging: the only owner of SummaryWriter (one writer per learning run).

Tags are grouped by prefix: ``charts/`` (closed-loop performance, solver failures), ``losses/``
(TD and model errors), ``params/`` (parameter error and every parameter entry), ``steps/`` (step norms).
"""
from __future__ import annotations

import os
from typing import Iterable, List, Mapping

import numpy as np


class RunLoggers:
    """One ``torch.utils.tensorboard.SummaryWriter`` per run.

    Args:
        logdirs: one directory per run (created if missing).
    """

    def __init__(self, logdirs: Iterable[str]):
        from torch.utils.tensorboard import SummaryWriter  # lazy: tensorboard is slow to import
        self.logdirs: List[str] = [str(d) for d in logdirs]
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
