"""The QP layer: the condensed QP of a linear MPC, its KKT conditions, and the small-batch path's numpy QPs
(built and checked here; solved by the backends' host entries in :mod:`torch_rlmpc.solvers`)."""
