"""Named presets: a problem and its initial-model scenarios, registered by the case modules.

A case module (:mod:`torch_rlmpc.cases.paper`) calls :func:`register` when it is imported, and the
package's ``__init__`` imports the cases, so the registry is filled once ``torch_rlmpc`` is imported.
The layer (:class:`~torch_rlmpc.mpc.ParametricMPC`) looks a preset up by name here instead of
importing a case module (which would be an upward arrow in the layering).
"""
from __future__ import annotations

from typing import Dict, Mapping, Tuple

import numpy as np

from torch_rlmpc.problem import LinearMPCProblem

Scenarios = Mapping[str, Mapping[str, np.ndarray]]

PRESETS: Dict[str, Tuple[LinearMPCProblem, Scenarios]] = {}
"""name -> (problem, scenarios): scenario name -> initial parameters by name."""


def register(name: str, problem: LinearMPCProblem, scenarios: Scenarios) -> None:
    """Register (or replace) the preset ``name``: its problem and its scenarios (held, not copied)."""
    if not isinstance(problem, LinearMPCProblem):
        raise TypeError(f"problem must be a LinearMPCProblem, got {type(problem).__name__}")
    PRESETS[name] = (problem, scenarios)


def get(name: str) -> Tuple[LinearMPCProblem, Scenarios]:
    """(problem, scenarios) of the preset ``name``; LookupError listing the registered names."""
    try:
        return PRESETS[name]
    except KeyError:
        raise LookupError(f"no preset {name!r}; registered presets: {sorted(PRESETS)} "
                          f"(the case modules register theirs when torch_rlmpc is imported)") from None


def initial_model(name: str, scenario: str) -> Dict[str, np.ndarray]:
    """The initial parameters of a scenario of the preset ``name`` (copies); ValueError listing the
    valid scenario names."""
    _, scenarios = get(name)
    try:
        return {k: np.array(v, copy=True) for k, v in scenarios[scenario].items()}
    except (KeyError, TypeError):
        raise ValueError(f"unknown scenario {scenario!r}; valid scenarios: {sorted(scenarios)}") from None
