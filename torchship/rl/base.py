"""The learner protocol every method implements, and the guarded step they share.

A learner owns a ``torch.optim`` optimiser over (a part of) theta and turns what a closed loop
observed into optimiser steps.  What the loop must provide is declared by the class, so a
trainer never asks which algorithm it runs:

- :attr:`Learner.needs_q_solve`: each learning step needs Q_theta(s_k, a_k), one more MPC
  solve (the TD methods); without it the step uses the acting V solve alone (DPG);
- :attr:`Learner.resolve_after_update`: the step differentiates the acting policy, so after an
  applied update V(s+) is solved again (its graph must belong to the new theta);
- :attr:`Learner.paired_rollouts`: the learner learns from whole rollouts of one mission at
  theta +- a perturbation (:meth:`Learner.perturb`, :meth:`Learner.learn_pair`), not from
  steps (:meth:`Learner.learn`);
- :attr:`Learner.windowed`: the learner learns from windows of the closed loop carrying
  autograd through the MPC and the plant (:meth:`Learner.learn_window`); the loop keeps the
  window and shows every transition to the learner's ``critic``.

A new method is one subclass (of :class:`~torchship.rl.update.TDLearner` when it learns from
TD errors, which adds their shared guards): set the class attributes, list its counters in
:attr:`Learner.count_keys`, implement :meth:`Learner.learn` (or the paired pair), form its
gradient estimate and end with :meth:`Learner._apply`, the shared tail (clip per parameter
group, the optimiser step that no NaN survives, the count).  Extra state for checkpoints goes
through :meth:`Learner._extra_state` and :meth:`Learner._load_extra_state`.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import Tensor

__all__ = ["Learner", "Transition", "UpdateResult", "check_learner", "check_max_norm", "clip_per_group",
           "coordinate_scales", "guarded_step", "total_norm"]


@dataclass(frozen=True)
class UpdateResult:
    """What one call did. ``delta`` is NaN when it could not be formed; ``grad_norm`` is the
    norm before clipping (NaN when no gradient was taken)."""

    delta: float
    applied: bool
    skipped: str | None
    grad_norm: float
    clipped: bool


@dataclass(frozen=True)
class Transition:
    """One learning step s --a--> s+ as a loop hands it to :meth:`Learner.learn`.

    Attributes:
        cost: the transition's cost in the MPC's cost units (kappa L(s, a)).
        q: Q_theta(s, a) with autograd to theta, or None when the learner does not need it.
        v_next: V_theta(s+) (0.0 when s+ ends the episode).
        policy: pi_theta(s) [n_a] with autograd to theta (the acting V solve's first input).
        exploration: a - pi_theta(s) [n_a], the applied action's deviation from the policy.
        features: state features phi(s) of the loop's choice.
        next_features: phi(s+) (zeros when s+ ends the episode).
        ok: every solve behind ``q`` (or, without one, ``policy``) and ``v_next`` converged.
        terminal: s+ ends the episode (its value is 0); a truncation is not terminal.
        end_episode: this is the episode's last learning transition.
    """

    cost: float
    q: Tensor | None
    v_next: Tensor | float
    policy: Tensor
    exploration: Tensor
    features: Tensor
    next_features: Tensor
    ok: bool
    terminal: bool
    end_episode: bool


def check_learner(optimizer: torch.optim.Optimizer, gamma: float) -> None:
    """The arguments every learner shares: a torch optimiser and the discount in (0, 1]."""
    if not isinstance(optimizer, torch.optim.Optimizer):
        raise ValueError(f"optimizer must be a torch.optim.Optimizer, got {type(optimizer).__name__}")
    if not 0.0 < float(gamma) <= 1.0:
        raise ValueError(f"gamma must be in (0, 1], got {gamma}")


def check_max_norm(name: str, value: float | None) -> float | None:
    """A norm bound: None, or a finite number > 0 (as a float)."""
    if value is not None and not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be > 0 (or None), got {value}")
    return None if value is None else float(value)


def coordinate_scales(label: str, optimizer: torch.optim.Optimizer, parameters: Mapping[str, Tensor],
                      scales: Mapping[str, Tensor | float], what: str) -> dict[str, Tensor]:
    """Per named parameter, a scale whose shape is its coordinates' (SPSA's sizes, the pathwise coordinates).

    Each name must be a learned parameter of ``optimizer``; each scale finite, >= 0 and
    broadcastable to the parameter (not larger); the scales with an entry > 0 are returned,
    at least one.  Errors name ``label[name]`` (e.g. ``sizes['theta_h']``).
    """
    learned = {id(p) for g in optimizer.param_groups for p in g["params"] if p.requires_grad}
    out: dict[str, Tensor] = {}
    for name, scale in scales.items():
        key = f"{label}[{name!r}]"
        if name not in parameters:
            raise ValueError(f"{key}: no parameter of that name; choose from {sorted(parameters)}")
        p = parameters[name]
        if id(p) not in learned:
            raise ValueError(f"{key}: {name} is not learned (not among the optimiser's parameters)")
        c = torch.as_tensor(scale, dtype=p.dtype)
        if not bool(torch.isfinite(c).all()) or bool((c < 0).any()):
            raise ValueError(f"{key} must be finite and >= 0, got {c.tolist()}")
        try:
            shape = torch.broadcast_shapes(c.shape, p.shape)
        except RuntimeError:
            raise ValueError(f"{key}: shape {list(c.shape)} is not broadcastable to {name}'s {list(p.shape)}") from None
        if shape != p.shape:
            raise ValueError(f"{key}: shape {list(c.shape)} is larger than {name}'s {list(p.shape)}")
        if bool((c > 0).any()):
            out[name] = c
    if not out:
        raise ValueError(f"{label}: at least one {what} must be > 0")
    return out


def total_norm(grads: list[Tensor]) -> float:
    """The 2-norm of all gradients together."""
    return float(torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads])))


def clip_per_group(optimizer: torch.optim.Optimizer, params: list[Tensor], grads: list[Tensor],
                   max_norm: float) -> tuple[list[Tensor], bool]:
    """Scale each of the optimiser's parameter groups' gradient to a 2-norm of at most ``max_norm``.

    Returns the gradients and whether any group was scaled.
    """
    group_of = {id(p): i for i, g in enumerate(optimizer.param_groups) for p in g["params"]}
    sq: dict[int, float] = {}
    for p, g in zip(params, grads):
        sq[group_of[id(p)]] = sq.get(group_of[id(p)], 0.0) + float((g * g).sum())
    scale = {i: min(1.0, max_norm / math.sqrt(v)) if v > 0 else 1.0 for i, v in sq.items()}
    return [g * scale[group_of[id(p)]] for p, g in zip(params, grads)], any(c < 1.0 for c in scale.values())


def guarded_step(optimizer: torch.optim.Optimizer, params: list[Tensor], grads: list[Tensor],
                 project: Callable[[], None] | None) -> bool:
    """One optimiser step with ``p.grad = g``, then ``project()``.

    A step that leaves any of the optimiser's parameters NaN/inf is rolled back (the
    parameters and the optimiser's state as they were) and False returned.
    """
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


class Learner:
    """Base of every learner: the optimiser, the projection, the counters and their checkpoint.

    Args:
        optimizer: any ``torch.optim.Optimizer`` over (a part of) theta.
        project: called after each applied step (e.g. ``mpc.theta.project_``), or None.
        gamma: the MDP discount in (0, 1].
    """

    #: each learning step needs Q_theta(s_k, a_k) (:attr:`Transition.q`)
    needs_q_solve: ClassVar[bool] = True
    #: after an applied update within a learning phase, V(s+) is solved again with the new theta
    resolve_after_update: ClassVar[bool] = False
    #: learns from pairs of rollouts (:meth:`perturb`, :meth:`learn_pair`) instead of steps
    paired_rollouts: ClassVar[bool] = False
    #: learns from differentiable windows of the closed loop (:meth:`learn_window`; a ``critic`` for the tail)
    windowed: ClassVar[bool] = False
    #: the keys of :attr:`counts`, in order: ``applied`` and the reasons a call changed nothing
    count_keys: ClassVar[tuple[str, ...]] = ("applied",)

    def __init__(self, optimizer: torch.optim.Optimizer, *, project: Callable[[], None] | None = None,
                 gamma: float = 1.0) -> None:
        check_learner(optimizer, gamma)
        self.optimizer, self.project = optimizer, project
        self.gamma = float(gamma)
        self.counts: dict[str, int] = {k: 0 for k in self.count_keys}

    @property
    def params(self) -> list[Tensor]:
        """The optimiser's parameters, in its order."""
        return [p for g in self.optimizer.param_groups for p in g["params"]]

    # ------------------------------------------------------------------ what a loop calls
    def learn(self, transition: Transition) -> UpdateResult:
        """One learning step of a step learner (``paired_rollouts`` False)."""
        raise NotImplementedError(f"{type(self).__name__} learns from paired rollouts, not from steps")

    def perturb(self) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        """The two points (name -> value) a paired learner's next pair of rollouts runs at."""
        raise NotImplementedError(f"{type(self).__name__} learns from steps, not from paired rollouts")

    def learn_pair(self, j_plus: float, j_minus: float) -> UpdateResult:
        """One step of a paired learner from the closed-loop costs at the two points of :meth:`perturb`."""
        raise NotImplementedError(f"{type(self).__name__} learns from steps, not from paired rollouts")

    def learn_window(self, window_cost: Tensor, end_state: Tensor, target: Tensor, *, terminal: bool,
                     ok: bool = True) -> UpdateResult:
        """One step of a windowed learner on a window's summed cost (with autograd) and its end state."""
        raise NotImplementedError(f"{type(self).__name__} does not learn from closed-loop windows")

    # ------------------------------------------------------------------ the shared tail
    def _apply(self, params: list[Tensor], grads: list[Tensor], value: float, norm: float,
               max_norm: float | None) -> UpdateResult:
        """Clip each group to ``max_norm`` (if given), take the guarded step, count it.

        ``value`` and ``norm`` are reported in the result; a step that made theta non-finite is
        rolled back and counted as ``nonfinite_theta``.
        """
        clipped = False
        if max_norm is not None:
            grads, clipped = clip_per_group(self.optimizer, params, grads, max_norm)
        if not guarded_step(self.optimizer, params, grads, self.project):
            return self._skip("nonfinite_theta", value, norm)
        self.counts["applied"] += 1
        return UpdateResult(value, True, None, norm, clipped)

    def _skip(self, reason: str, value: float, norm: float = math.nan) -> UpdateResult:
        """Count ``reason`` and report a call that changed nothing."""
        self.counts[reason] += 1
        return UpdateResult(value, False, reason, norm, False)

    # ------------------------------------------------------------------ checkpointing
    def state_dict(self) -> dict[str, Any]:
        """The counters and :meth:`_extra_state` (the optimiser checkpoints itself)."""
        return {"counts": dict(self.counts), **self._extra_state()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict` (raises ValueError on keys or sizes that do not fit)."""
        counts = dict(state["counts"])
        if set(counts) != set(self.counts):
            raise ValueError(f"counts must have the keys {sorted(self.counts)}, got {sorted(counts)}")
        self._load_extra_state(state)
        self.counts = {k: int(v) for k, v in counts.items()}

    def _extra_state(self) -> dict[str, Any]:
        """A subclass's own checkpointed state (buffers, generators), beside the counters."""
        return {}

    def _load_extra_state(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`_extra_state` (validate first: raise before changing anything)."""
