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

import copy
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from torchship.rl.td import td_error, td_loss

__all__ = ["QLearningUpdate", "UpdateResult", "SKIP_REASONS", "clip_per_group", "guarded_step"]

SKIP_REASONS = ("solve_failed", "nonfinite_delta", "nonfinite_grad", "no_gradient", "nonfinite_theta")


def clip_per_group(optimizer: torch.optim.Optimizer, params: list[Tensor], grads: list[Tensor],
                   max_norm: float) -> tuple[list[Tensor], bool]:
    """Each of the optimiser's parameter groups' gradient scaled to a 2-norm of at most
    ``max_norm``; returns the gradients and whether any group was scaled."""
    group_of = {id(p): i for i, g in enumerate(optimizer.param_groups) for p in g["params"]}
    sq: dict[int, float] = {}
    for p, g in zip(params, grads):
        sq[group_of[id(p)]] = sq.get(group_of[id(p)], 0.0) + float((g * g).sum())
    scale = {i: min(1.0, max_norm / math.sqrt(v)) if v > 0 else 1.0 for i, v in sq.items()}
    return [g * scale[group_of[id(p)]] for p, g in zip(params, grads)], any(c < 1.0 for c in scale.values())


def check_learner(optimizer: torch.optim.Optimizer, gamma: float) -> None:
    """The arguments every learner shares: a torch optimiser and the discount in (0, 1]."""
    if not isinstance(optimizer, torch.optim.Optimizer):
        raise ValueError(f"optimizer must be a torch.optim.Optimizer, got {type(optimizer).__name__}")
    if not 0.0 < float(gamma) <= 1.0:
        raise ValueError(f"gamma must be in (0, 1], got {gamma}")


def guarded_step(optimizer: torch.optim.Optimizer, params: list[Tensor], grads: list[Tensor],
                 project: Callable[[], None] | None) -> bool:
    """One optimiser step with ``p.grad = g``, then ``project()``.  A step that leaves any of
    the optimiser's parameters NaN/inf is rolled back (the parameters and the optimiser's
    state as they were) and False returned."""
    saved_params = [p.detach().clone() for p in params]
    saved_opt = copy.deepcopy(optimizer.state_dict())
    optimizer.zero_grad(set_to_none=True)
    for p, g in zip(params, grads):
        p.grad = g
    optimizer.step()
    optimizer.zero_grad(set_to_none=True)
    if project is not None:
        project()
    if not all(bool(torch.isfinite(p).all()) for g in optimizer.param_groups for p in g["params"]):
        with torch.no_grad():
            for p, s in zip(params, saved_params):
                p.copy_(s)
        optimizer.load_state_dict(saved_opt)
        return False
    return True


@dataclass(frozen=True)
class UpdateResult:
    """What one call did. ``delta`` is NaN when it could not be formed; ``grad_norm`` is the
    norm before clipping (NaN when no gradient was taken)."""

    delta: float
    applied: bool
    skipped: str | None
    grad_norm: float
    clipped: bool


class QLearningUpdate:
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
        check_learner(optimizer, gamma)
        if max_grad_norm is not None and not (math.isfinite(max_grad_norm) and max_grad_norm > 0):
            raise ValueError(f"max_grad_norm must be > 0 (or None), got {max_grad_norm}")
        self.optimizer, self.project = optimizer, project
        self.gamma = float(gamma)
        self.max_grad_norm = None if max_grad_norm is None else float(max_grad_norm)
        self.counts: dict[str, int] = {"applied": 0, **{r: 0 for r in SKIP_REASONS}}

    @property
    def params(self) -> list[Tensor]:
        return [p for g in self.optimizer.param_groups for p in g["params"]]

    def __call__(
        self,
        cost: Tensor | float,
        q: Tensor,
        v_next: Tensor | float,
        *,
        ok: bool = True,
        terminal: bool = False,
    ) -> UpdateResult:
        """One step from the transition's L(s, a), Q_theta(s, a) and V_theta(s+).

        ``ok``: every solve behind ``q`` and ``v_next`` converged.  ``terminal``: s+ ends the
        episode (V(s+) = 0).
        """
        with torch.no_grad():
            delta_value = float(td_error(cost, v_next, q.detach(), self.gamma, terminal))
        if not ok:
            return self._skip("solve_failed", delta_value)
        if not math.isfinite(delta_value):
            return self._skip("nonfinite_delta", delta_value)
        params = [p for p in self.params if p.requires_grad]
        if not q.requires_grad or not params:
            return self._skip("no_gradient", delta_value)
        loss = td_loss(td_error(cost, v_next, q, self.gamma, terminal))
        grads = torch.autograd.grad(loss, params, allow_unused=True)
        if all(g is None for g in grads):
            return self._skip("no_gradient", delta_value)
        grads = [torch.zeros_like(p) if g is None else g for p, g in zip(params, grads)]
        norm = float(torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads])))
        if not math.isfinite(norm):
            return self._skip("nonfinite_grad", delta_value, norm)
        clipped = False
        if self.max_grad_norm is not None:
            grads, clipped = clip_per_group(self.optimizer, params, grads, self.max_grad_norm)
        if not guarded_step(self.optimizer, params, grads, self.project):
            return self._skip("nonfinite_theta", delta_value, norm)
        self.counts["applied"] += 1
        return UpdateResult(delta_value, True, None, norm, clipped)

    def _skip(self, reason: str, delta: float, norm: float = math.nan) -> UpdateResult:
        self.counts[reason] += 1
        return UpdateResult(delta, False, reason, norm, False)

    # ------------------------------------------------------------------ checkpointing
    def state_dict(self) -> dict[str, Any]:
        """The counters (the optimiser checkpoints itself)."""
        return {"counts": dict(self.counts)}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        counts = dict(state["counts"])
        if set(counts) != set(self.counts):
            raise ValueError(f"counts must have the keys {sorted(self.counts)}, got {sorted(counts)}")
        self.counts = {k: int(v) for k, v in counts.items()}
