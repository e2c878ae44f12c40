"""Each run's final model beside the least-squares fit of its own PEM window: the rows and the
table of ``identification.md`` (what they mean: :mod:`experiments.identification`, its command line)."""
from __future__ import annotations

from typing import Dict, List, Sequence, Tuple

import numpy as np
import torch

from experiments.study.stats import mean_ci95
from torch_rlmpc.learning.history import History
from torch_rlmpc.learning.pem import PEMWindow
from torch_rlmpc.validation import check_true_model

COMMAND = "python -m experiments.identification"


def identification_rows(runs: Sequence[Tuple[str, str, int]], history: History, problem, true_model,
                        memory: float) -> List[Dict[str, object]]:
    """One dict per run: scenario, strategy, seed, ``model_error``, ``fit_error``, ``model_fit``
    (see the module doc) and ``information``, from the history's ``states (R, T + 1, nx)``,
    ``actions (R, T, nu)``, ``terminated_at (R,)`` and final ``theta (R, p)``; ``problem`` the
    study's :class:`~torch_rlmpc.problem.LinearMPCProblem`, ``true_model`` its ``(A, B, b)``."""
    S = torch.from_numpy(np.asarray(history.states, dtype=np.float64))
    U = torch.from_numpy(np.asarray(history.actions, dtype=np.float64))
    theta = torch.from_numpy(np.asarray(history.theta, dtype=np.float64))
    R, T = U.shape[0], U.shape[1]
    term = torch.from_numpy(np.asarray(history.terminated_at, dtype=np.int64))
    window = PEMWindow(R, problem, memory)
    for t in range(T):
        window.add(S[:, t], U[:, t], S[:, t + 1], (term < 0) | (t < term))   # as the trainer added them
    truth = check_true_model(true_model, problem.nx, problem.nu)
    ms = problem.model_slice
    fit = window.least_squares(theta)[:, ms]
    model = theta[:, ms]
    errors = (torch.linalg.norm(model - truth, dim=-1), torch.linalg.norm(fit - truth, dim=-1),
              torch.linalg.norm(model - fit, dim=-1), window.information())
    return [{"scenario": sc, "strategy": st, "seed": sd, "model_error": float(errors[0][i]),
             "fit_error": float(errors[1][i]), "model_fit": float(errors[2][i]), "information": float(errors[3][i])}
            for i, (sc, st, sd) in enumerate(runs)]


def identification_table(rows: Sequence[Dict[str, object]]) -> str:
    """The markdown table of :func:`identification_rows`, one line per scenario and strategy (in the
    order they first appear)."""
    groups: Dict[Tuple[str, str], List[Dict[str, object]]] = {}
    for r in rows:
        groups.setdefault((r["scenario"], r["strategy"]), []).append(r)

    def cell(values) -> str:
        m, h = mean_ci95(values)
        return f"{m:.3g}" + ("" if not np.isfinite(h) else f" ± {h:.2g}")

    out = ["| scenario | strategy | runs | model error | fit error (the data's best) | model - fit | "
           "information (median) |", "|---|---|---|---|---|---|---|"]
    for (sc, st), rs in groups.items():
        cells = [sc, st, str(len(rs))] + [cell([r[k] for r in rs]) for k in ("model_error", "fit_error", "model_fit")]
        cells.append(f"{float(np.median([r['information'] for r in rs])):.3g}")
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def identification_markdown(runs: Sequence[Tuple[str, str, int]], history: History, case, memory: float) -> str:
    """The text of ``identification.md`` for a finished study of the linear ``case`` (a
    :class:`~experiments.cases.CaseStudy`) whose learning used PEM memory ``memory``."""
    rows = identification_rows(runs, history, case.problem, case.true_model, memory)
    return (f"Identification at the end of each run (the {case.name} case, PEM memory {memory:g}; means ± 95% CI "
            f"over runs; see `{COMMAND}`):\n\n" + identification_table(rows))


