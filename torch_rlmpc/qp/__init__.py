"""The QP layer: the condensed QP of a linear MPC, its KKT conditions and the small-batch numpy path."""
