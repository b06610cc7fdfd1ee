"""The hand-over to the terminal controller: when learning on a mission stops
(:func:`predicts_target`: the nominal prediction ends on the target) and how the terminal
controller takes over (:func:`sync_terminal_controller`: the learned theta with its terminal
and position weights raised; :func:`hand_over`: its first solve, warm from the learning MPC's
plan).

Apart from the training loop, which only decides when to call these (training and evaluation
alike), and because ``scripts/terminal_approach.py`` builds its variants of the terminal
controller with :func:`sync_terminal_controller` too.
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchship.environment import Mission
from torchship.mpc import QuadraticTerminalCost, ScenarioTreeMPC, Solution
from trainers.observed_model import ObservedModel

__all__ = ["sync_terminal_controller", "hand_over", "predicts_target"]


@torch.no_grad()
def sync_terminal_controller(term: ScenarioTreeMPC, mpc: ScenarioTreeMPC, scale: float,
                             position_weights: Tensor | None = None) -> None:
    """The terminal controller: the learned theta, quadratic terminal weights times ``scale``
    and, if given, the stage position weights (x, y) of scenario k set to ``position_weights[k]``."""
    term.theta.load_state_dict(mpc.theta.state_dict())
    if scale != 1.0 and isinstance(term.theta.terminal_cost, QuadraticTerminalCost):
        term.theta.terminal_cost.weights.mul_(scale)
    if position_weights is not None:
        term.theta.state_weights[:, :2] = position_weights[:, None]


def hand_over(term: ScenarioTreeMPC, mpc: ScenarioTreeMPC, model: ObservedModel, state: Tensor, v: Solution,
              scale: float, position_weights: Tensor | None) -> Solution:
    """Learning stops: the terminal controller gets the learned theta (terminal weights
    scaled, position weights set) and solves V(s_k) warm from the learning MPC's plan."""
    sync_terminal_controller(term, mpc, scale, position_weights)
    return model.value(term, state, "terminal", warm_start=v)


def predicts_target(sol: Solution, mission: Mission) -> bool:
    """The nominal scenario's terminal position lies within the target radius."""
    p = sol.states[0, -1, :2].detach()
    return float(torch.linalg.vector_norm(p - mission.target)) < mission.target_radius
