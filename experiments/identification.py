"""What a finished linear study's data let its models learn: each run's final model beside the
least-squares fit of its own PEM window.

    python -m experiments.identification runs/compare     # writes runs/compare/identification.md, prints it

(a study of a linear case writes the same file itself; this recomputes it for any finished study).

The study's history (states and actions) is replayed into the window its learning used (every
transition, exponentially forgotten with the study's ``--pem-memory``; a lost run's up to its
loss), and at the last step every run gets:

- **model error**: ``||theta_model - true||``, the study's ``final_param_error``;
- **fit error**: the error of the window's least-squares fit
  (:meth:`torch_rlmpc.learning.pem.PEMWindow.least_squares`), what any identification could reach
  with the data the run collected;
- **model - fit**: the distance of the model from that fit, what the strategy's steps (RL's moves of
  the model, SYSID's lag) left between them;
- **information**: the smallest eigenvalue of the window's regressor Gram ``G`` (``z = (s, a, 1)``):
  how well its data determine the model's worst-determined direction.

So a strategy whose parameter error rises can be told apart: data that determine the model less
(fit error up, information down: a closed loop that keeps the plant closer to its operating point
excites less), or a model that strays from its data (model - fit up). Per scenario and strategy the
table gives means with 95% t-intervals over its runs, and the information's median. For linear
cases only (the paper's, the point mass): a nonlinear model's PEM is not one least-squares problem.
"""
from __future__ import annotations

import json
import os
import sys
from typing import Optional, Sequence, Tuple

from experiments.cases import get_case
from experiments.claims import read_study
from experiments.study.cli import HelpFormatter, Parser, fail
from experiments.study.identification import COMMAND as PROG, identification_markdown
from experiments.study.outdir import MARKER, write_table
from torch_rlmpc import TrainerConfig


def study_settings(folder: str) -> Tuple[str, float]:
    """The case name and ``pem_memory`` a study in ``folder`` ran with, read from its ``study.json``
    (its command line); the defaults where the line does not say (``paper``, TrainerConfig's)."""
    from experiments.compare import build_parser
    problem, memory = "paper", TrainerConfig().pem_memory
    try:
        with open(os.path.join(folder, MARKER), encoding="utf-8") as fh:
            argv = json.load(fh).get("argv", [])
        args, _ = build_parser().parse_known_args([str(a) for a in argv])
        problem, memory = args.problem, float(args.pem_memory)
    except (OSError, ValueError, TypeError, AttributeError, SystemExit):
        pass
    return problem, memory


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = Parser(prog=PROG, description=__doc__.splitlines()[0], formatter_class=HelpFormatter)
    parser.add_argument("study", help="a finished study folder of experiments.compare (with history.npz)")
    parser.add_argument("--out", default=None, help="where to write the table (default: <study>/identification.md)")
    parser.add_argument("--problem", default=None, help="the study's case (default: the one its study.json names)")
    parser.add_argument("--pem-memory", type=float, default=None,
                        help="the study's PEM memory (default: the one its study.json names)")
    args = parser.parse_args(argv)
    name, memory = study_settings(args.study)
    name = args.problem or name
    memory = args.pem_memory if args.pem_memory is not None else memory
    try:
        case = get_case(name)
        if case.make_mpc is not None:
            raise ValueError(f"the {name} case's model is not linear in (s, a, 1): this table is for linear cases")
        if not memory >= 1:
            raise ValueError(f"--pem-memory must be >= 1 transition, got {memory!r}")
        runs, history = read_study(args.study)
        if history.theta.shape[-1] != case.problem.num_params:
            raise ValueError(f"the study's runs have {history.theta.shape[-1]} parameters, the {name} case's MPC "
                             f"{case.problem.num_params}: give its case with --problem")
        text = identification_markdown(runs, history, case, memory)
    except ValueError as exc:
        fail(PROG, str(exc))
    return write_table(PROG, args.out or os.path.join(args.study, "identification.md"), text)


if __name__ == "__main__":
    sys.exit(main())
