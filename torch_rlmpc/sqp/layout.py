"""The flat parameter vector theta of an MPC whose model is a module: the cost part and the model part.

theta ``(p,)`` is, in order::

    V0 (1,), f (nx+nu,), S (nx, nx), <the model's parameters, named_parameters() order>, x_lb (nx,), x_ub (nx,)

the linear MPC's order (:data:`torch_rlmpc.problem.PARAM_NAMES`) with the model in the place of
``A, B, b``: with :class:`~torch_rlmpc.sqp.models.LinearModel` the two thetas are the same vector.
The cost part does not depend on the dynamics; it reads the fixed data (costs, bounds, horizon)
from the :class:`~torch_rlmpc.problem.LinearMPCProblem`, whose own ``A, B, b`` entries go unused.
"""
from __future__ import annotations

from typing import Dict, List, Tuple

import numpy as np
from torch import Tensor

from torch_rlmpc.problem import LinearMPCProblem
from torch_rlmpc.sqp.models import ModelFunction

COST_NAMES = ("V0", "f", "S", "x_lb", "x_ub")
"""The cost parameters (the part of theta that does not depend on the dynamics)."""

MODEL_PREFIX = "model."
"""The names of the model's parameters in the layout: ``"model." + name``."""


class ThetaLayout:
    """Names, shapes and slices of theta for a problem and a model.

    Args:
        problem: the fixed data (sizes, costs, bounds).
        model: the model as a :class:`~torch_rlmpc.sqp.models.ModelFunction`.
    """

    def __init__(self, problem: LinearMPCProblem, model: ModelFunction):
        nx, nu = problem.nx, problem.nu
        self.problem, self.model = problem, model
        shapes: List[Tuple[str, Tuple[int, ...]]] = [("V0", (1,)), ("f", (nx + nu,)), ("S", (nx, nx))]
        shapes += [(MODEL_PREFIX + n, s) for n, s in zip(model.names, model.shapes)]
        shapes += [("x_lb", (nx,)), ("x_ub", (nx,))]
        self.shapes: Dict[str, Tuple[int, ...]] = dict(shapes)
        self.slices: Dict[str, slice] = {}
        start = 0
        for name, shape in shapes:
            size = int(np.prod(shape))
            self.slices[name] = slice(start, start + size)
            start += size
        self.num_params = start
        m0 = self.slices["S"].stop
        self.model_slice = slice(m0, m0 + model.num_params)
        """The slice of theta holding the model's parameters."""

    def labels(self) -> List[str]:
        """A readable name per entry of theta, e.g. ``S[0,1]``, ``model.gain[0]``: ``p`` strings."""
        out = []
        for name, shape in self.shapes.items():
            for idx in np.ndindex(*shape) if shape else [()]:
                out.append(f"{name}[{','.join(str(i) for i in idx)}]")
        return out

    def cost(self, theta: Tensor) -> Dict[str, Tensor]:
        """The cost parameters of ``theta (n, p)``: ``V0 (n,)``, ``fx (n, nx)``, ``fu (n, nu)``,
        ``S (n, nx, nx)``, ``x_lb (n, nx)``, ``x_ub (n, nx)``, and ``S_sym (n, nx, nx)``, S's symmetric part
        ``(S + S') / 2`` (the terminal cost's matrix, made once per call here, read by every term of J)."""
        nx, n = self.problem.nx, theta.shape[0]
        sl = self.slices
        f = theta[:, sl["f"]]
        S = theta[:, sl["S"]].reshape(n, nx, nx)
        return {"V0": theta[:, sl["V0"]][:, 0], "fx": f[:, :nx], "fu": f[:, nx:], "S": S,
                "S_sym": 0.5 * (S + S.mT), "x_lb": theta[:, sl["x_lb"]], "x_ub": theta[:, sl["x_ub"]]}

    def model_params(self, theta: Tensor) -> Tensor:
        """The model part of ``theta (n, p)``: ``(n, pm)``."""
        return theta[:, self.model_slice]
