"""The online loop of the paper for R learning runs at once: act, observe, store, update, log.

Each run has its own parameter vector theta (row r of ``theta (R, p)``), plant, seed and strategy.
Every step advances all runs with batched solves: one policy solve of R QPs, and at each update one
Q(s, a) solve and one V(s') solve of R x batch_size QPs each.

Per step t, for every run:

1. ``a_t = clip(pi_theta(s_t) + exploration noise, -1, 1)``; if the policy solve failed, the last good
   plan shifted by one step is applied instead (and the failure is counted).
2. The plant returns ``s_{t+1}`` and the stage cost ``Lbar(s_t, a_t)``; the transition is stored.
3. Every ``update_every`` steps, once ``batch_size`` transitions are stored, on the last
   ``batch_size`` transitions: ``delta = Lbar + gamma V(s') - Q(s, a)`` (target held fixed), ``J_Q`` by the
   Lagrangian sensitivity, ``e = s' - f_theta(s, a)`` and ``J_f`` by autograd, then the run's strategy
   gives the step, which is capped in norm (``max_step_norm``), applied, and S projected onto the PSD
   cone. A run whose Q or V solve was not OK (or whose step is not finite) skips that update; the
   skip is counted in ``solver_failures`` / ``rejected_steps``.
"""
from __future__ import annotations

import math
import os
import warnings
from dataclasses import asdict, dataclass
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import Tensor

from .active_set import v_mask_to_q_mask
from .combine import STRATEGIES, get_strategy
from .jacobians import model_jacobian, value_jacobian
from .mpc import get_scenario, initial_params, project_psd, solve_mpc
from .plant import DEFAULT_X0, LinearPlant, true_model_params
from .qp import MPCConfig, NUM_PARAMS, PARAM_SHAPES, flatten_params, param_index
from .solvers import SolverSettings, SolveStatus, get_backend
from .steps import gauss_newton_step, model_residuals, td_errors

EXPLORATION_KINDS = ("none", "gaussian", "uniform")


@dataclass
class TrainerConfig:
    """Hyperparameters of the online learning loop (one line of help each)."""

    steps: int = 3000
    """Number of closed-loop steps of every run."""
    alpha: float = 0.05
    """Step length of the RL (Q-learning) Gauss-Newton step dQ."""
    beta: float = 0.2
    """Step length of the SYSID (PEM) Gauss-Newton step df."""
    lambda_q: float = 100.0
    """Regulariser lambda_Q of the RL Gauss-Newton Hessian J_Q^T J_Q."""
    lambda_f: float = 0.01
    """Regulariser lambda_f of the PEM Gauss-Newton Hessian J_f^T J_f."""
    batch_size: int = 10
    """Transitions in each update's batch (the most recent ones)."""
    update_every: int = 5
    """Update period in steps."""
    exploration: str = "none"
    """Exploration noise on the policy's action: none, gaussian or uniform (actions are clipped to the bounds)."""
    exploration_scale: float = 0.0
    """Standard deviation (gaussian) or half-width (uniform) of the exploration noise."""
    max_step_norm: float = 0.5
    """Trust region: a total parameter step longer than this is scaled down to it (inf disables)."""
    max_model_step_norm: float = 0.05
    """Trust region of the model part: the (A, B, b) entries of a step are scaled to at most this norm first."""
    td_check: bool = False
    """Reject a step that raises the batch's TD loss sum(delta^2) with the target held fixed (one more Q solve)."""
    guard_low: Tuple[float, float] = (-math.inf, -1.1)
    """Safety rollback: lower corner of the safety box of the plant's state. When the state leaves
    the box, the run's theta goes back to a safe snapshot and its step lengths shrink. The box is
    the measured edge of healthy operation: x_2 is the plant's unstable mode (eigenvalue 1.1,
    |u| <= 1: beyond |x_2| ~ 2 nothing brings it back), and lost runs drift to x_1 ~ 2 first; x_1
    below its bound comes from the disturbance and recovers by itself, so it is not guarded."""
    guard_high: Tuple[float, float] = (1.7, 1.1)
    """Safety rollback: upper corner of the safety box (all corners infinite disables the rollback)."""
    guard_window: int = 500
    """Safety rollback: a theta is certified after a window of this many steps without leaving the
    box (the theta at the window's start); after a rollback the run does not learn for half a window."""
    guard_cost_factor: float = 5.0
    """Safety rollback: also roll back when the last 100 steps' mean stage cost exceeds this factor
    times the mean cost of the best certified window (inf disables this trigger)."""
    guard_restore: str = "best"
    """Safety rollback: which theta a rollback restores: best (the certified theta whose window had
    the lowest mean stage cost) or older (the older of the last two certified thetas)."""
    guard_shrink: float = 0.5
    """Safety rollback: factor applied to the run's step lengths (alpha and beta) at each rollback."""
    null_rtol: float = 1e-6
    """Nullspace / hierarchical strategies: relative singular value tolerance of null(J_Q)."""
    hier_lambda: float = 1.0
    """Hierarchical strategy: regulariser of the PEM Hessian restricted to null(J_Q) (see combine.py)."""
    svd_k: int = -1
    """Singular-value strategy: number of smallest singular directions kept (-1: use svd_rtol)."""
    svd_rtol: float = 1e-2
    """Singular-value strategy: keep directions with singular value of J_Q^T J_Q below svd_rtol x the largest."""
    seed: int = 0
    """Base seed: run k of a study uses seed + k for its plant and exploration."""
    backend: str = "active"
    """QP backend (a key of torch_rlmpc.BACKENDS): active (exact active set, warm-started from the
    previous solves; the fastest here), ipm (batched structured interior point), qpth, daqp."""
    x0: Tuple[float, float] = DEFAULT_X0
    """Start state of every run."""
    log_every: int = 10
    """TensorBoard logging period in steps."""
    fault_rate: float = 0.0
    """Fault drill: probability that any one solve is declared failed on purpose (0 disables)."""
    device: str = "cpu"
    """Torch device for the solves (cpu, or cuda when present)."""

    def __post_init__(self):
        def positive_int(name):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        for name in ("steps", "batch_size", "update_every", "log_every", "guard_window"):
            positive_int(name)
        for name in ("alpha", "beta"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        for name in ("lambda_q", "lambda_f"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0 (it keeps the Gauss-Newton Hessian invertible), got {v!r}")
        if self.exploration not in EXPLORATION_KINDS:
            raise ValueError(f"exploration must be one of {list(EXPLORATION_KINDS)}, got {self.exploration!r}")
        if not (math.isfinite(self.exploration_scale) and self.exploration_scale >= 0):
            raise ValueError(f"exploration_scale must be a finite number >= 0, got {self.exploration_scale!r}")
        for name in ("max_step_norm", "max_model_step_norm"):
            if not (getattr(self, name) > 0):
                raise ValueError(f"{name} must be > 0 (inf disables the cap), got {getattr(self, name)!r}")
        lo_hi = [tuple(float(v) for v in getattr(self, k)) for k in ("guard_low", "guard_high")]
        if any(len(c) != 2 or any(math.isnan(v) for v in c) for c in lo_hi) or any(
                a >= b for a, b in zip(*lo_hi)):
            raise ValueError(f"guard_low and guard_high must be 2 numbers each with guard_low < guard_high "
                             f"(+-inf allowed), got {self.guard_low!r}, {self.guard_high!r}")
        self.guard_low, self.guard_high = lo_hi
        if not (self.guard_cost_factor > 1.0):
            raise ValueError(f"guard_cost_factor must be > 1 (inf disables it), got {self.guard_cost_factor!r}")
        if self.guard_restore not in ("older", "best"):
            raise ValueError(f"guard_restore must be 'older' or 'best', got {self.guard_restore!r}")
        if not (0.0 < self.guard_shrink <= 1.0):
            raise ValueError(f"guard_shrink must lie in (0, 1], got {self.guard_shrink!r}")
        if not (math.isfinite(self.hier_lambda) and self.hier_lambda > 0):
            raise ValueError(f"hier_lambda must be a finite number > 0, got {self.hier_lambda!r}")
        if not (self.null_rtol > 0 and self.svd_rtol > 0):
            raise ValueError(f"null_rtol and svd_rtol must be > 0, got {self.null_rtol!r}, {self.svd_rtol!r}")
        if int(self.svd_k) != self.svd_k or not -1 <= self.svd_k <= NUM_PARAMS:
            raise ValueError(f"svd_k must be -1 or an integer in [0, {NUM_PARAMS}], got {self.svd_k!r}")
        if not 0.0 <= self.fault_rate < 1.0:
            raise ValueError(f"fault_rate must lie in [0, 1), got {self.fault_rate!r}")
        get_backend(self.backend)
        try:
            dev = torch.device(self.device)
        except (RuntimeError, TypeError):
            raise ValueError(f"device must be 'cpu' or 'cuda[:k]', got {self.device!r}") from None
        if dev.type not in ("cpu", "cuda"):
            raise ValueError(f"device must be 'cpu' or 'cuda[:k]', got {self.device!r}")
        if dev.type == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"device {self.device!r} was asked for but torch sees no CUDA device; use 'cpu'")
        x0 = tuple(float(v) for v in self.x0)
        if len(x0) != 2 or not all(math.isfinite(v) for v in x0):
            raise ValueError(f"x0 must be 2 finite numbers, got {self.x0!r}")
        self.x0 = x0

    def strategy_options(self) -> Dict[str, object]:
        return {"null_rtol": self.null_rtol, "svd_k": None if self.svd_k < 0 else int(self.svd_k),
                "svd_rtol": self.svd_rtol, "hier_lambda": self.hier_lambda}


@dataclass(frozen=True)
class RunSpec:
    """One learning run: its initial guess (scenario), strategy and seed."""

    scenario: str
    strategy: str
    seed: int

    def __post_init__(self):
        get_scenario(self.scenario)
        get_strategy(self.strategy)
        if int(self.seed) != self.seed or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")


@dataclass
class History:
    """Per-step records of every run (numpy, ``R`` runs x ``T`` steps).

    ``stage_cost (R, T)``, ``td_abs (R, T)`` (|delta| of the newest transition, NaN without an update),
    ``param_error (R, T)`` (norm of [A, B, b] minus the true [A, B, E e]), ``model_residual (R, T)``
    (RMS of e over the batch), ``dq_norm``, ``df_norm``, ``step_norm (R, T)``, ``states (R, T+1, 2)``,
    ``actions (R, T)``, ``solver_failures (R,)``, ``rejected_steps (R,)``, ``rollbacks (R,)`` (safety
    rollbacks), ``terminated_at (R,)`` (the step at which the run was lost, -1 if never; a lost run's
    later costs are NaN and its state stays put), ``theta (R, p)`` (final).
    """

    stage_cost: np.ndarray
    td_abs: np.ndarray
    param_error: np.ndarray
    model_residual: np.ndarray
    dq_norm: np.ndarray
    df_norm: np.ndarray
    step_norm: np.ndarray
    states: np.ndarray
    actions: np.ndarray
    solver_failures: np.ndarray
    rejected_steps: np.ndarray
    theta: np.ndarray
    rollbacks: Optional[np.ndarray] = None
    terminated_at: Optional[np.ndarray] = None


def moving_average(x: np.ndarray, window: int = 100) -> np.ndarray:
    """Trailing mean over the last ``window`` finite entries along the last axis (NaNs ignored)."""
    x = np.asarray(x, dtype=np.float64)
    finite = np.isfinite(x)
    v = np.where(finite, x, 0.0)
    cs = np.cumsum(v, axis=-1)
    cn = np.cumsum(finite, axis=-1)
    cs_lag = np.concatenate([np.zeros_like(cs[..., :window]), cs[..., :-window]], axis=-1)[..., : x.shape[-1]]
    cn_lag = np.concatenate([np.zeros_like(cn[..., :window]), cn[..., :-window]], axis=-1)[..., : x.shape[-1]]
    cnt = cn - cn_lag
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(cnt > 0, (cs - cs_lag) / np.maximum(cnt, 1), np.nan)


def true_model_vector(dtype=torch.float64) -> Tensor:
    """The true [A, B, b] flattened in theta's order, ``(8,)``."""
    A, B, b = true_model_params(dtype)
    return torch.cat([A.reshape(-1), B.reshape(-1), b])


MODEL_SLICE = slice(param_index("A").start, param_index("b").stop)


def apply_update(theta: Tensor, step: Tensor, ok: Tensor, max_step_norm: float = math.inf,
                 max_model_step_norm: float = math.inf):
    """The guarded parameter update of every run.

    The model part (A, B, b) of a step is capped to norm ``max_model_step_norm``, then the whole step
    to ``max_step_norm`` (trust regions); it is applied and S is projected onto the symmetric PSD
    cone. Runs with ``ok`` False, or whose step or result is not finite, keep theta.

    Args:
        theta: ``(R, p)``; step: ``(R, p)``; ok: ``(R,)`` bool.
    Returns:
        ``(new_theta (R, p), accepted (R,) bool)``.
    """
    R = theta.shape[0]
    finite_step = torch.isfinite(step).all(-1)
    step = torch.where(finite_step[:, None], step, torch.zeros_like(step)).clone()
    mnorm = torch.linalg.norm(step[:, MODEL_SLICE], dim=-1)
    mscale = torch.clamp(max_model_step_norm / torch.where(mnorm > 0, mnorm, torch.ones_like(mnorm)), max=1.0)
    step[:, MODEL_SLICE] = step[:, MODEL_SLICE] * mscale[:, None]
    norm = torch.linalg.norm(step, dim=-1)
    scale = torch.clamp(max_step_norm / torch.where(norm > 0, norm, torch.ones_like(norm)), max=1.0)
    new = theta + step * scale[:, None]
    Sl = param_index("S")
    S = new[:, Sl].reshape(R, 2, 2)
    finite_S = torch.isfinite(S).flatten(1).all(-1)
    S = torch.where(finite_S[:, None, None], S, torch.zeros_like(S))
    new[:, Sl] = project_psd(S).reshape(R, 4)
    accepted = ok & finite_step & finite_S & torch.isfinite(new).all(-1)
    return torch.where(accepted[:, None], new, theta), accepted


class Trainer:
    """R learning runs advanced together.

    Args:
        runs: one :class:`RunSpec` per run.
        config: the hyperparameters.
        mpc_config: fixed MPC settings (the paper's by default).
        solver_settings: QP solver tolerances.
        logdirs: one TensorBoard directory per run, or None for no logging.
    """

    def __init__(self, runs: Sequence[RunSpec], config: Optional[TrainerConfig] = None,
                 mpc_config: Optional[MPCConfig] = None, solver_settings: Optional[SolverSettings] = None,
                 logdirs: Optional[Sequence[str]] = None):
        if len(runs) == 0:
            raise ValueError("runs must hold at least one RunSpec")
        self.runs = list(runs)
        self.config = config or TrainerConfig()
        self.mpc_config = mpc_config or MPCConfig()
        self.settings = solver_settings or SolverSettings()
        cfg = self.config
        self.device = torch.device(cfg.device)
        self.dtype = torch.float64
        R = self.R = len(self.runs)
        self.theta = torch.stack([flatten_params(initial_params(r.scenario)) for r in self.runs]).to(self.device)
        self.plant = LinearPlant(R, x0=cfg.x0, u_bound=self.mpc_config.u_bound,
                                 slack_weight=self.mpc_config.slack_weight)
        seeds = [int(r.seed) for r in self.runs]
        self.state, _ = self.plant.reset(seed=seeds)
        self.explore_rngs = [np.random.default_rng([s, 1]) for s in seeds]
        self.fault_rng = np.random.default_rng([cfg.seed, 2])
        N = self.mpc_config.horizon
        self.plan = torch.zeros(R, N, dtype=self.dtype)
        B = cfg.batch_size
        self.buf_s = torch.zeros(R, B, 2, dtype=self.dtype)
        self.buf_a = torch.zeros(R, B, 1, dtype=self.dtype)
        self.buf_c = torch.zeros(R, B, dtype=self.dtype)
        self.buf_s2 = torch.zeros(R, B, 2, dtype=self.dtype)
        # active sets of the policy solves, the warm starts of backend "active" (the other backends
        # ignore them): the policy at s_t starts from the one at s_{t-1}; at an update Q(s_i, a_i)
        # starts from the policy solve at s_i and V(s_{i+1}) from the one at s_{i+1}
        self.buf_active = torch.zeros(R, B, 8 * N, dtype=torch.bool)
        self.last_active: Optional[Tensor] = None
        self.stored = 0
        self.t = 0
        self.solver_failures = np.zeros(R, dtype=np.int64)
        self.rejected_steps = np.zeros(R, dtype=np.int64)
        # safety rollback (see TrainerConfig.guard_*): the safe snapshot, the candidate that becomes
        # safe after a clean window, each run's step-length factor, its learning pause and count
        self.theta_safe = self.theta.cpu().clone()          # the older of the last two certified
        self.theta_recent = self.theta.cpu().clone()        # the newer one
        self.theta_candidate = self.theta.cpu().clone()
        self.window_ok = np.ones(R, dtype=bool)
        self.window_cost = np.zeros(R)
        self.cost_ring = np.zeros((R, 100))                 # the last 100 stage costs of each run
        self.cost_count = np.zeros(R, dtype=np.int64)
        self.theta_best = self.theta.cpu().clone()          # the certified theta of the cheapest window
        self.best_cost = np.full(R, np.inf)
        self.step_scale = torch.ones(R, dtype=self.dtype)
        self.cooldown = np.zeros(R, dtype=np.int64)
        self.rollbacks = np.zeros(R, dtype=np.int64)
        # a run whose plant state cannot be brought back (LinearPlant's "terminated") is lost: it is
        # no longer solved nor updated, and its state stays where it was lost
        self.alive = np.ones(R, dtype=bool)
        self.terminated_at = np.full(R, -1, dtype=np.int64)
        self.true_model = true_model_vector(self.dtype)
        self.strategy_groups: Dict[str, Tensor] = {}
        for name in STRATEGIES:
            idx = [r for r, spec in enumerate(self.runs) if spec.strategy == name]
            if idx:
                self.strategy_groups[name] = torch.tensor(idx, dtype=torch.long)
        self._records: Dict[str, List[np.ndarray]] = {k: [] for k in (
            "stage_cost", "td_abs", "param_error", "model_residual", "dq_norm", "df_norm", "step_norm", "actions")}
        self._states = [self.state.numpy().copy()]
        self.loggers = None
        if logdirs is not None:
            from .logger import RunLoggers
            if len(logdirs) != R:
                raise ValueError(f"logdirs must hold one directory per run ({R}), got {len(logdirs)}")
            self.loggers = RunLoggers(logdirs)

    # ---- helpers -----------------------------------------------------------------------------
    def _solve(self, theta: Tensor, state: Tensor, action: Optional[Tensor], warm_start: Optional[Tensor] = None):
        return solve_mpc(theta.to(self.device), state.to(self.device),
                         None if action is None else action.to(self.device),
                         self.mpc_config, self.config.backend, self.settings,
                         warm_start=None if warm_start is None else warm_start.to(self.device))

    def _faults(self, n: int) -> np.ndarray:
        """Fault drill: which of n solves are declared failed on purpose."""
        if self.config.fault_rate <= 0:
            return np.zeros(n, dtype=bool)
        return self.fault_rng.random(n) < self.config.fault_rate

    def param_error(self) -> Tensor:
        """``(R,)`` norm of the model parameters [A, B, b] minus the true ones."""
        return torch.linalg.norm(self.theta[:, MODEL_SLICE].cpu() - self.true_model, dim=-1)

    # ---- one step ----------------------------------------------------------------------------
    @torch.no_grad()
    def problems(self) -> Dict[str, Tuple[Tensor, Tensor, Optional[Tensor], Optional[Tensor]]]:
        """The batches of MPC problems of the next step, as ``(theta, state, action, warm_start)``.

        ``"policy"``: the R policy solves at the current states (``theta (R, p)``, ``state (R, 2)``,
        no action, the previous step's active sets); ``"q"`` and ``"v"``:
        the R x batch_size solves of an update, Q(s_i, a_i) and V(s_{i+1}) of the stored transitions,
        warm-started from the policy solves at s_i and s_{i+1}. The trainer solves exactly these;
        the benchmark times solvers on them.
        """
        return {"policy": self._policy_problem(), **self._update_problems()}

    def _policy_problem(self):
        # unshifted: measured at R = 140 after 300 steps, the previous active set passes the check at
        # the first solve for 44% of the policy solves, shifted one step along the horizon for 11%
        # (the closed loop rides the x_1 >= 0 bound under the disturbance; the plan is not followed)
        return self.theta, self.state, None, self.last_active

    def _update_problems(self):
        R, B, p, N = self.R, self.config.batch_size, NUM_PARAMS, self.mpc_config.horizon
        th = self.theta.unsqueeze(1).expand(R, B, p).reshape(R * B, p)
        newest = (self.stored - 1) % B
        nxt = torch.tensor([k if k == newest else (k + 1) % B for k in range(B)])
        warm_q = v_mask_to_q_mask(self.buf_active.reshape(R * B, -1), N)
        warm_v = self.buf_active[:, nxt].reshape(R * B, -1)
        return {
            "q": (th, self.buf_s.reshape(R * B, 2), self.buf_a.reshape(R * B, 1), warm_q),
            "v": (th, self.buf_s2.reshape(R * B, 2), None, warm_v),
        }

    def act(self) -> Tuple[Tensor, np.ndarray]:
        """Policy solve for every run; returns ``(actions (R, 1), failed (R,))``."""
        cfg = self.config
        theta, state, _, warm = self._policy_problem()
        faults = self._faults(self.R)
        live = torch.from_numpy(self.alive)
        ok = np.zeros(self.R, dtype=bool)
        plan = self.plan.clone()
        if bool(live.any()):
            res = self._solve(theta[live.to(theta.device)], state[live], None, None if warm is None else warm[live])
            if self.last_active is None:
                self.last_active = torch.zeros(self.R, res.active.shape[-1], dtype=torch.bool)
            self.last_active[live] = res.active.cpu()
            ok[self.alive] = (res.status == int(SolveStatus.OK)).cpu().numpy()
            plan[live] = res.inputs[:, :, 0].cpu()
        ok &= ~faults
        shifted = torch.cat([self.plan[:, 1:], self.plan[:, -1:]], dim=1)
        okt = torch.from_numpy(ok)
        self.plan = torch.where(okt[:, None], plan, shifted)
        u = self.plan[:, :1].clone()
        u[~live] = 0.0
        if cfg.exploration != "none" and cfg.exploration_scale > 0:
            if cfg.exploration == "gaussian":
                noise = [g.normal(0.0, cfg.exploration_scale) for g in self.explore_rngs]
            else:
                noise = [g.uniform(-cfg.exploration_scale, cfg.exploration_scale) for g in self.explore_rngs]
            u = u + torch.tensor(noise, dtype=self.dtype).view(-1, 1)
        ub = self.mpc_config.u_bound
        return u.clamp(-ub, ub), ~ok & self.alive

    @torch.no_grad()
    def update(self) -> Dict[str, np.ndarray]:
        """One learning update of every run from its last ``batch_size`` transitions."""
        cfg, R, B, p = self.config, self.R, self.config.batch_size, NUM_PARAMS
        probs = self._update_problems()
        th, s, a, warm_q = probs["q"]
        _, s2, _, warm_v = probs["v"]
        c = self.buf_c
        newest = (self.stored - 1) % B
        # only the runs still alive are solved (a lost run has nothing left to learn)
        live = torch.from_numpy(self.alive).repeat_interleave(B)                  # (R * B,)
        q = torch.full((R * B,), float("nan"), dtype=self.dtype)
        J_Q = torch.zeros(R * B, p, dtype=self.dtype)
        v2 = torch.full((R * B,), float("nan"), dtype=self.dtype)
        st_q = torch.full((R * B,), int(SolveStatus.FAILED), dtype=torch.int64)
        st_v = st_q.clone()
        if bool(live.any()):
            th_live = th[live.to(th.device)]
            ql, Jl, res_q = value_jacobian(th_live, s[live].to(self.device), a[live].to(self.device),
                                           self.mpc_config, cfg.backend, self.settings,
                                           warm_start=warm_q[live].to(self.device))
            res_v = self._solve(th_live, s2[live], None, warm_v[live])
            q[live], J_Q[live], v2[live] = ql.cpu(), Jl.cpu(), res_v.value.cpu()
            st_q[live], st_v[live] = res_q.status.cpu(), res_v.status.cpu()
        q, J_Q, v2 = q.view(R, B), J_Q.view(R, B, p), v2.view(R, B)
        ok_q = (st_q == int(SolveStatus.OK)).view(R, B).all(1).numpy()
        ok_v = (st_v == int(SolveStatus.OK)).view(R, B).all(1).numpy()
        ok = ok_q & ok_v & ~self._faults(R)
        delta = td_errors(c, v2, q, self.mpc_config.gamma)                       # (R, B)
        f, J_f = model_jacobian(th.cpu(), s, a)
        e = model_residuals(self.buf_s2, f.view(R, B, 2))                        # (R, 2B)
        J_f = J_f.view(R, B * 2, p)
        finite = (torch.isfinite(delta).all(1) & torch.isfinite(J_Q).flatten(1).all(1)).numpy()
        ok = ok & finite
        okt = torch.from_numpy(ok)
        safe_delta = torch.where(okt[:, None], delta, torch.zeros_like(delta))
        safe_JQ = torch.where(okt[:, None, None], J_Q, torch.zeros_like(J_Q))
        step = torch.zeros(R, p, dtype=self.dtype)
        opts = cfg.strategy_options()
        for name, idx in self.strategy_groups.items():
            try:
                step[idx] = STRATEGIES[name](safe_JQ[idx], safe_delta[idx], J_f[idx], e[idx], alpha=cfg.alpha,
                                             beta=cfg.beta, lambda_q=cfg.lambda_q, lambda_f=cfg.lambda_f, **opts)
            except torch.linalg.LinAlgError:
                # e.g. an SVD that does not converge: those runs' steps are rejected and counted below
                step[idx] = float("nan")
        frozen = torch.from_numpy(self.cooldown > 0)
        step = step * self.step_scale[:, None]
        new, good = apply_update(self.theta.cpu(), step, okt & ~frozen, cfg.max_step_norm, cfg.max_model_step_norm)
        if cfg.td_check and bool(good.any()):
            # accept a step only if it does not raise the batch's TD loss (target y held fixed)
            y = c + self.mpc_config.gamma * v2
            th_new = new.to(self.device).unsqueeze(1).expand(R, B, p).reshape(R * B, p)
            res_new = self._solve(th_new, s, a, warm_q)
            q_new = res_new.value.cpu().view(R, B)
            ok_new = (res_new.status.cpu() == int(SolveStatus.OK)).view(R, B).all(1)
            loss_old = (delta * delta).sum(1)
            loss_new = ((y - q_new) ** 2).sum(1)
            passed = ok_new & torch.isfinite(loss_new) & (loss_new <= loss_old * (1 + 1e-9) + 1e-12)
            good = good & passed
            new = torch.where(good[:, None], new, self.theta.cpu())
        step = new - self.theta.cpu()
        self.solver_failures += (~ok & self.alive).astype(np.int64)
        self.rejected_steps += (ok & ~frozen.numpy() & ~good.numpy()).astype(np.int64)
        self.theta = new.to(self.device)
        dq = gauss_newton_step(safe_JQ, safe_delta, cfg.lambda_q)
        df = gauss_newton_step(J_f, e, cfg.lambda_f)
        return {
            "td_abs": torch.where(okt, delta[:, newest].abs(), torch.full((R,), float("nan"), dtype=self.dtype)).numpy(),
            "model_residual": (e.pow(2).mean(1).sqrt()).numpy(),
            "dq_norm": torch.linalg.norm(dq, dim=-1).numpy(),
            "df_norm": torch.linalg.norm(df, dim=-1).numpy(),
            "step_norm": torch.where(good, torch.linalg.norm(step, dim=-1), torch.zeros(R, dtype=self.dtype)).numpy(),
        }

    def step(self) -> None:
        """Advance every run by one closed-loop step (and update when due)."""
        cfg, R, B = self.config, self.R, self.config.batch_size
        u, failed = self.act()
        self.solver_failures += failed.astype(np.int64)
        s = self.state
        s_next, cost, terminated, _, _ = self.plant.step(u)
        dead = torch.from_numpy(~self.alive)
        if bool(dead.any()):
            # a lost run stays where it was lost: its state no longer changes, its cost is NaN
            s_next[dead] = s[dead]
            self.plant.state[dead] = s[dead]
            cost[dead] = float("nan")
        newly = terminated.numpy() & self.alive
        self.terminated_at[newly] = self.t + 1
        self.alive &= ~newly
        k = self.stored % B
        self.buf_s[:, k], self.buf_a[:, k], self.buf_c[:, k], self.buf_s2[:, k] = s, u, cost, s_next
        self.buf_active[:, k] = self.last_active
        self.stored += 1
        self.state = s_next
        self.t += 1
        nan = np.full(R, np.nan)
        rec = {"td_abs": nan, "model_residual": nan, "dq_norm": nan, "df_norm": nan, "step_norm": np.zeros(R)}
        self._guard(s_next, cost)
        if self.stored >= B and self.t % cfg.update_every == 0:
            rec = self.update()
        rec["stage_cost"] = cost.numpy()
        rec["param_error"] = self.param_error().numpy()
        rec["actions"] = u[:, 0].numpy()
        for key, val in rec.items():
            self._records[key].append(np.asarray(val, dtype=np.float64))
        self._states.append(s_next.numpy().copy())
        if self.loggers is not None and (self.t % cfg.log_every == 0 or self.t == cfg.steps):
            self._log()

    def _guard(self, x: Tensor, cost: Tensor) -> None:
        """Safety rollback on the observed state ``x (R, 2)`` and stage cost ``(R,)`` (TrainerConfig.guard_*)."""
        cfg = self.config
        lo = torch.tensor(cfg.guard_low, dtype=x.dtype)
        hi = torch.tensor(cfg.guard_high, dtype=x.dtype)
        if not bool(torch.isfinite(torch.cat([lo, hi])).any()) and math.isinf(cfg.guard_cost_factor):
            return
        over = ((x < lo) | (x > hi)).any(-1).numpy() | ~torch.isfinite(x).all(-1).numpy()
        self.window_ok &= ~over
        c = np.nan_to_num(cost.numpy(), nan=0.0)
        self.cost_ring[:, self.t % self.cost_ring.shape[1]] = c
        self.cost_count += 1
        full = self.cost_count >= self.cost_ring.shape[1]
        with np.errstate(invalid="ignore"):
            costly = full & (self.cost_ring.mean(1) > cfg.guard_cost_factor * self.best_cost)
        self.window_cost += np.nan_to_num(cost.numpy(), nan=np.inf)
        self.cooldown = np.maximum(self.cooldown - 1, 0)
        trig = (over | costly) & (self.cooldown == 0) & self.alive
        if trig.any():
            idx = torch.from_numpy(np.flatnonzero(trig))
            safe = (self.theta_best if cfg.guard_restore == "best" else self.theta_safe)[idx]
            self.theta[idx] = safe.to(self.device)
            self.theta_recent[idx] = safe
            self.theta_candidate[idx] = safe
            self.step_scale[idx] *= cfg.guard_shrink
            self.cooldown[trig] = cfg.guard_window // 2
            self.rollbacks += trig.astype(np.int64)
            self.cost_count[trig] = 0
        if self.t % cfg.guard_window == 0:
            clean = self.window_ok & (self.cooldown == 0)
            good = torch.from_numpy(clean)[:, None]
            mean_cost = self.window_cost / cfg.guard_window
            better = torch.from_numpy(clean & (mean_cost < self.best_cost))[:, None]
            self.theta_best = torch.where(better, self.theta_candidate, self.theta_best)
            self.best_cost = np.where(better[:, 0].numpy(), mean_cost, self.best_cost)
            self.window_cost[:] = 0.0
            self.theta_safe = torch.where(good, self.theta_recent, self.theta_safe)
            self.theta_recent = torch.where(good, self.theta_candidate, self.theta_recent)
            self.theta_candidate = self.theta.cpu().clone()
            self.window_ok[:] = True

    def _log(self) -> None:
        T = self.t
        window = {k: np.stack(self._records[k][-100:], axis=1) for k in ("stage_cost", "td_abs")}
        th = self.theta.cpu().numpy()
        with np.errstate(invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)   # all-NaN windows (lost runs, no update yet)
            vals = {
                "charts/stage_cost": self._records["stage_cost"][-1],
                "charts/stage_cost_ma100": window["stage_cost"].mean(1),
                "losses/td_abs_ma100": np.nanmean(np.where(np.isfinite(window["td_abs"]), window["td_abs"], np.nan), 1)
                if np.isfinite(window["td_abs"]).any() else np.full(self.R, np.nan),
                "losses/model_residual": self._records["model_residual"][-1],
                "params/param_error": self._records["param_error"][-1],
                "steps/dq_norm": self._records["dq_norm"][-1],
                "steps/df_norm": self._records["df_norm"][-1],
                "steps/step_norm": self._records["step_norm"][-1],
                "charts/solver_failures": self.solver_failures.astype(np.float64),
                "charts/rejected_steps": self.rejected_steps.astype(np.float64),
                "charts/rollbacks": self.rollbacks.astype(np.float64),
            }
        for name, shape in PARAM_SHAPES.items():
            sl = param_index(name)
            for j in range(sl.stop - sl.start):
                vals[f"params/{name}_{j}"] = th[:, sl.start + j]
        self.loggers.scalars(T, vals)

    def run(self, steps: Optional[int] = None, callback: Optional[Callable[["Trainer"], None]] = None) -> History:
        """Run until ``steps`` (default ``config.steps``) closed-loop steps are done; returns the history.

        ``callback(trainer)`` is called after every step (e.g. a progress bar).
        """
        steps = self.config.steps if steps is None else int(steps)
        while self.t < steps:
            self.step()
            if callback is not None:
                callback(self)
        if self.loggers is not None:
            self.loggers.flush()
        return self.history()

    def history(self) -> History:
        def stack(key):
            return (np.stack(self._records[key], axis=1) if self._records[key]
                    else np.zeros((self.R, 0)))
        return History(
            stage_cost=stack("stage_cost"), td_abs=stack("td_abs"), param_error=stack("param_error"),
            model_residual=stack("model_residual"), dq_norm=stack("dq_norm"), df_norm=stack("df_norm"),
            step_norm=stack("step_norm"), states=np.stack(self._states, axis=1), actions=stack("actions"),
            solver_failures=self.solver_failures.copy(), rejected_steps=self.rejected_steps.copy(),
            theta=self.theta.cpu().numpy().copy(), rollbacks=self.rollbacks.copy(),
            terminated_at=self.terminated_at.copy())

    def hparams(self) -> List[Dict[str, object]]:
        """One hyperparameter dict per run (the config plus the run's scenario, strategy and seed)."""
        base = {k: (v if isinstance(v, (int, float, str, bool)) else str(v)) for k, v in asdict(self.config).items()}
        return [dict(base, scenario=r.scenario, strategy=r.strategy, seed=r.seed) for r in self.runs]

    # ---- checkpoints ---------------------------------------------------------------------------
    def state_dict(self) -> Dict[str, object]:
        """Everything needed to continue bit for bit: parameters, plant states, transition buffers,
        every RNG state, counters and the recorded history (whose length is the logs' position)."""
        return {
            "format": 1, "t": self.t, "stored": self.stored,
            "runs": [(r.scenario, r.strategy, r.seed) for r in self.runs],
            "config": asdict(self.config), "mpc_config": asdict(self.mpc_config),
            "theta": self.theta.cpu().clone(), "state": self.state.clone(), "plan": self.plan.clone(),
            "plant_state": self.plant.state.clone(), "plant_rng": self.plant.get_rng_state(),
            "explore_rng": [g.bit_generator.state for g in self.explore_rngs],
            "fault_rng": self.fault_rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
            "buffers": {k: getattr(self, k).clone() for k in ("buf_s", "buf_a", "buf_c", "buf_s2", "buf_active")},
            "last_active": None if self.last_active is None else self.last_active.clone(),
            "solver_failures": self.solver_failures.copy(), "rejected_steps": self.rejected_steps.copy(),
            "guard": {"theta_safe": self.theta_safe.clone(), "theta_candidate": self.theta_candidate.clone(),
                      "theta_recent": self.theta_recent.clone(), "theta_best": self.theta_best.clone(),
                      "best_cost": self.best_cost.copy(), "window_cost": self.window_cost.copy(),
                      "cost_ring": self.cost_ring.copy(), "cost_count": self.cost_count.copy(),
                      "window_ok": self.window_ok.copy(), "step_scale": self.step_scale.clone(),
                      "cooldown": self.cooldown.copy(), "rollbacks": self.rollbacks.copy(),
                      "alive": self.alive.copy(), "terminated_at": self.terminated_at.copy()},
            "records": {k: [v.copy() for v in vals] for k, vals in self._records.items()},
            "states": [x.copy() for x in self._states],
        }

    def load_state_dict(self, sd: Dict[str, object]) -> None:
        """Restore a :meth:`state_dict` taken from a trainer with the same runs and batch size."""
        runs = [tuple(r) for r in sd["runs"]]
        mine = [(r.scenario, r.strategy, r.seed) for r in self.runs]
        if runs != mine:
            raise ValueError(f"checkpoint holds runs {runs[:3]}... but this trainer has {mine[:3]}...; they must match")
        if sd["config"]["batch_size"] != self.config.batch_size:
            raise ValueError(f"checkpoint batch_size {sd['config']['batch_size']} differs from {self.config.batch_size}")
        self.t, self.stored = int(sd["t"]), int(sd["stored"])
        self.theta = sd["theta"].clone().to(self.device)
        self.state, self.plan = sd["state"].clone(), sd["plan"].clone()
        self.plant.state = sd["plant_state"].clone()
        self.plant.set_rng_state(sd["plant_rng"])
        for g, st in zip(self.explore_rngs, sd["explore_rng"]):
            g.bit_generator.state = st
        self.fault_rng.bit_generator.state = sd["fault_rng"]
        torch.set_rng_state(sd["torch_rng"])
        for k, v in sd["buffers"].items():
            setattr(self, k, v.clone())
        last = sd.get("last_active")
        self.last_active = None if last is None else last.clone()
        self.solver_failures = sd["solver_failures"].copy()
        self.rejected_steps = sd["rejected_steps"].copy()
        g = sd.get("guard")
        if g is not None:
            self.theta_safe, self.theta_candidate = g["theta_safe"].clone(), g["theta_candidate"].clone()
            self.theta_recent = g["theta_recent"].clone()
            self.theta_best, self.best_cost = g["theta_best"].clone(), g["best_cost"].copy()
            self.window_cost = g["window_cost"].copy()
            self.cost_ring, self.cost_count = g["cost_ring"].copy(), g["cost_count"].copy()
            self.window_ok, self.step_scale = g["window_ok"].copy(), g["step_scale"].clone()
            self.cooldown, self.rollbacks = g["cooldown"].copy(), g["rollbacks"].copy()
            self.alive, self.terminated_at = g["alive"].copy(), g["terminated_at"].copy()
        self._records = {k: [v.copy() for v in vals] for k, vals in sd["records"].items()}
        self._states = [x.copy() for x in sd["states"]]

    def save_checkpoint(self, path: str) -> str:
        """Write :meth:`state_dict` to ``path`` atomically (temporary file, fsync, rename)."""
        folder = os.path.dirname(os.path.abspath(path))
        os.makedirs(folder, exist_ok=True)
        tmp = os.path.join(folder, f".tmp-{os.path.basename(path)}-{os.getpid()}")
        with open(tmp, "wb") as fh:
            torch.save(self.state_dict(), fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        return path

    def close(self) -> None:
        if self.loggers is not None:
            self.loggers.close()


def load_checkpoint(path: str) -> Dict[str, object]:
    """Read a checkpoint written by :meth:`Trainer.save_checkpoint`."""
    if os.path.isdir(path):
        path = os.path.join(path, "trainer.pt")
    if not os.path.isfile(path):
        raise ValueError(f"no checkpoint at {path!r} (expected a file written by --checkpoint-every)")
    return torch.load(path, weights_only=False)
