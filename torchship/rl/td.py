r"""The temporal-difference error of Q-learning (paper eq. Qlearning).

.. math::

    \delta_k = L(s_k, a_k) + \gamma\, V_\theta(s_{k+1}) - Q_\theta(s_k, a_k),
    \qquad \theta \leftarrow \theta + \alpha\, \delta_k\, \nabla_\theta Q_\theta(s_k, a_k).

The update is a *semi-gradient* step: the bootstrap target :math:`L + \gamma V_\theta(s_+)` is
held fixed.  :func:`td_error` therefore detaches ``v_next``, and :func:`td_loss`
:math:`\tfrac12 \delta^2` has :math:`\nabla_\theta = -\delta \nabla_\theta Q`, so one step of
``torch.optim.SGD(lr=alpha)`` on it is exactly the paper's update; any other optimiser uses the
same gradient.

``gamma`` here is the MDP's discount (the RL one), not the MPC's ``theta.gamma``; the paper takes
both equal to 1 (an episodic task).  On a *terminal* transition (the episode ends in the target
set) the value of :math:`s_+` is 0 by definition, so only :math:`L - Q` remains.  A time-limit
truncation is not terminal: :math:`s_+` still has a value, and it is bootstrapped.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["td_error", "td_loss"]


def _scalar(x: Tensor | float, name: str, like: Tensor | None = None) -> Tensor:
    t = x if isinstance(x, Tensor) else torch.tensor(float(x), dtype=torch.float64 if like is None else like.dtype)
    if t.numel() != 1:
        raise ValueError(f"{name} must be a scalar, got shape {tuple(t.shape)}")
    return t.reshape(())


def td_error(
    cost: Tensor | float,
    v_next: Tensor | float,
    q: Tensor,
    gamma: float = 1.0,
    terminal: bool = False,
) -> Tensor:
    """delta = L + gamma * V(s+) - Q(s, a) as a 0-dim tensor with autograd through ``q`` only.

    Args:
        cost: the baseline stage cost L(s, a) (a number or a 0-dim tensor; detached).
        v_next: V_theta(s+) (detached here: the TD target is held fixed).
        q: Q_theta(s, a), with autograd to theta.
        gamma: the MDP discount in (0, 1].
        terminal: s+ ends the episode (its value is 0); a truncation is not terminal.
    """
    if not 0.0 < float(gamma) <= 1.0:
        raise ValueError(f"gamma must be in (0, 1], got {gamma}")
    q = _scalar(q, "q")
    cost_t = _scalar(cost, "cost", q).detach().to(q.dtype)
    target = cost_t
    if not terminal:
        target = cost_t + float(gamma) * _scalar(v_next, "v_next", q).detach().to(q.dtype)
    return target - q


def td_loss(delta: Tensor) -> Tensor:
    """0.5 * delta^2: its gradient is -delta * grad Q (the TD target being detached)."""
    return 0.5 * delta * delta
