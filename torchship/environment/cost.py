r"""Baseline stage cost L(s, a) of the MDP (paper Section "Simulation").

.. math::

    L(s, a) = \underbrace{|X u| + |Y v| + |N r|}_{\text{power}}
            + \underbrace{T}_{\text{time}}
            + \underbrace{c^\top \max(0, h(p) + d)}_{\text{obstacles}},
    \qquad \tau = [X, Y, N]^\top = T_{alloc}\, a \ \ (\text{eq. tau}),

with :math:`h = [h_1, \dots, h_{N_o}]` the obstacle functions of eq. obs (``h <= 0`` safe), the
danger distance d (a margin on h: the penalty starts before contact) and one weight
:math:`c_j` per obstacle.  The power term is the mechanical power of the thrust along the
body-frame velocity :math:`\nu = [u, v, r]` of the state where the action is applied; it is in
watts, and T (``Mission.time_penalty``) is in the same units per control period, so their
ratio sets the time/energy trade-off.  Closed-loop performance is :math:`\sum_k L(s_k, a_k)`
(undiscounted, gamma = 1).  This L is the RL cost only; the MPC has its own stage cost.

The terms are returned separately and ``total`` is computed as ``power + time + obstacle``, so
the parts add up to it exactly in floating point.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import torch
from torch import Tensor

from torchship.environment._checks import as_tensor
from torchship.environment.obstacles import obstacles_h
from torchship.vessel import CyberShip2

if TYPE_CHECKING:
    from torchship.environment.mission import Mission

__all__ = ["StageCost", "stage_cost"]

_DEFAULT_VESSEL: CyberShip2 | None = None


class StageCost(NamedTuple):
    """The parts of L(s, a), each a tensor over the batch dims; total = power + time + obstacle."""

    total: Tensor
    power: Tensor
    time: Tensor
    obstacle: Tensor

    def as_floats(self) -> dict[str, float]:
        """{name: float} for a single (unbatched) cost, e.g. for logging or an env's info."""
        return {name: float(value) for name, value in self._asdict().items()}


def _default_vessel() -> CyberShip2:
    # built once: the allocation matrix is all the cost needs, and it does not change
    global _DEFAULT_VESSEL
    if _DEFAULT_VESSEL is None:
        _DEFAULT_VESSEL = CyberShip2()
    return _DEFAULT_VESSEL


def stage_cost(state: Tensor, action: Tensor, mission: Mission, vessel: CyberShip2 | None = None) -> StageCost:
    """L(s, a) and its parts for state [..., 6] and thrust [..., 3] (broadcast), differentiable.

    Args:
        state: [x, y, psi, u, v, r]; the cost is evaluated where the action is applied.
        action: thrust [f1, f2, f3] in N (bounds are not checked here; the env checks them).
        mission: provides obstacles, ``time_penalty`` T, ``danger_distance`` d and
            ``obstacle_weights`` c.
        vessel: the allocation (eq. tau) to use; the default Cybership II if None.
    """
    s = as_tensor(state, "state", 6)
    a = as_tensor(action, "action", 3)
    vessel = _default_vessel() if vessel is None else vessel
    tau = vessel.allocate(a)
    batch = torch.broadcast_shapes(s.shape[:-1], tau.shape[:-1])
    s, tau = s.expand(*batch, 6), tau.expand(*batch, 3)
    power = (tau * s[..., 3:]).abs().sum(-1)
    time = torch.full_like(power, mission.time_penalty)
    h = obstacles_h(mission.obstacles, s[..., :2])
    weights = mission.obstacle_weights.to(h)
    obstacle = (weights * torch.clamp(h + mission.danger_distance, min=0.0)).sum(-1)
    return StageCost(power + time + obstacle, power, time, obstacle)
