"""The test session's settings: one torch thread, and the quick tier's fewer property examples.

The slow tier is marked on the tests themselves (``@pytest.mark.slow``, or ``pytestmark`` for a
module): what runs a study, a benchmark, Ray or a process of its own. ``python -m pytest -q -m "not
slow"`` leaves it out.
"""
import torch

from .helpers import TIER
from . import extension_example  # noqa: F401  (registers a strategy and a backend of a user's own)

# The tests' QPs are tiny (batches of 1-1000 problems of 10-30 variables): one intra-op thread is
# fastest, and on a loaded machine a second thread makes each small LAPACK call ~1000x slower
# (measured: cholesky_ex of a (10, 10, 10) batch 6 ms with 2 threads, 6 us with 1).
torch.set_num_threads(1)


def pytest_configure(config):
    TIER["quick"] = "not slow" in (config.getoption("markexpr", default="") or "")
