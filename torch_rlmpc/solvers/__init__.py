"""The solver layer: QP backends (active set, interior point, DAQP, qpth) and their registry."""
