"""The pathwise learner's window (:class:`PathwiseWindow`): the closed loop's stage costs and
states with their graph to theta over K steps, and the steps that feed it -- each transition
into the critic, each learning step's cost and state chained through the plant's Jacobians,
and the learner's step on the window when it closes.

Apart from the training loop because only ``trainer.method: pathwise`` needs it: the loop
opens a window per learning phase and hands it each transition.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from torchship.environment import Mission, ShipEnv
from torchship.environment.cost import stage_cost
from torchship.mpc import ScenarioTreeMPC, Solution
from torchship.rl import PathwiseUpdate, UpdateResult
from trainers.observed_model import ObservedModel

__all__ = ["PathwiseWindow"]


class PathwiseWindow:
    """A pathwise learner's open window: the summed stage costs with their graph, the state
    s_k with its graph (None at the window's start: ds/dtheta = 0 there), the steps, and the
    first reason its gradient cannot be trusted (a failed acting solve, a non-finite plant
    Jacobian), None while there is none.

    ``learner`` is the :class:`~torchship.rl.PathwiseUpdate` the window feeds, ``steps`` K, the
    steps per window (0: the whole learning phase).
    """

    def __init__(self, learner: PathwiseUpdate, steps: int) -> None:
        self.learner, self.steps = learner, steps
        self.reset()

    def reset(self) -> None:
        self.cost: Tensor = torch.zeros((), dtype=torch.float64)
        self.state: Tensor | None = None
        self.length, self.failure = 0, None

    def add(self, cost: Tensor, failure: str | None) -> None:
        self.cost = self.cost + cost
        self.length += 1
        if failure is not None:
            self.fail(failure)

    def fail(self, reason: str) -> None:
        self.failure = self.failure or reason

    def critic_step(self, mission: Mission, s: Tensor, cost: float, s_next: Tensor, terminated: bool,
                    truncated: bool, update: UpdateResult | None) -> UpdateResult:
        """The transition into the pathwise learner's critic; the step record's delta is the
        critic's TD error of it (``update``: an update closed at this step, if any)."""
        critic = self.learner.critic
        td = critic.td_error(s, mission.target, cost, s_next, terminal=terminated)
        critic.add(s, mission.target, cost, s_next, terminal=terminated, truncated=truncated)
        if update is None:
            return UpdateResult(td, False, None, math.nan, False)
        return dataclasses.replace(update, delta=td)

    def step(self, mpc: ScenarioTreeMPC, model: ObservedModel, mission: Mission, env: ShipEnv,
             v: Solution, source: str, pi: Tensor, a: Tensor, s: Tensor, s_next: Tensor,
             info: Mapping[str, Any], terminated: bool, truncated: bool,
             update: UpdateResult) -> tuple[Solution | None, UpdateResult]:
        """The transition s_k -> s_{k+1} with autograd (the MPC's action, the plant's Jacobians,
        L) into the window; at its end the learner's step on the window's cost with the critic's
        tail.  Returns the solve that acts at s_{k+1} (from s_{k+1} with its graph) and the step's
        update record."""
        lo, hi = mpc.vessel.a_min, mpc.vessel.a_max
        s_g = s if self.state is None else self.state
        # the MPC's action with its graph (the applied one's values: a - pi is exploration)
        a_g = torch.minimum(torch.maximum(v.action, lo), hi) + (a - pi) if source == "solve" else a
        self.add(stage_cost(s_g, a_g, mission, env.vessel).total, None if source == "solve" else "solve_failed")
        F_s, F_a = env.transition_jacobians(s, a, info["tau_wind"])
        if bool(torch.isfinite(F_s).all() and torch.isfinite(F_a).all()):
            s_next_g = s_next + F_s @ (s_g - s_g.detach()) + F_a @ (a_g - a_g.detach())
        else:  # NaN * 0 is NaN: a non-finite Jacobian would poison the state's values, so no chain
            s_next_g = s_next
            self.fail("nonfinite_jacobian")
        full = self.steps and self.length >= self.steps
        if terminated or truncated or full:
            closed = self.close(s_next_g, mission, terminal=terminated)
            update = dataclasses.replace(closed, delta=update.delta)
        else:
            self.state = s_next_g
        if terminated or truncated:
            return None, update
        return model.value(mpc, s_next if self.state is None else self.state, "learn"), update

    def close(self, end_state: Tensor, mission: Mission, *, terminal: bool) -> UpdateResult:
        """The pathwise learner's step on the window (its graph then released)."""
        result = self.learner.learn_window(self.cost, end_state, mission.target, terminal=terminal,
                                           ok=self.failure is None, failure=self.failure or "solve_failed")
        self.reset()
        return result
