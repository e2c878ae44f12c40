"""The online loop of the paper for R learning runs at once: act, step the plants, store, guard, update, log.

Each run has its own parameter vector (row r of ``theta (R, p)``), environment, seed and strategy.
Every step advances all runs with batched solves: one policy solve of R QPs, and at each update one
Q(s, a) solve and one V(s') solve of R x batch_size QPs.

Per step t, for every run:

1. ``a_t = clip(pi_theta(s_t) + exploration noise)``; if the policy solve failed, the last good plan
   shifted by one step is applied instead (and the failure is counted).
2. The environment returns ``s_{t+1}`` and the stage cost; the transition is stored (:mod:`torch_rlmpc.learning.buffer`).
3. The safety guard may roll theta back (:mod:`torch_rlmpc.learning.guard`).
4. Every ``update_every`` steps, once ``batch_size`` transitions are stored, on the last
   ``batch_size`` transitions: ``delta = cost + gamma V(s') - Q(s, a)`` (target held fixed), ``J_Q`` by
   the Lagrangian sensitivity; the model residuals ``e = s' - f_theta(s, a)`` and ``J_f`` of every
   transition so far, exponentially forgotten (:mod:`torch_rlmpc.learning.pem`; ``pem_data="batch"``: of the RL batch
   only, the paper's setting); the run's strategy
   gives the step, which is made safe (:meth:`Trainer._safe_step`: the bounded step when parameter
   bounds are set, :mod:`torch_rlmpc.learning.boxqp`; the trust regions; with ``safeguard="consistent"``
   its model part shortened to stay consistent with the data, :mod:`torch_rlmpc.learning.consistency`),
   applied, and S projected onto the PSD cone. A run whose Q or V solve was not OK, or whose step is
   not finite, skips that update (counted).
5. Records and TensorBoard scalars.
"""
from __future__ import annotations

import io
import math
import os
from dataclasses import asdict
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import Tensor

from torch_rlmpc.learning.atomic import atomic_write
from torch_rlmpc.solvers.registry import get_backend
from torch_rlmpc.learning.bounds import bound_vectors, check_inside
from torch_rlmpc.learning.boxqp import box_qp, step_metric
from torch_rlmpc.learning.buffer import ReplayBuffer
from torch_rlmpc.learning.consistency import consistent_fraction
# check_checkpoint and load_checkpoint are re-exported: they lived here
from torch_rlmpc.learning.checkpoint import CHECKPOINT_FORMAT, check_checkpoint, check_plain, load_checkpoint  # noqa: F401
from torch_rlmpc.learning.config import EXPLORATION_KINDS, PEM_DATA, TrainerConfig  # noqa: F401  (re-exported: they lived here)
from torch_rlmpc.learning.combine import STRATEGIES, get_strategy
from torch_rlmpc.learning.envs import PlantBatch
from torch_rlmpc.learning.guard import SafetyGuard
from torch_rlmpc.learning.config import MAX_SEED
from torch_rlmpc.learning.history import STEP_RECORDS, History, Recorder
from torch_rlmpc.qp.kkt import SolveStatus
from torch_rlmpc.mpc import project_psd
from torch_rlmpc.learning.hook import hook_for
from torch_rlmpc.problem import LinearMPCProblem
from torch_rlmpc.learning.steps import gauss_newton_step, model_residuals, td_errors
from torch_rlmpc.validation import MAX_STEPS, check_record_memory, check_solve_memory, describe, integer, real_tensor
from torch_rlmpc.learning.logger import RunLoggers


def cap_step(step: Tensor, problem, max_step_norm: float = math.inf,
             max_model_step_norm: float = math.inf) -> Tuple[Tensor, Tensor]:
    """The trust regions of a step: its model part (A, B, b, or a model module's parameters) capped to
    norm ``max_model_step_norm``, then the whole step to ``max_step_norm``; a non-finite step becomes zero.

    Args:
        step: ``(R, p)``; problem: a :class:`~torch_rlmpc.problem.LinearMPCProblem` or a hook
            (:mod:`torch_rlmpc.learning.hook`): what gives ``model_slice``.
    Returns:
        ``(capped (R, p), finite (R,) bool)``.
    """
    ms = problem.model_slice
    finite_step = torch.isfinite(step).all(-1)
    step = torch.where(finite_step[:, None], step, torch.zeros_like(step)).clone()
    step[:, ms] = step[:, ms] * _cap_scale(step[:, ms], max_model_step_norm)[:, None]
    return step * _cap_scale(step, max_step_norm)[:, None], finite_step


def _cap_scale(v: Tensor, cap: float) -> Tensor:
    """``(R,)``: ``min(1, cap / |v_r|)`` for the rows of ``v (R, k)`` (1 for a zero row)."""
    norm = torch.linalg.norm(v, dim=-1)
    return torch.clamp(cap / torch.where(norm > 0, norm, torch.ones_like(norm)), max=1.0)


def apply_step(theta: Tensor, step: Tensor, ok: Tensor, problem):
    """``theta + step`` with S projected onto the symmetric PSD cone; runs with ``ok`` False, or whose
    result is not finite, keep theta.

    Args:
        theta: ``(R, p)``; step: ``(R, p)``; ok: ``(R,)`` bool; problem: a problem or a hook (``nx``,
            ``param_slices["S"]``).
    Returns:
        ``(new_theta (R, p), accepted (R,) bool)``.
    """
    R, nx = theta.shape[0], problem.nx
    new = theta + step
    Sl = problem.param_slices["S"]
    S = new[:, Sl].reshape(R, nx, nx)
    finite_S = torch.isfinite(S).flatten(1).all(-1)
    S = torch.where(finite_S[:, None, None], S, torch.zeros_like(S))
    new[:, Sl] = project_psd(S).reshape(R, nx * nx)
    accepted = ok & finite_S & torch.isfinite(new).all(-1)
    return torch.where(accepted[:, None], new, theta), accepted


def apply_update(theta: Tensor, step: Tensor, ok: Tensor, problem,
                 max_step_norm: float = math.inf, max_model_step_norm: float = math.inf):
    """The guarded parameter update of every run: :func:`cap_step`, then :func:`apply_step`.

    Runs with ``ok`` False, or whose step or result is not finite, keep theta.

    Args:
        theta: ``(R, p)``; step: ``(R, p)``; ok: ``(R,)`` bool.
    Returns:
        ``(new_theta (R, p), accepted (R,) bool)``.
    """
    step, finite = cap_step(step, problem, max_step_norm, max_model_step_norm)
    return apply_step(theta, step, ok & finite, problem)


class Trainer:
    """R learning runs advanced together.

    Args:
        problem: the MPC's fixed data (a :class:`~torch_rlmpc.problem.LinearMPCProblem`: the linear
            model), or a :class:`~torch_rlmpc.nonlinear.NonlinearMPC` (its problem, model and SQP
            settings; theta in its layout). The trainer reads the model only through the hook of
            :mod:`torch_rlmpc.learning.hook`.
        theta: ``(R, p)`` initial parameters, one row per run.
        envs: one ``gymnasium.Env`` per run (a list, or a SyncVectorEnv); see :mod:`torch_rlmpc.learning.envs`.
        strategies: one strategy name per run (keys of :data:`torch_rlmpc.STRATEGIES`).
        seeds: one seed per run (its env's reset seed and its exploration noise).
        config: the hyperparameters.
        logdirs: one TensorBoard directory per run, or None for no logging.
        true_model: ``(A, B, b)`` (linear), a dict of the model's true parameter values (NonlinearMPC),
            to measure the parameter error against; or None (param_error NaN).
        backend: a configured backend overriding ``config.backend`` (e.g. an MPC's own), or None.

    Every argument is checked before any env is reset (TypeError / ValueError naming it); the config
    is validated again (:meth:`TrainerConfig.check_for`: a field changed after construction, the
    guard box against nx, ``steps <= 2**31 - 1``, ``seed >= 0``), and the records' memory of
    ``steps x R`` and an update's ``R x batch_size`` solve are estimated and refused past what the
    machine holds (:mod:`torch_rlmpc.validation`). The envs' output is checked on every reset and
    step (:mod:`torch_rlmpc.learning.envs`).
    """

    def __init__(self, problem, theta: Tensor, envs, strategies: Sequence[str],
                 seeds: Sequence[int], config: Optional[TrainerConfig] = None,
                 logdirs: Optional[Sequence[str]] = None, true_model=None, backend=None):
        self.hook = hook = hook_for(problem)       # TypeError for anything else
        problem = hook.problem
        if config is not None and not isinstance(config, TrainerConfig):
            raise TypeError(f"config must be a TrainerConfig or None, got {type(config).__name__}")
        # validated again here: a field changed after the config was made is caught too
        self.problem, self.config = problem, (config or TrainerConfig()).check_for(problem.nx)
        cfg, pb = self.config, problem
        self.device = torch.device(cfg.device)
        self.backend = get_backend(cfg.backend if backend is None else backend)
        p = hook.num_params
        theta = real_tensor("theta", theta, f"a float tensor of shape (R, {p})").detach().to(torch.float64)
        if theta.dim() != 2 or theta.shape[1] != p or theta.shape[0] < 1:
            raise ValueError(f"theta must have shape (R, {p}) with R >= 1, got {tuple(theta.shape)}")
        if not bool(torch.isfinite(theta).all()):
            raise ValueError("theta contains NaN or inf; every initial parameter must be finite")
        R = self.R = theta.shape[0]
        self.lower, self.upper = bound_vectors(cfg.bounds or {}, hook)
        self.bounded = bool(torch.isfinite(torch.cat([self.lower, self.upper])).any())
        check_inside(theta, self.lower, self.upper, hook.param_labels())
        for name, seq in (("strategies", strategies), ("seeds", seeds)):
            if isinstance(seq, (str, bytes)) or not hasattr(seq, "__len__"):
                raise TypeError(f"{name} must be a list of one entry per run ({R}), got {describe(seq)}")
            if len(seq) != R:
                raise ValueError(f"{name} must hold one entry per run ({R}), got {len(seq)}")
        for s in strategies:
            if not isinstance(s, str):
                raise TypeError(f"strategies must be strategy names (valid strategies: {sorted(STRATEGIES)}), got {s!r}")
            get_strategy(s)
        self.seeds = [integer("seeds", s, 0, MAX_SEED) for s in seeds]
        self.strategies = list(strategies)
        self.true_model = hook.true_params(true_model)
        if logdirs is not None and (isinstance(logdirs, (str, bytes)) or not hasattr(logdirs, "__len__")
                                    or not all(isinstance(d, (str, os.PathLike)) for d in logdirs)):
            raise TypeError(f"logdirs must be a list of one folder (str or path) per run, got {describe(logdirs)}")
        if logdirs is not None and len(logdirs) != R:
            raise ValueError(f"logdirs must hold one directory per run ({R}), got {len(logdirs)}")
        check_record_memory(cfg.steps, R, pb.nx, pb.nu, len(STEP_RECORDS))
        check_solve_memory(pb, R * cfg.batch_size, "an update's Q(s, a) solve")
        self.plants = PlantBatch(envs, pb.nx, pb.nu, u_bounds=(pb.u_lower, pb.u_upper))
        if self.plants.num_plants != R:
            raise ValueError(f"envs must hold one environment per run ({R}), got {self.plants.num_plants}")
        self.theta = theta.clone().to(self.device)
        self.state = self.plants.reset(self.seeds)
        self.explore_rngs = [np.random.default_rng([s, 1]) for s in self.seeds]
        self.fault_rng = np.random.default_rng([cfg.seed, 2])
        self.plan = torch.zeros(R, pb.horizon, pb.nu, dtype=torch.float64)
        self.buffer = ReplayBuffer(R, cfg.batch_size, pb.nx, pb.nu, pb.rows(False).m,
                                   horizon=pb.horizon if hook.keeps_plans else None)
        self.pem = hook.pem_window(R, cfg.pem_memory)
        # warm starts: the policy at s_t starts from the active set of the one at s_{t-1}
        self.last_active = torch.zeros(R, pb.rows(False).m, dtype=torch.bool)
        box = (cfg.guard_low, cfg.guard_high) if cfg.guard_low is not None else self.plants.safety_box
        self.guard = SafetyGuard(self.theta.cpu(), box, cfg.guard_window, cfg.guard_cost_factor, cfg.guard_shrink,
                                 measure_target=cfg.safeguard == "consistent")
        self.t = 0
        self.solver_failures = np.zeros(R, dtype=np.int64)
        self.rejected_steps = np.zeros(R, dtype=np.int64)
        self.box_fallbacks = np.zeros(R, dtype=np.int64)      # bounded steps that fell back to the clamp
        self.alive = np.ones(R, dtype=bool)
        self.terminated_at = np.full(R, -1, dtype=np.int64)
        self.groups = {name: torch.tensor([r for r in range(R) if strategies[r] == name])
                       for name in STRATEGIES if name in strategies}
        self.recorder = Recorder(self.state.numpy(), pb.nu)
        self._no_update_values = (np.full(R, np.nan), np.zeros(R))
        for a in self._no_update_values:
            a.setflags(write=False)
        self._u_bounds = (pb.tensor("u_lower"), pb.tensor("u_upper"))      # (nu,) each, the clip of the actions
        self._param_error = (None, -1, None)          # (theta, its version, its param_error (R,))
        self._no_faults = np.zeros(R, dtype=bool)
        self._no_faults.setflags(write=False)
        self.loggers = None
        if logdirs is not None:
            self.loggers = RunLoggers(logdirs, hook)

    # ---- the loop ------------------------------------------------------------------------------
    def run(self, steps: Optional[int] = None, callback: Optional[Callable[["Trainer"], None]] = None) -> History:
        """Run until ``steps`` (default ``config.steps``) closed-loop steps are done; returns the history.

        ``callback(trainer)`` is called after every step (e.g. a progress bar or a checkpoint).
        """
        steps = self.config.steps if steps is None else integer("steps", steps, 0, MAX_STEPS)
        if steps > self.t:
            check_record_memory(steps, self.R, self.problem.nx, self.problem.nu, len(STEP_RECORDS))
        while self.t < steps:
            self.step()
            if callback is not None:
                callback(self)
        if self.loggers is not None:
            self.loggers.flush()
        return self.history()

    def step(self) -> None:
        """Advance every run by one closed-loop step (and update when due)."""
        cfg = self.config
        u, failed = self.act()
        self.solver_failures += failed            # (bool counts as 0 / 1)
        s = self.state
        s_next, cost, terminated = self.plants.step(u, self.alive)
        self.pem.add(s, u, s_next, torch.from_numpy(self.alive))
        newly = terminated & self.alive
        self.terminated_at[newly] = self.t + 1
        self.alive &= ~newly
        self.buffer.add(s, u, cost, s_next, self.last_active, self.plan)
        self.state = s_next
        self.t += 1
        self.theta = self.guard.observe(self.t, s_next, cost, self.alive, self.theta)
        rec = self.update() if self.buffer.full and self.t % cfg.update_every == 0 else self._no_update()
        rec.update(stage_cost=cost.numpy(), param_error=self.param_error(), actions=u.numpy())
        self.recorder.append(rec, s_next.numpy())
        if self.loggers is not None and (self.t % cfg.log_every == 0 or self.t == cfg.steps):
            self.loggers.log(self.t, self.recorder, self.counters(), self.theta.cpu().numpy())

    def _solve(self, theta, state, action=None, warm_start=None, inputs=None):
        dev = self.device
        return self.hook.solve(theta.to(dev), state.to(dev), None if action is None else action.to(dev), self.backend,
                               warm_start=None if warm_start is None else warm_start.to(dev),
                               inputs=None if inputs is None else inputs.to(dev))

    def _faults(self, n: int) -> np.ndarray:
        """Fault drill: which of n solves are declared failed on purpose."""
        if self.config.fault_rate <= 0:
            return self._no_faults if n == self.R else np.zeros(n, dtype=bool)
        return self.fault_rng.random(n) < self.config.fault_rate

    def param_error(self) -> np.ndarray:
        """``(R,)`` norm of the model parameters (A, B, b, or the model module's) minus the true ones
        (NaN without a true model); read-only, made again only when theta has changed."""
        if self.true_model is None:
            return self._no_update_values[0]
        theta, cached = self.theta, self._param_error
        if cached[0] is not theta or cached[1] != theta._version:      # theta changed since (replaced or written)
            err = torch.linalg.norm(theta[:, self.hook.model_slice].cpu() - self.true_model, dim=-1).numpy()
            err.setflags(write=False)     # kept by the records of every step until theta changes
            self._param_error = cached = (theta, theta._version, err)
        return cached[2]

    def counters(self) -> Dict[str, np.ndarray]:
        return {"solver_failures": self.solver_failures, "rejected_steps": self.rejected_steps,
                "rollbacks": self.guard.rollbacks, "box_fallbacks": self.box_fallbacks}

    # ---- acting ----------------------------------------------------------------------------------
    @torch.no_grad()
    def problems(self) -> Dict[str, Tuple[Tensor, Tensor, Optional[Tensor], Optional[Tensor]]]:
        """The batches of MPC problems of the next step, as ``(theta, state, action, warm_start)``.

        ``"policy"``: the R policy solves at the current states, warm-started from the previous
        step's; ``"q"`` and ``"v"``: the R x batch_size solves of an update, Q(s_i, a_i) and V(s_{i+1})
        of the stored transitions, warm-started from the policy solves at s_i and s_{i+1}. The trainer
        solves exactly these; the benchmark times solvers on them.
        """
        return {"policy": (self.theta, self.state, None, self.last_active), **self._update_problems()}

    def _update_problems(self):
        R, B, buf = self.R, self.config.batch_size, self.buffer
        th = self.theta.unsqueeze(1).expand(R, B, -1).reshape(R * B, -1)
        warm_q = self.problem.v_to_q_mask(buf.active.reshape(R * B, -1))
        warm_v = buf.active[:, buf.next_slots()].reshape(R * B, -1)
        return {"q": (th, buf.s.reshape(R * B, -1), buf.a.reshape(R * B, -1), warm_q),
                "v": (th, buf.s2.reshape(R * B, -1), None, warm_v)}

    def _every_alive(self) -> bool:
        """Every run is alive (the usual case): the solves take the arrays whole, with no indexing."""
        return bool(np.logical_and.reduce(self.alive))

    @torch.no_grad()
    def act(self) -> Tuple[Tensor, np.ndarray]:
        """Policy solve for every live run; returns ``(actions (R, nu), failed (R,))`` (autograd off: the
        policy's values are read, never differentiated; the solves' own no-grad contexts then cost nothing
        and the QPs keep what depends on their data alone for the active-set iterations)."""
        cfg, pb = self.config, self.problem
        every = self._every_alive()
        live = slice(None) if every else torch.from_numpy(self.alive)
        ok = np.zeros(self.R, dtype=bool)
        # the last plan shifted by one step: the SQP's first iterate (one QP needs none), and the plan
        # of a run whose solve failed
        shifted = self._shifted_plan() if self.hook.kind == "model" else None
        res = None
        if every or bool(live.any()):
            res = self._solve(self.theta if every else self.theta[live.to(self.device)], self.state[live], None,
                              self.last_active[live], inputs=None if shifted is None else shifted[live])
            self.last_active[live] = res.active.cpu()
            ok[self.alive] = res.ok.cpu().numpy()
        ok &= ~self._faults(self.R)
        if every and bool(np.logical_and.reduce(ok)):
            self.plan = res.inputs.cpu()          # (every run solved: the plans are the solves' inputs)
        else:
            if shifted is None:
                shifted = self._shifted_plan()
            plan = self.plan.clone()
            if res is not None:
                plan[live] = res.inputs.cpu()
            self.plan = torch.where(torch.from_numpy(ok)[:, None, None], plan, shifted)
        u = self.plan[:, 0].clone()
        if not every:
            u[~live] = 0.0
        if cfg.exploration != "none" and cfg.exploration_scale > 0:
            sc, nu = cfg.exploration_scale, pb.nu
            draw = ((lambda g: g.normal(0.0, sc, size=nu)) if cfg.exploration == "gaussian"
                    else (lambda g: g.uniform(-sc, sc, size=nu)))
            u = u + torch.tensor(np.stack([draw(g) for g in self.explore_rngs]), dtype=torch.float64)
        lo, hi = self._u_bounds
        return torch.maximum(torch.minimum(u, hi), lo), ~ok & self.alive

    def _shifted_plan(self) -> Tensor:
        """``(R, N, nu)``: the last plan moved one step on, its last input repeated."""
        return torch.cat([self.plan[:, 1:], self.plan[:, -1:]], dim=1)

    # ---- learning --------------------------------------------------------------------------------
    def _no_update(self) -> Dict[str, np.ndarray]:
        """The records of a step without an update (read-only arrays ``(R,)``, made once: the recorder
        keeps them as they are)."""
        nan, zero = self._no_update_values
        return {"td_abs": nan, "model_residual": nan, "dq_norm": nan, "df_norm": nan, "step_norm": zero,
                "model_fraction": nan}

    @torch.no_grad()
    def update(self) -> Dict[str, np.ndarray]:
        """One learning update of every run from its last ``batch_size`` transitions."""
        cfg, R, B, pb, hook = self.config, self.R, self.config.batch_size, self.problem, self.hook
        p = hook.num_params
        probs = self._update_problems()
        th, s, a, warm_q = probs["q"]
        _, s2, _, warm_v = probs["v"]
        first_q, first_v = self.buffer.plan_warm_starts()     # an SQP's first iterates (None: one QP)
        # only the runs still alive are solved (a lost run has nothing left to learn)
        every = self._every_alive()
        live = slice(None) if every else torch.from_numpy(self.alive).repeat_interleave(B)
        q = torch.full((R * B,), float("nan"), dtype=torch.float64)
        J_Q = torch.zeros(R * B, p, dtype=torch.float64)
        v2 = q.clone()
        ok_qv = torch.zeros(R * B, dtype=torch.bool)
        if every or bool(live.any()):
            th_live = th if every else th[live.to(th.device)]
            ql, Jl, res_q = hook.value_jacobian(th_live, s[live].to(self.device), a[live].to(self.device),
                                                self.backend, warm_start=warm_q[live].to(self.device),
                                                inputs=None if first_q is None else first_q[live].to(self.device))
            res_v = self._solve(th_live, s2[live], None, warm_v[live], inputs=None if first_v is None else first_v[live])
            q[live], J_Q[live], v2[live] = ql.cpu(), Jl.cpu(), res_v.value.cpu()
            ok_qv[live] = (res_q.ok & res_v.ok).cpu()
        q, J_Q, v2 = q.view(R, B), J_Q.view(R, B, p), v2.view(R, B)
        delta = td_errors(self.buffer.cost, v2, q, pb.gamma)                      # (R, B)
        if cfg.pem_data == "batch":       # the paper's setting: PEM on the RL batch
            f, J_f = hook.model_jacobian(th.cpu(), s, a)
            J_f = J_f.view(R, B * pb.nx, p)
        else:                             # the forgotten window of every transition (pem.py)
            f = hook.predict(th.cpu(), s, a)
        e_batch = model_residuals(self.buffer.s2, f.view(R, B, pb.nx))          # (R, nx B)
        # the PEM problem: the batch's own (paper), or the window's square-root form (R, nx d, p), (R, nx d)
        J_f, e = (J_f, e_batch) if cfg.pem_data == "batch" else self.pem.compressed(self.theta.cpu())
        ok = (ok_qv.view(R, B).all(1).numpy() & ~self._faults(R)
              & (torch.isfinite(delta).all(1) & torch.isfinite(J_Q).flatten(1).all(1)).numpy())
        okt = torch.from_numpy(ok)
        delta = torch.where(okt[:, None], delta, torch.zeros_like(delta))
        J_Q = torch.where(okt[:, None, None], J_Q, torch.zeros_like(J_Q))
        # the two Gauss-Newton steps, made once: dq is the RL part of every step, both are logged, and the
        # built-in strategies take them instead of making them again
        dq = gauss_newton_step(J_Q, delta, cfg.lambda_q)
        df = gauss_newton_step(J_f, e, cfg.lambda_f)
        step = torch.zeros(R, p, dtype=torch.float64)
        opts = cfg.strategy_options()
        for name, idx in self.groups.items():
            # one strategy for every run: the arrays themselves, not copies of them
            args = (J_Q, delta, J_f, e, dq, df) if len(idx) == R else (J_Q[idx], delta[idx], J_f[idx], e[idx], dq[idx], df[idx])
            try:
                step[idx] = STRATEGIES[name](*args[:4], alpha=cfg.alpha, beta=cfg.beta, lambda_q=cfg.lambda_q,
                                             lambda_f=cfg.lambda_f, gn_steps=args[4:], **opts)
            except torch.linalg.LinAlgError:
                step[idx] = float("nan")   # e.g. an SVD that does not converge: rejected and counted below
        frozen = torch.from_numpy(self.guard.frozen)
        step = step * self.guard.step_scale[:, None]
        old = self.theta.cpu()
        rl_step = cfg.alpha * dq * self.guard.step_scale[:, None]
        step, finite, fraction = self._safe_step(old, step, rl_step, J_Q, J_f, e, okt & ~frozen)
        new, good = apply_step(old, step, okt & ~frozen & finite, hook)
        self.solver_failures += (~ok & self.alive).astype(np.int64)
        self.rejected_steps += (ok & ~frozen.numpy() & ~good.numpy()).astype(np.int64)
        self.theta = new.to(self.device)
        nan = torch.full((R,), float("nan"), dtype=torch.float64)
        return {"td_abs": torch.where(okt, delta[:, self.buffer.newest].abs(), nan).numpy(),
                "model_residual": e_batch.pow(2).mean(1).sqrt().numpy(),
                "dq_norm": torch.linalg.norm(dq, dim=-1).numpy(), "df_norm": torch.linalg.norm(df, dim=-1).numpy(),
                "step_norm": torch.where(good, torch.linalg.norm(new - old, dim=-1), torch.zeros(R, dtype=torch.float64)).numpy(),
                "model_fraction": torch.where(good, fraction, nan).numpy()}

    def _safe_step(self, theta: Tensor, step: Tensor, rl_step: Tensor, J_Q: Tensor, J_f: Tensor, e: Tensor,
                   applied: Tensor):
        """The strategies' steps ``(R, p)`` made safe: with ``safeguard="consistent"`` the RL part of the
        model step shortened to keep the model consistent with the data, then the bounded step (if
        bounds are set) and the trust regions.

        ``rl_step (R, p)``: the pure-RL part of ``step`` (``alpha dQ``); the rest is SYSID's and is
        taken whole. ``applied (R,)``: the runs whose step will be applied (the others' bounded steps
        are not counted). Returns ``(step (R, p), finite (R,) bool, model_fraction (R,))``.
        """
        cfg, hook = self.config, self.hook
        finite = torch.isfinite(step).all(-1)
        step = torch.where(finite[:, None], step, torch.zeros_like(step))
        fraction = torch.ones(self.R, dtype=torch.float64)
        if cfg.safeguard == "consistent":
            Jw, ew = (J_f, e) if cfg.pem_data == "window" else self.pem.compressed(theta)
            ms = hook.model_slice
            rl = torch.zeros_like(step)
            rl[:, ms] = torch.where(finite[:, None], rl_step[:, ms], torch.zeros_like(rl_step[:, ms]))
            sysid = torch.zeros_like(step)
            sysid[:, ms] = step[:, ms] - rl[:, ms]
            fraction = consistent_fraction(Jw, ew, rl, self.pem.fit_loss(), cfg.consistency_tol, base=sysid)
            step = step - (1.0 - fraction[:, None]) * rl
        if self.bounded:
            M = step_metric(J_Q, J_f, cfg.alpha, cfg.beta, cfg.lambda_q, cfg.lambda_f)
            step, settled = box_qp(step, M, self.lower - theta, self.upper - theta)
            self.box_fallbacks += (~settled & applied & finite).numpy().astype(np.int64)
        step, _ = cap_step(step, hook, cfg.max_step_norm, cfg.max_model_step_norm)
        return step, finite, fraction

    # ---- results and checkpoints -----------------------------------------------------------------
    def history(self) -> History:
        rec, R = self.recorder, self.R
        return History(
            stage_cost=rec.stack("stage_cost", R), td_abs=rec.stack("td_abs", R), param_error=rec.stack("param_error", R),
            model_residual=rec.stack("model_residual", R), dq_norm=rec.stack("dq_norm", R),
            df_norm=rec.stack("df_norm", R), step_norm=rec.stack("step_norm", R),
            states=np.stack(rec.states, axis=1), actions=rec.stack("actions", R),
            solver_failures=self.solver_failures.copy(), rejected_steps=self.rejected_steps.copy(),
            theta=self.theta.cpu().numpy().copy(), rollbacks=self.guard.rollbacks.copy(),
            terminated_at=self.terminated_at.copy(), model_fraction=rec.stack("model_fraction", R))

    def hparams(self) -> List[Dict[str, object]]:
        """One hyperparameter dict per run (the config plus the run's strategy and seed)."""
        base = {k: (v if isinstance(v, (int, float, str, bool)) else str(v)) for k, v in asdict(self.config).items()}
        return [dict(base, strategy=st, seed=sd) for st, sd in zip(self.strategies, self.seeds)]

    def state_dict(self) -> Dict[str, object]:
        """Everything needed to continue bit for bit, as plain data and tensors (loadable with
        ``torch.load(weights_only=True)``): parameters, env states, buffer, every RNG, counters, guard,
        records; for a NonlinearMPC also ``"model"``, its parameters' names and shapes (the module
        itself is not saved: the trainer that resumes is made with the same one)."""
        model = self.hook.describe_model()
        return {**({} if model is None else {"model": model}),
            "format": CHECKPOINT_FORMAT, "t": self.t, "problem": self.problem.to_dict(),
            "strategies": list(self.strategies), "seeds": list(self.seeds), "config": asdict(self.config),
            "theta": self.theta.cpu().clone(), "state": self.state.clone(), "plan": self.plan.clone(),
            "envs": self.plants.get_state(),
            "explore_rng": [g.bit_generator.state for g in self.explore_rngs],
            "fault_rng": self.fault_rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
            "buffer": self.buffer.state_dict(), "pem": self.pem.state_dict(), "last_active": self.last_active.clone(),
            "counters": {k: torch.from_numpy(v.copy()) for k, v in (("solver_failures", self.solver_failures),
                                                                    ("rejected_steps", self.rejected_steps),
                                                                    ("box_fallbacks", self.box_fallbacks),
                                                                    ("terminated_at", self.terminated_at))},
            "alive": torch.from_numpy(self.alive.copy()), "guard": self.guard.state_dict(),
            "records": self.recorder.state_dict(),
        }

    def load_state_dict(self, sd: Dict[str, object]) -> None:
        """Restore a :meth:`state_dict` of a trainer with the same problem, runs and batch size.

        The checkpoint is validated first (:func:`check_checkpoint`: keys, types, shapes, finite
        parameters); raises ValueError naming what does not match, before anything is changed
        (except when an environment's own ``set_state`` refuses its entry, which it is given first).
        """
        check_checkpoint(sd)
        if LinearMPCProblem.from_dict(sd["problem"]) != self.problem:
            raise ValueError("the checkpoint is of another MPC problem than this trainer's")
        if sd.get("model") != self.hook.describe_model():
            raise ValueError(f"the checkpoint's model {sd.get('model') or 'A x + B u + b'} differs from this trainer's "
                             f"{self.hook.describe_model() or 'A x + B u + b'}")
        if list(sd["strategies"]) != self.strategies or [int(s) for s in sd["seeds"]] != self.seeds:
            raise ValueError("the checkpoint's runs (strategies, seeds) differ from this trainer's")
        if sd["config"]["batch_size"] != self.config.batch_size:
            raise ValueError(f"checkpoint batch_size {sd['config']['batch_size']} differs from {self.config.batch_size}")
        guard = sd["guard"]
        if tuple(guard["cost_ring"].shape) != self.guard.cost_ring.shape:
            raise ValueError(f"checkpoint guard entry 'cost_ring' has shape {tuple(guard['cost_ring'].shape)}, "
                             f"this trainer's {self.guard.cost_ring.shape}")
        try:
            # the environments first: a plant that refuses its state leaves the trainer as it was
            # (the plant batch's view of the states is the checkpoint's own state tensor)
            self.plants.set_state(sd["envs"], sd["state"].numpy(), t=sd["t"])
            for g, st in zip(self.explore_rngs, sd["explore_rng"]):
                g.bit_generator.state = st
            self.fault_rng.bit_generator.state = sd["fault_rng"]
            torch.set_rng_state(sd["torch_rng"])
        except (KeyError, TypeError, AttributeError, IndexError, RuntimeError) as exc:
            raise ValueError(f"damaged trainer checkpoint: {type(exc).__name__}: {exc}") from None
        self.t = int(sd["t"])
        self.theta = sd["theta"].clone().to(self.device)
        self.state, self.plan = sd["state"].clone(), sd["plan"].clone()
        self.buffer.load_state_dict(sd["buffer"])
        self.pem.load_state_dict(sd["pem"])
        self.last_active = sd["last_active"].clone()
        c = sd["counters"]
        self.solver_failures = c["solver_failures"].numpy().copy()
        self.rejected_steps = c["rejected_steps"].numpy().copy()
        self.box_fallbacks = c["box_fallbacks"].numpy().copy()
        self.terminated_at = c["terminated_at"].numpy().copy()
        self.alive = sd["alive"].numpy().copy()
        self.guard.load_state_dict(guard)
        self.recorder.load_state_dict(sd["records"])

    def save_checkpoint(self, path: str, extra: Optional[Dict[str, object]] = None) -> str:
        """Write :meth:`state_dict` (plus the plain-data entries of ``extra``) to ``path`` atomically.

        The checkpoint is serialised in memory first, then written to a temporary file in the same
        folder, fsynced and renamed, so a full disk or a read-only folder raises the OSError of the
        write itself (with its errno and path) and the temporary file is removed on any error.
        ``extra`` holds plain data only (dicts, lists, tuples, str, numbers, bools, None, tensors)
        and must not replace the trainer's own entries.
        """
        sd = self.state_dict()
        extra = dict(extra or {})
        clash = sorted(set(extra) & set(sd))
        if clash:
            raise ValueError(f"extra must not replace the checkpoint's own entries {clash}")
        check_plain(extra, "extra")
        buf = io.BytesIO()
        torch.save({**sd, **extra}, buf)
        atomic_write(path, lambda fh: fh.write(buf.getbuffer()))
        return path

    def close(self) -> None:
        if self.loggers is not None:
            self.loggers.close()

