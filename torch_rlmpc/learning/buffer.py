"""The replay buffer of the online loop: the last ``capacity`` transitions of every run."""
from __future__ import annotations

from typing import Dict, Optional

import torch
from torch import Tensor

from torch_rlmpc.validation import check_entry_dict, check_entry_integer, check_entry_tensor, entry_error


class ReplayBuffer:
    """A ring of the newest transitions ``(s, a, cost, s')`` of R runs, with the active sets of the
    policy solves that chose each action (the warm starts of the update's Q and V solves) and, for
    an SQP (``horizon`` given), their plans ``(R, B, N, nu)`` (the first iterates of those solves).

    Args:
        runs: R; capacity: B transitions per run; nx, nu: sizes; m: rows of a policy QP;
        horizon: N to keep the plans, or None (one QP needs no first iterate).
    """

    def __init__(self, runs: int, capacity: int, nx: int, nu: int, m: int, dtype=torch.float64,
                 horizon: Optional[int] = None):
        R, B = runs, capacity
        self.capacity = B
        self.s = torch.zeros(R, B, nx, dtype=dtype)
        self.a = torch.zeros(R, B, nu, dtype=dtype)
        self.cost = torch.zeros(R, B, dtype=dtype)
        self.s2 = torch.zeros(R, B, nx, dtype=dtype)
        self.active = torch.zeros(R, B, m, dtype=torch.bool)
        self.plans = None if horizon is None else torch.zeros(R, B, horizon, nu, dtype=dtype)
        self.stored = 0

    @property
    def full(self) -> bool:
        return self.stored >= self.capacity

    @property
    def newest(self) -> int:
        """Slot of the newest transition."""
        return (self.stored - 1) % self.capacity

    def add(self, s: Tensor, a: Tensor, cost: Tensor, s2: Tensor, active: Tensor, plan: Optional[Tensor] = None) -> None:
        """Store one transition per run: ``s (R, nx)``, ``a (R, nu)``, ``cost (R,)``, ``s2 (R, nx)``,
        ``active (R, m)`` (the policy solve's active set at s), ``plan (R, N, nu)`` (its inputs; kept
        when the buffer keeps plans)."""
        k = self.stored % self.capacity
        self.s[:, k], self.a[:, k], self.cost[:, k], self.s2[:, k] = s, a, cost, s2
        self.active[:, k] = active
        if self.plans is not None:
            self.plans[:, k] = plan
        self.stored += 1

    def next_slots(self) -> Tensor:
        """``(B,)`` for each slot, the slot holding the policy solve at its s' (the next transition's
        s); the newest transition has none yet and uses its own."""
        B, newest = self.capacity, self.newest
        return torch.tensor([k if k == newest else (k + 1) % B for k in range(B)])

    def plan_warm_starts(self):
        """The first iterates ``(R B, N, nu)`` of an update's SQP solves, or ``(None, None)`` without
        plans: for Q(s, a) the plan at s (its u_0 is replaced by a), for V(s') the plan at s' (the
        next transition's; the newest transition's own plan shifted by one step)."""
        if self.plans is None:
            return None, None
        R, B, N, nu = self.plans.shape
        nxt = self.plans[:, self.next_slots()].clone()
        own = self.plans[:, self.newest]
        nxt[:, self.newest] = torch.cat([own[:, 1:], own[:, -1:]], dim=1)
        return self.plans.reshape(R * B, N, nu), nxt.reshape(R * B, N, nu)

    def state_dict(self) -> Dict[str, object]:
        plans = {} if self.plans is None else {"plans": self.plans.clone()}
        return {"s": self.s.clone(), "a": self.a.clone(), "cost": self.cost.clone(), "s2": self.s2.clone(),
                "active": self.active.clone(), "stored": self.stored, **plans}

    @staticmethod
    def check_state(sd, runs: int, capacity: int, nx: int, nu: int, m: int, t: Optional[int] = None,
                    horizon: Optional[int] = None) -> None:
        """Validate a :meth:`state_dict` of a buffer of these sizes (``t``: the steps done, which bound
        ``stored``; None: unbounded; ``horizon``: the plans' N, None: a buffer without plans). Raises
        ValueError naming the entry (``buffer.s``, ...)."""
        R, B, f64 = runs, capacity, torch.float64
        buf = check_entry_dict("buffer", sd)
        for k, shape, dt in (("s", (R, B, nx), f64), ("a", (R, B, nu), f64), ("cost", (R, B), f64),
                             ("s2", (R, B, nx), f64), ("active", (R, B, m), torch.bool)):
            check_entry_tensor(f"buffer.{k}", buf.get(k), shape, dt)
        if horizon is not None:
            check_entry_tensor("buffer.plans", buf.get("plans"), (R, B, horizon, nu), f64)
        check_entry_integer("buffer.stored", buf.get("stored"))
        if t is not None and buf["stored"] > t:
            raise entry_error("buffer.stored", f"({buf['stored']}) is more than the steps done ({t})")

    def load_state_dict(self, sd: Dict[str, object]) -> None:
        """Restore a :meth:`state_dict` of a buffer of the same sizes (checked first: :meth:`check_state`)."""
        R, B, nx = self.s.shape
        horizon = None if self.plans is None else self.plans.shape[2]
        self.check_state(sd, R, B, nx, self.a.shape[-1], self.active.shape[-1], horizon=horizon)
        for k in ("s", "a", "cost", "s2", "active") + (() if horizon is None else ("plans",)):
            setattr(self, k, sd[k].clone())
        self.stored = int(sd["stored"])
