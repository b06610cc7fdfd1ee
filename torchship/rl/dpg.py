r"""Deterministic policy gradient with a compatible advantage function fitted by LSTD (pure
torch, no I/O): the policy is the MPC's first input, its gradient the MPC's sensitivity.

The policy is :math:`\pi_\theta(s) = u^\star_{k,0}(s, \theta)` (the paper's
:math:`\pi_\theta`, eq. MPC without eq. action-cons), the applied action
:math:`a = \mathrm{clip}(\pi_\theta(s) + e)` with exploration noise :math:`e`, and L a cost, so
:math:`J(\theta) = \mathbb E[\sum_k \gamma^k L(s_k, \pi_\theta(s_k))]` is *minimised*.  The
deterministic policy gradient theorem (Silver et al., ICML 2014, Theorem 1; for an MPC policy
Gros and Zanon, "Data-driven economic NMPC using reinforcement learning", IEEE TAC 2020,
Section IV) gives

.. math::

    \nabla_\theta J = \mathbb E_s\big[\nabla_\theta \pi_\theta(s)\,
        \nabla_a Q^{\pi}(s, a)\big|_{a = \pi_\theta(s)}\big],
    \qquad \nabla_\theta \pi_\theta(s) \in \mathbb R^{n_\theta \times n_a}.

With the *compatible* critic (Silver et al., Theorem 3)

.. math::

    Q_{w,v}(s, a) = \underbrace{(a - \pi_\theta(s))^\top \nabla_\theta\pi_\theta(s)^\top w}_{A_w(s, a)
        \,=\, \psi(s, a)^\top w} + \underbrace{\phi(s)^\top v}_{V_v(s)},

:math:`\nabla_a Q_{w,v} = \nabla_\theta\pi_\theta^\top w` and the gradient is a matrix times w:

.. math::

    \widehat{\nabla_\theta J} = \frac1n \sum_{i=1}^n \nabla_\theta\pi_\theta(s_i)\,
        \nabla_\theta\pi_\theta(s_i)^\top w .

It is the per-transition mean, i.e. :math:`\nabla_\theta J` up to a positive factor (the
expected number of steps of an episode for :math:`\gamma = 1`; :math:`1/(1-\gamma)` for a
discounted task whose states are drawn from the normalised discounted occupancy), which the
step size absorbs.  The step :math:`\theta \leftarrow \theta - \alpha \widehat{\nabla_\theta J}`
is made by the torch optimiser (``p.grad`` is the estimate; any optimiser uses it), followed by
the projection onto theta's feasible set.

**The critic (LSTD(lambda)-Q of the target policy).**  With :math:`f = [\psi(s, a); \phi(s)]`
and the successor's :math:`f' = [0; \phi(s_+)]` (the critic's value of :math:`s_+` under
:math:`\pi_\theta`: :math:`Q_{w,v}(s_+, \pi_\theta(s_+)) = V_v(s_+)`; :math:`f' = 0` when
:math:`s_+` ends the episode), :math:`(w, v)` solves the sample projected Bellman equation with
a ridge term :math:`\rho` and the eligibility trace
:math:`z_i = \gamma\lambda z_{i-1} + f_i` (:math:`z = f` at an episode's first transition):

.. math::

    \Big(\frac1n \sum_i z_i (f_i - \gamma f'_i)^\top + \rho I\Big) \begin{bmatrix} w \\ v \end{bmatrix}
        = \frac1n \sum_i z_i\, c_i,

:math:`c_i` the transition's cost (here :math:`\kappa L`, in the MPC's cost units).
:math:`\lambda = 0` (``trace_decay``) is LSTD-Q: the advantage's dependence on the action then
comes through :math:`\gamma V_v(s_+)`, i.e. from the baseline's features, and w inherits their
error.  :math:`\lambda = 1` regresses the observed cost-to-go of the episode (bootstrapped only
where it is truncated) on f: since :math:`\mathbb E[\psi \mid s] = 0` for zero-mean
exploration, w is then consistent whatever the baseline, which only reduces its variance (for
the exploring policy's returns, whose slope in a differs from the target policy's by the
exploration's own effect on the future).  The
critic's TD error of a transition is :math:`\delta = c + \gamma V_v(s_+) - A_w(s, a) - V_v(s)`.
A batch is the transitions of one or more episodes (or a fixed number of steps) collected at one
theta; the critic is fitted on it, theta takes one step, and the batch is emptied.

DPG needs no :math:`Q_\theta(s, a)` solve: the V solve that gives :math:`\pi_\theta(s)` also gives
:math:`\nabla_\theta \pi_\theta(s)` (:func:`policy_jacobian`: one backward pass per input
component through the MPC's KKT sensitivities, one LU of the KKT matrix shared by all three).

Guards, counted by reason in :attr:`DPGUpdate.counts`: a transition whose solves failed
(``solve_failed``), whose policy has no autograd graph (``no_gradient``) or whose data
are not finite (``nonfinite_sample``) is left out of the batch; an update whose batch is too
small (``too_few_samples``), whose critic or estimate is not finite (``nonfinite_estimate``) or
whose step makes theta non-finite (``nonfinite_theta``, rolled back) changes nothing.
``samples`` counts the transitions kept, ``applied`` the updates made.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
from torch import Tensor

from torchship.rl.base import Learner, Transition, UpdateResult, check_max_norm

__all__ = ["DPGUpdate", "policy_jacobian", "lstd_critic", "DPG_SAMPLE_SKIPS", "DPG_UPDATE_SKIPS"]

DTYPE = torch.float64
#: why a transition is left out of the batch
DPG_SAMPLE_SKIPS = ("solve_failed", "no_gradient", "nonfinite_sample")
#: why a due update changes nothing
DPG_UPDATE_SKIPS = ("too_few_samples", "nonfinite_estimate", "nonfinite_theta")


def policy_jacobian(action: Tensor, params: Sequence[Tensor]) -> Tensor | None:
    r"""d pi / d theta [n_a, n_theta] of an action with autograd to ``params`` (flattened in
    their order), or None when the action has no autograd graph (nothing learnable, or a
    failed solve).  A parameter the graph does not reach has zero columns: e.g. theta^h while no
    tightened constraint is active, where the policy does not depend on it.

    One backward pass per action component (``retain_graph`` keeps the graph for the next):
    through the MPC's sensitivity each pass is one triangular solve with the KKT matrix's LU,
    which the first pass factorises, so the whole Jacobian costs about one vector-Jacobian
    product more than a single one (docs/design.md, "Policy gradient").

    Args:
        action: pi_theta(s) [n_a], e.g. ``mpc.value(s).action``.
        params: the parameters to differentiate with respect to.

    Returns:
        The Jacobian, float64 [n_a, sum of the parameters' numel]; rows of a component without
        a gradient path are zero.
    """
    if not action.requires_grad or not params:
        return None
    rows = []
    n = action.numel()
    for i in range(n):
        grads = torch.autograd.grad(action.reshape(-1)[i], list(params), retain_graph=i < n - 1, allow_unused=True)
        rows.append(torch.cat([(torch.zeros_like(p) if g is None else g).reshape(-1).to(DTYPE)
                               for p, g in zip(params, grads)]))
    return torch.stack(rows)


def lstd_critic(psi: Tensor, phi: Tensor, phi_next: Tensor, cost: Tensor, gamma: float,
                ridge: float, traces: Tensor | None = None) -> tuple[Tensor, Tensor]:
    r"""The compatible critic's (w, v) by LSTD(lambda)-Q of the target policy (module docstring).

    Args:
        psi: compatible features psi_i = grad pi(s_i) (a_i - pi(s_i)) [n, n_theta].
        phi: state features phi(s_i) [n, n_phi].
        phi_next: phi(s_{i+1}) [n, n_phi], zero rows where s_{i+1} ends the episode.
        cost: the transitions' costs c_i [n].
        gamma: the discount in (0, 1].
        ridge: rho >= 0 added to the diagonal of the (1/n-normalised) LSTD matrix.
        traces: the eligibility traces z_i [n, n_theta + n_phi]; None is z = f (lambda = 0).

    Returns:
        w [n_theta] and v [n_phi].
    """
    n, n_theta = psi.shape
    f = torch.cat((psi, phi), dim=1)
    f_next = torch.cat((torch.zeros_like(psi), phi_next), dim=1)
    z = f if traces is None else traces
    A = z.T @ (f - gamma * f_next) / n + ridge * torch.eye(f.shape[1], dtype=f.dtype)
    b = z.T @ cost / n
    x = torch.linalg.solve(A, b)
    return x[:n_theta], x[n_theta:]


class DPGUpdate(Learner):
    r"""Batch DPG: collect transitions at one theta, fit the compatible critic, step theta.

    Args:
        optimizer: over (a part of) theta; its parameters with ``requires_grad`` are theta here, flattened
            in the optimiser's order (that of :func:`policy_jacobian`'s columns).
        project: called after each applied step (e.g. ``mpc.theta.project_``).
        gamma: the MDP discount in (0, 1].
        ridge: rho >= 0 of the LSTD solve (see :func:`lstd_critic`).
        trace_decay: lambda in [0, 1] of LSTD(lambda) (module docstring); 0 is LSTD-Q.
        batch_episodes: an update is due at the end of every ``batch_episodes``-th episode (>= 1) ...
        batch_steps: ... or as soon as the batch holds ``batch_steps`` transitions (>= 1; None: episodes only).
        min_samples: an update with fewer kept transitions (>= 1) is skipped (``too_few_samples``) and its
            batch discarded.
        max_grad_norm: clip each parameter group's estimate to this 2-norm (> 0), as
            :class:`~torchship.rl.QLearningUpdate` does.

    Attributes:
        w, v: the last fitted critic (None before the first fit).
        estimate: the last gradient estimate [n_theta] (before clipping).
        counts: ``applied``, ``samples`` and the skip reasons (module docstring).
    """

    needs_q_solve = False
    resolve_after_update = True  # the next transition's d pi / d theta must be the new theta's
    count_keys = ("applied", "samples", *DPG_SAMPLE_SKIPS, *DPG_UPDATE_SKIPS)

    def __init__(
        self,
        optimizer: torch.optim.Optimizer,
        *,
        project: Callable[[], None] | None = None,
        gamma: float = 1.0,
        ridge: float = 1e-6,
        trace_decay: float = 0.0,
        batch_episodes: int = 1,
        batch_steps: int | None = None,
        min_samples: int = 1,
        max_grad_norm: float | None = None,
    ) -> None:
        super().__init__(optimizer, project=project, gamma=gamma)
        if not (math.isfinite(ridge) and ridge >= 0):
            raise ValueError(f"ridge must be a number >= 0, got {ridge}")
        if not (math.isfinite(trace_decay) and 0.0 <= trace_decay <= 1.0):
            raise ValueError(f"trace_decay must be a number in [0, 1], got {trace_decay}")
        for name, value in (("batch_episodes", batch_episodes), ("min_samples", min_samples)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if batch_steps is not None and (isinstance(batch_steps, bool) or not isinstance(batch_steps, int)
                                        or batch_steps < 1):
            raise ValueError(f"batch_steps must be an integer >= 1 or None, got {batch_steps!r}")
        self.max_grad_norm = check_max_norm("max_grad_norm", max_grad_norm)
        self.ridge, self.trace_decay = float(ridge), float(trace_decay)
        # the eligibility trace z of the episode's transitions so far (None at its start);
        # it runs across batches, and a transition left out restarts it
        self._trace: Tensor | None = None
        self.batch_episodes, self.batch_steps, self.min_samples = batch_episodes, batch_steps, min_samples
        self.w: Tensor | None = None
        self.v: Tensor | None = None
        self.estimate: Tensor | None = None
        self._clear()

    @property
    def params(self) -> list[Tensor]:
        """theta: the optimiser's parameters that require a gradient, in its order."""
        return [p for g in self.optimizer.param_groups for p in g["params"] if p.requires_grad]

    @property
    def batch_size(self) -> int:
        """Transitions in the current batch."""
        return len(self._psi)

    def jacobian(self, action: Tensor) -> Tensor | None:
        """d pi / d theta [n_a, n_theta] of ``action`` w.r.t. :attr:`params` (:func:`policy_jacobian`)."""
        return policy_jacobian(action, self.params)

    # ------------------------------------------------------------------ one transition
    def learn(self, transition: Transition) -> UpdateResult:
        """One transition from a loop: d pi / d theta of its policy (when its solves converged) into the batch."""
        t = transition
        jacobian = self.jacobian(t.policy) if t.ok else None
        return self(jacobian, t.exploration, t.features, t.cost, t.next_features, ok=t.ok, terminal=t.terminal,
                    end_episode=t.end_episode)

    def __call__(
        self,
        jacobian: Tensor | None,
        exploration: Tensor,
        features: Tensor,
        cost: float,
        next_features: Tensor,
        *,
        ok: bool = True,
        terminal: bool = False,
        end_episode: bool = False,
    ) -> UpdateResult:
        r"""Add one transition s --a--> s+ to the batch; update theta when one is due.

        Args:
            jacobian: d pi / d theta at s [n_a, n_theta] (None: no autograd graph).
            exploration: a - pi(s) [n_a] (the applied action's deviation from the policy, after clipping).
            features: phi(s) [n_phi].
            cost: the transition's cost c (minimised).
            next_features: phi(s+) [n_phi] (ignored when ``terminal``).
            ok: every solve behind pi(s), its Jacobian and the features converged.
            terminal: s+ ends the episode (its value is 0); a truncation is not terminal.
            end_episode: this is the episode's last transition (terminal, truncated, or learning stops).

        Returns:
            ``delta``: the critic's TD error of this transition with the critic fitted last
            (NaN before the first fit or for a transition left out); ``applied``: theta was
            updated at this call; ``skipped``: why the transition was left out, else why a due
            update changed nothing, else None; ``grad_norm``: the estimate's norm when an
            update was due (NaN otherwise).
        """
        skipped = self._add(jacobian, exploration, features, cost, next_features, ok, terminal)
        delta = math.nan if skipped else self._td_error(self._psi[-1], self._phi[-1], self._cost[-1],
                                                        self._phi_next[-1])
        if skipped or end_episode or terminal:
            self._trace = None
        if end_episode:
            self._episodes += 1
        due = self._episodes >= self.batch_episodes or (
            self.batch_steps is not None and self.batch_size >= self.batch_steps)
        if not due:
            return UpdateResult(delta, False, skipped, math.nan, False)
        res = self.update()
        return UpdateResult(delta, res.applied, skipped or res.skipped, res.grad_norm, res.clipped)

    def _add(self, jacobian: Tensor | None, exploration: Tensor, features: Tensor, cost: float,
             next_features: Tensor, ok: bool, terminal: bool) -> str | None:
        if not ok:
            return self._skip_sample("solve_failed")
        if jacobian is None:
            return self._skip_sample("no_gradient")
        jac = jacobian.detach().to(DTYPE)
        e = torch.as_tensor(exploration, dtype=DTYPE).detach().reshape(-1)
        phi = torch.as_tensor(features, dtype=DTYPE).detach().reshape(-1)
        phi_next = torch.as_tensor(next_features, dtype=DTYPE).detach().reshape(-1)
        if terminal:  # s+ ends the episode: its value is 0
            phi_next = torch.zeros_like(phi)
        n_theta = sum(p.numel() for p in self.params)
        if jac.shape != (e.numel(), n_theta):
            raise ValueError(f"jacobian must have shape ({e.numel()}, {n_theta}), got {tuple(jac.shape)}")
        if phi_next.shape != phi.shape or (self._phi and phi.shape != self._phi[0].shape):
            raise ValueError(f"features and next_features must have one shape throughout, got {tuple(phi.shape)} "
                             f"and {tuple(phi_next.shape)}")
        c = torch.tensor(float(cost), dtype=DTYPE)
        if not all(bool(torch.isfinite(t).all()) for t in (jac, e, phi, phi_next, c)):
            return self._skip_sample("nonfinite_sample")
        psi = jac.T @ e
        f = torch.cat((psi, phi))
        self._trace = f if self._trace is None else self.gamma * self.trace_decay * self._trace + f
        self._z.append(self._trace)
        self._psi.append(psi)
        self._gram.append(jac.T @ jac)
        self._phi.append(phi)
        self._phi_next.append(phi_next)
        self._cost.append(c)
        self.counts["samples"] += 1
        return None

    def _skip_sample(self, reason: str) -> str:
        self.counts[reason] += 1
        return reason

    def _td_error(self, psi: Tensor, phi: Tensor, cost: Tensor, phi_next: Tensor) -> float:
        if self.w is None or self.v is None:
            return math.nan
        return float(cost + self.gamma * (phi_next @ self.v) - psi @ self.w - phi @ self.v)

    # ------------------------------------------------------------------ the update
    def update(self) -> UpdateResult:
        """Fit the critic on the batch, step theta by -lr * estimate, empty the batch."""
        n = self.batch_size
        if n < self.min_samples or n == 0:
            self._clear()
            return self._skip_update("too_few_samples")
        psi, phi, phi_next = torch.stack(self._psi), torch.stack(self._phi), torch.stack(self._phi_next)
        cost, gram, z = torch.stack(self._cost), torch.stack(self._gram).mean(0), torch.stack(self._z)
        self._clear()
        try:
            w, v = lstd_critic(psi, phi, phi_next, cost, self.gamma, self.ridge, traces=z)
        except RuntimeError:  # a singular LSTD matrix (torch.linalg.LinAlgError is a RuntimeError)
            return self._skip_update("nonfinite_estimate")
        estimate = gram @ w
        norm = float(torch.linalg.vector_norm(estimate))
        if not (math.isfinite(norm) and bool(torch.isfinite(v).all())):
            return self._skip_update("nonfinite_estimate", norm)
        self.w, self.v, self.estimate = w, v, estimate
        params = self.params
        parts = torch.split(estimate, [p.numel() for p in params])
        grads = [g.reshape(p.shape).to(p.dtype) for p, g in zip(params, parts)]
        return self._apply(params, grads, math.nan, norm, self.max_grad_norm)

    def _skip_update(self, reason: str, norm: float = math.nan) -> UpdateResult:
        return self._skip(reason, math.nan, norm)

    def _clear(self) -> None:
        self._z: list[Tensor] = []
        self._psi: list[Tensor] = []
        self._gram: list[Tensor] = []
        self._phi: list[Tensor] = []
        self._phi_next: list[Tensor] = []
        self._cost: list[Tensor] = []
        self._episodes = 0

    # ------------------------------------------------------------------ checkpointing
    def _extra_state(self) -> dict[str, Any]:
        """The last critic and the batch collected so far: a resume between episodes
        continues bit-identically."""
        return {
            **{k: _clone(getattr(self, k)) for k in ("w", "v", "estimate")}, "trace": _clone(self._trace),
            "batch": {**{k: _clone(getattr(self, f"_{k}")) for k in _BATCH}, "episodes": self._episodes},
        }

    def _load_extra_state(self, state: Mapping[str, Any]) -> None:
        for k in ("w", "v", "estimate"):
            setattr(self, k, _clone(state[k]))
        for k in _BATCH:
            setattr(self, f"_{k}", _clone(state["batch"][k]))
        self._episodes = int(state["batch"]["episodes"])
        self._trace = _clone(state["trace"])


#: the batch's per-transition lists (attributes ``_psi`` ...)
_BATCH = ("z", "psi", "gram", "phi", "phi_next", "cost")


def _clone(x: Tensor | list[Tensor] | None) -> Tensor | list[Tensor] | None:
    """A copy of a tensor, of a list of tensors, or None."""
    if x is None:
        return None
    return [t.clone() for t in x] if isinstance(x, list) else x.clone()
