"""The optimiser layer: SQP for an MPC whose model is any ``nn.Module``, on the QP layer's backends.

Where it sits (imports point downwards, ``tests/test_layout.py``)::

    problem -> qp -> solvers -> sqp -> the modules (mpc, nonlinear, ...) -> learning -> cases

The design, one concept per module:

- **The split.** The problem's fixed data that do not depend on the dynamics (sizes, horizon,
  discount, stage cost, soft state bounds, input bounds) stay in a
  :class:`~torch_rlmpc.problem.LinearMPCProblem`; the learned cost parameters ``V0, f, S, x_lb,
  x_ub`` are read by :class:`~torch_rlmpc.sqp.layout.ThetaLayout`; the dynamics are a **model**
  component (:mod:`~torch_rlmpc.sqp.models`): an ``nn.Module`` mapping ``(x (B, nx), u (B, nu))`` to
  ``(B, nx)`` that owns its parameters. theta is the linear MPC's flat vector with the model's
  parameters in the place of ``A, B, b`` (:class:`~torch_rlmpc.sqp.models.LinearModel` gives the
  same vector, and the same MPC).
- **The hook from a model to the QP** is its linearisation along a trajectory:
  :meth:`~torch_rlmpc.sqp.models.ModelFunction.jacobians` (``vmap(jacrev)`` of the model, batched,
  per-sample parameters by ``functional_call``) gives ``A_i, B_i`` and the model's values;
  :mod:`~torch_rlmpc.sqp.tvqp` condenses the time-varying affine model into the same
  :class:`~torch_rlmpc.qp.condensed.MPCQP` that every backend solves (reusing
  :func:`~torch_rlmpc.qp.condensed.condensed_costs` and :func:`~torch_rlmpc.qp.condensed.state_rows`).
- **The SQP** (:mod:`~torch_rlmpc.sqp.loop`): Gauss-Newton SQP in multiple-shooting form (the
  iterate holds states, inputs and slacks; the defects enter the QP's offsets), each QP solved by a
  registered backend (:func:`torch_rlmpc.solvers.registry.solve`), warm started with the previous
  active set and, across solves, from the previous solution shifted by one step.
- **Globalisation** (:mod:`~torch_rlmpc.sqp.merit`): an l1 merit on the dynamics defects with a
  backtracking Armijo line search (the state rows are linear, so only the dynamics need a penalty).
- **Convergence and statuses** (:func:`~torch_rlmpc.sqp.nlp.nlp_residual`,
  :mod:`~torch_rlmpc.sqp.status`): OK only where the QP solved OK and the nonlinear KKT residual
  (the QP's scaled KKT residual at the iterate with the QP's duals, and the relative defects) is at
  most ``tol``; INACCURATE with ``SQPReason.MAX_ITER`` at the iteration limit; FAILED with the QP's
  reason or ``SQPReason.MODEL_NOT_FINITE``.
- **Sensitivities** (:mod:`~torch_rlmpc.sqp.nlp`, :mod:`~torch_rlmpc.sqp.sensitivity`): J_Q as the
  theta-gradient of the nonlinear Lagrangian at the converged primal-dual point, with the
  costates of the dynamics from stationarity in x; dV/ds is the first costate.

The module on top is :class:`torch_rlmpc.nonlinear.NonlinearMPC` (``ParametricMPC(problem,
model=module)`` returns one); docs/nonlinear.md says what works and what is left.
"""
