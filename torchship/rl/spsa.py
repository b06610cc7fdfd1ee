r"""Closed-loop gradient estimate by simultaneous perturbation (SPSA) with common random
numbers: theta moves where the closed-loop cost J itself falls (pure torch, no I/O).

The paper's learning goal is the closed-loop performance
:math:`J(\theta) = \sum_k L(s_k, \pi_\theta(s_k))` of a mission (eq. Qlearning learns it
through Q_theta; DPG through the policy's sensitivity).  Simultaneous perturbation stochastic
approximation (Spall, IEEE TAC 37(3), 1992) estimates its gradient from two closed-loop
rollouts of the *same mission* at :math:`\theta \pm c \odot \Delta`, :math:`\Delta` a vector
of independent signs:

.. math::

    \widehat{\partial_{u_i} J} = \frac{J(\theta^+) - J(\theta^-)}{u^+_i - u^-_i},
    \qquad \theta^\pm = \mathrm{proj}(\theta \pm c \odot \Delta),

where :math:`u_i` is a perturbed coordinate and :math:`u^+_i - u^-_i = 2 c_i \Delta_i` unless
the projection onto theta's feasible set clipped it.  Both rollouts see the same current, wind
and start (the mission's seed: *common random numbers*), so the difference is the thetas', not
the missions' (docs/design.md, "The training loop").  Its expectation is the gradient of J smoothed over the perturbation
(:math:`\mathbb E[\widehat{\nabla J}] = \nabla J + O(c^2)`), and the other coordinates' terms
average out over the draws of :math:`\Delta`; J needs no derivative (a collision, the arrival
time and the terminal controller's hand-over are all in it), and two rollouts suffice whatever
the number of coordinates.

**Gains.**  The perturbation shrinks as Spall's gain sequence does,
:math:`c_k = c / (k + 1)^\gamma` at the k-th pair (``decay`` = gamma; 0 keeps c).  A fixed c
estimates the slope of the secant over :math:`[\theta - c, \theta + c]`, whose zero lies where
:math:`J(\theta + c) = J(\theta - c)`: for theta^h, whose J is far steeper below the optimum
(collisions) than above it, that is above the optimum by a fraction of c; a shrinking c moves
the zero to J's own.

**Coordinates.**  ``sizes`` gives c per named parameter; :math:`\Delta` has the shape of the
size given and is broadcast over the parameter, so a size of shape [1, n_obs] for theta^h
[M, n_obs] is one coordinate per obstacle shared by the scenarios (their theta^h stay equal),
a scalar one coordinate for the whole tensor, and a 0 entry leaves its coordinate out.  Every
entry a coordinate moves gets that coordinate's estimate as its gradient (so SGD moves the
coordinate by :math:`-\alpha \widehat{\partial_u J}`, and the entries stay tied); entries of
learned parameters that are not perturbed get 0.  The gradient norm (``UpdateResult.grad_norm``
and ``max_grad_norm``'s clipping per parameter group) is over the entries, as every learner's:
a coordinate tied over n entries counts :math:`\sqrt n` times its estimate.

The step :math:`\theta \leftarrow \mathrm{proj}(\theta - \alpha \widehat{\nabla J})` is the torch
optimiser's (``p.grad`` is the estimate), guarded as every learner's
(:func:`~torchship.rl.base.guarded_step`): a non-finite J skips it (``nonfinite_cost``), as
does a non-finite estimate (``nonfinite_estimate``: J+ - J- overflowing a tiny spread), and a
non-finite result is rolled back (``nonfinite_theta``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import torch
from torch import Tensor

from torchship.rl.base import Learner, UpdateResult, check_max_norm, coordinate_scales, total_norm

__all__ = ["SPSAUpdate", "SPSA_SKIP_REASONS"]

SPSA_SKIP_REASONS = ("nonfinite_cost", "nonfinite_estimate", "nonfinite_theta", "no_perturbation")


def _coordinate_spread(spread: Tensor, shape: torch.Size) -> Tensor:
    """theta+ - theta- of each coordinate [shape] from the parameter's entries' [P]: the largest
    in magnitude over the entries a coordinate moves (they are equal unless the projection
    clipped some; the largest is then the unclipped one's; all have the coordinate's sign)."""
    lead = tuple(range(spread.dim() - len(shape)))
    dims = lead + tuple(len(lead) + i for i, n in enumerate(shape) if n == 1)
    if not dims:
        return spread
    hi = spread.amax(dim=dims, keepdim=True)
    lo = spread.amin(dim=dims, keepdim=True)
    return torch.where(hi >= -lo, hi, lo).reshape(shape)


class SPSAUpdate(Learner):
    """theta <- optimiser step on the SPSA estimate of dJ/dtheta from a pair of rollouts.

    Use: ``plus, minus = update.perturb()`` gives the perturbed values of the perturbed
    parameters; run the same mission with each; ``update(J_plus, J_minus)`` takes the step.

    Args:
        optimizer: any ``torch.optim.Optimizer`` over (a part of) theta.
        parameters: name -> parameter tensor (``dict(theta.named_parameters())``): the names
            ``sizes`` uses; each perturbed one must be among the optimiser's.
        sizes: name -> perturbation size c (>= 0, finite, broadcastable to the parameter; its
            shape is the coordinates' shape, see the module docstring), at least one > 0.
        project: called on the live parameters after each step and on each perturbed point
            (e.g. ``theta.project_``), or None.
        seed: seed of the signs' generator.
        max_grad_norm: clip each parameter group's gradient 2-norm to this (> 0), or None.
        decay: gamma >= 0 of the perturbation's gain sequence c / (k + 1)^gamma, k the number of
            pairs taken so far (Spall recommends 0.101; 0: constant c).
    """

    paired_rollouts = True
    needs_q_solve = False
    count_keys = ("applied", *SPSA_SKIP_REASONS)

    def __init__(self, optimizer: torch.optim.Optimizer, parameters: Mapping[str, Tensor],
                 sizes: Mapping[str, Tensor | float], *, project: Callable[[], None] | None = None,
                 seed: int = 0, max_grad_norm: float | None = None, decay: float = 0.0) -> None:
        super().__init__(optimizer, project=project)
        if not (math.isfinite(decay) and decay >= 0):
            raise ValueError(f"decay must be finite and >= 0, got {decay}")
        self.max_grad_norm = check_max_norm("max_grad_norm", max_grad_norm)
        self.sizes = coordinate_scales("sizes", optimizer, parameters, sizes, "perturbation size")
        self.parameters = {name: parameters[name] for name in self.sizes}
        self.decay = float(decay)
        self.generator = torch.Generator().manual_seed(int(seed))
        self._spread: dict[str, Tensor] | None = None  # theta+ - theta- of the pending pair

    @property
    def gain(self) -> float:
        """The factor 1 / (k + 1)^gamma of the next pair's perturbation (k pairs taken so far:
        every applied or skipped update)."""
        return (sum(self.counts.values()) + 1.0) ** -self.decay

    @torch.no_grad()
    def perturb(self) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        """Draw Delta and return (theta+, theta-): name -> value of each perturbed parameter,
        each point projected onto the feasible set.  The live parameters are left as they were."""
        signs = {n: torch.randint(0, 2, c.shape, generator=self.generator, dtype=torch.int64).to(c.dtype) * 2 - 1
                 for n, c in self.sizes.items()}
        saved = {n: p.detach().clone() for n, p in self.parameters.items()}
        gain, points = self.gain, []
        for sign in (1.0, -1.0):
            for n, p in self.parameters.items():
                p.add_(sign * gain * self.sizes[n] * signs[n])
            if self.project is not None:
                self.project()
            points.append({n: p.detach().clone() for n, p in self.parameters.items()})
            for n, p in self.parameters.items():
                p.copy_(saved[n])
        plus, minus = points
        self._spread = {n: _coordinate_spread(plus[n] - minus[n], self.sizes[n].shape) for n in self.parameters}
        return plus, minus

    def learn_pair(self, j_plus: float, j_minus: float) -> UpdateResult:
        """One step from J(theta+) and J(theta-) (the same as calling the learner)."""
        return self(j_plus, j_minus)

    def __call__(self, j_plus: float, j_minus: float) -> UpdateResult:
        """One step from J(theta+) and J(theta-) of the pair :meth:`perturb` drew last."""
        if self._spread is None:
            raise RuntimeError("SPSAUpdate: call perturb() before each update")
        spread, self._spread = self._spread, None
        diff = float(j_plus) - float(j_minus)
        if not math.isfinite(diff):
            return self._skip("nonfinite_cost", diff)
        if not any(bool((d != 0).any()) for d in spread.values()):
            return self._skip("no_perturbation", diff)
        estimate = {}
        for n, d in spread.items():
            moved = d != 0  # a coordinate both points clipped to the same value has no estimate
            estimate[n] = torch.where(moved, diff / torch.where(moved, d, torch.ones_like(d)), torch.zeros_like(d))
        by_id = {id(p): estimate[n].expand_as(p) for n, p in self.parameters.items()}
        params = [p for p in self.params if p.requires_grad]
        grads = [by_id.get(id(p), torch.zeros_like(p)).clone() for p in params]
        norm = total_norm(grads)
        if not math.isfinite(norm):
            return self._skip("nonfinite_estimate", diff, norm)
        return self._apply(params, grads, diff, norm, self.max_grad_norm)

    # ------------------------------------------------------------------ checkpointing
    def _extra_state(self) -> dict[str, Any]:
        """The signs' generator; taken between pairs, so no pending perturbation."""
        return {"generator": self.generator.get_state()}

    def _load_extra_state(self, state: Mapping[str, Any]) -> None:
        self.generator.set_state(state["generator"])
        self._spread = None
