r"""One guarded Q-learning step on theta (paper eq. Qlearning) with any ``torch.optim`` optimiser.

.. math::

    \ell(\theta) = \tfrac12 \delta^2,\quad
    \delta = L + \gamma\,\mathrm{sg}[V_\theta(s_+)] - Q_\theta(s, a)
    \ \Rightarrow\ \nabla_\theta \ell = -\delta\, \nabla_\theta Q_\theta(s, a),

so ``SGD(lr=alpha)`` gives exactly :math:`\theta \leftarrow \theta + \alpha \delta \nabla_\theta Q`;
Adam, RMSprop, momentum ... use the same gradient.  After the optimiser step the parameters are
projected onto their feasible set (``MPCParameters.project_``: theta^h >= 0, weights > 0): the
paper's update with positivity kept by projection rather than reparametrisation.

Every step is guarded, and a guarded-out step changes nothing (theta and the optimiser's state
are untouched) and is counted by reason:

- ``solve_failed``: an MPC solve behind Q or V did not converge (its value is no KKT point, so
  neither delta nor the envelope gradient means anything);
- ``nonfinite_delta`` / ``nonfinite_grad``: NaN or inf in delta or in any gradient;
- ``no_gradient``: Q has no autograd path to the optimiser's parameters;
- ``nonfinite_theta``: the step itself produced NaN/inf (e.g. a diverging learning rate);
  theta and the optimiser state are rolled back.

Optional gradient-norm clipping (``max_grad_norm``) rescales the gradient of each of the
optimiser's parameter groups to at most that norm: with one group, the whole gradient; with
one group per part of theta (their own learning rates), each part separately -- the parts
have different units (theta^h in h's units, weights in cost per m^2 ...), and one joint norm
would let the largest decide every other part's step.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from torchship.rl.base import (
    Learner,
    Transition,
    UpdateResult,
    check_learner,
    check_max_norm,
    clip_per_group,
    guarded_step,
    total_norm,
)
from torchship.rl.td import td_error, td_loss

__all__ = ["QLearningUpdate", "TDLearner", "UpdateResult", "SKIP_REASONS", "clip_per_group", "guarded_step", "check_learner"]

SKIP_REASONS = ("solve_failed", "nonfinite_delta", "nonfinite_grad", "no_gradient", "nonfinite_theta")


class TDLearner(Learner):
    """A learner from TD errors: called ``learner(cost, q, v_next, ok=..., terminal=...)`` per transition.

    The guards every TD learner shares run in :meth:`__call__`; a transition that passes them
    goes to the subclass's :meth:`_from_td`.
    """

    count_keys = ("applied", *SKIP_REASONS)

    def learn(self, transition: Transition) -> UpdateResult:
        """One transition from a loop (its cost, Q and V(s+))."""
        t = transition
        return self(t.cost, t.q, t.v_next, ok=t.ok, terminal=t.terminal)

    def __call__(
        self,
        cost: Tensor | float,
        q: Tensor,
        v_next: Tensor | float,
        *,
        ok: bool = True,
        terminal: bool = False,
    ) -> UpdateResult:
        """One transition from its L(s, a), Q_theta(s, a) (with autograd to theta) and V_theta(s+).

        ``ok``: every solve behind ``q`` and ``v_next`` converged.  ``terminal``: s+ ends the
        episode (V(s+) = 0).
        """
        with torch.no_grad():
            delta = float(td_error(cost, v_next, q.detach(), self.gamma, terminal))
        if not ok:
            return self._skip("solve_failed", delta)
        if not math.isfinite(delta):
            return self._skip("nonfinite_delta", delta)
        params = [p for p in self.params if p.requires_grad]
        if not q.requires_grad or not params:
            return self._skip("no_gradient", delta)
        return self._from_td(cost, q, v_next, terminal, delta, params)

    def _from_td(self, cost: Tensor | float, q: Tensor, v_next: Tensor | float, terminal: bool, delta: float,
                 params: list[Tensor]) -> UpdateResult:
        """What the learner does with a guarded transition (TD error ``delta``, learned ``params``)."""
        raise NotImplementedError


class QLearningUpdate(TDLearner):
    """theta <- optimiser step on 0.5 delta^2, then ``project()``; unsafe steps are skipped.

    Args:
        optimizer: any ``torch.optim.Optimizer`` over (a part of) theta.
        project: called after each applied step (e.g. ``mpc.theta.project_``), or None.
        gamma: the MDP discount in (0, 1].
        max_grad_norm: clip each parameter group's gradient 2-norm to this (> 0), or None.
    """

    def __init__(
        self,
        optimizer: torch.optim.Optimizer,
        *,
        project: Callable[[], None] | None = None,
        gamma: float = 1.0,
        max_grad_norm: float | None = None,
    ) -> None:
        super().__init__(optimizer, project=project, gamma=gamma)
        self.max_grad_norm = check_max_norm("max_grad_norm", max_grad_norm)

    def _from_td(self, cost: Tensor | float, q: Tensor, v_next: Tensor | float, terminal: bool, delta: float,
                 params: list[Tensor]) -> UpdateResult:
        """The gradient of 0.5 delta^2, its norm, the shared step."""
        loss = td_loss(td_error(cost, v_next, q, self.gamma, terminal))
        grads = torch.autograd.grad(loss, params, allow_unused=True)
        if all(g is None for g in grads):
            return self._skip("no_gradient", delta)
        grads = [torch.zeros_like(p) if g is None else g for p, g in zip(params, grads)]
        norm = total_norm(grads)
        if not math.isfinite(norm):
            return self._skip("nonfinite_grad", delta, norm)
        return self._apply(params, grads, delta, norm, self.max_grad_norm)
