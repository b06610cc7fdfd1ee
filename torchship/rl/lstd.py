r"""Second-order (LSTD) Q-learning: a Gauss-Newton step on the TD errors of a replay buffer,
applied by any ``torch.optim`` optimiser (``SGD(lr=alpha)`` gives exactly the update below).

Each transition i, with :math:`\delta_i = L_i + \gamma V_\theta(s_{i+}) - Q_\theta(s_i, a_i)`
(the target held fixed, as in :mod:`torchship.rl.td`), gives the gradient and the curvature of
:math:`\tfrac12 \delta_i^2`:

.. math::

    g_i = -\delta_i \nabla_\theta Q_i, \qquad
    H_i = \nabla_\theta Q_i \nabla_\theta Q_i^\top - \delta_i \nabla^2_\theta Q_i .

Every ``update_every`` stored transitions a batch :math:`\mathcal B` of the buffer (sampled
with the learner's own seeded generator) gives

.. math::

    \bar g = \tfrac{1}{|\mathcal B|} \sum_{i \in \mathcal B} g_i, \quad
    \bar H = \tfrac{1}{|\mathcal B|} \sum_{i \in \mathcal B} H_i, \qquad
    \theta \leftarrow \theta - \alpha (\bar H + \lambda I)^{-1} \bar g ,

written as the gradient :math:`d = (\bar H + \lambda I)^{-1} \bar g` into ``p.grad`` and applied
by ``optimizer.step()``; then ``project()`` (theta^h >= 0, weights > 0) as in
:class:`~torchship.rl.QLearningUpdate`.

**Gauss-Newton, not the full Hessian.**  :math:`Q_\theta` is the MPC's Lagrangian evaluated in
torch at the converged primal-dual point (``Solution.value``).  At a fixed point (z, y) it is
*linear* in theta^h (the tightened constraint's multiplier times theta^h), in the stage and
terminal cost weights and in the slack weights omega, so the partial Hessian
:math:`\partial^2 L / \partial\theta^2` is zero for those parts; the true second derivative
:math:`\nabla^2_\theta Q = L_{\theta z}\, \mathrm dz^*/\mathrm d\theta + L_{\theta y}\,
\mathrm dy^*/\mathrm d\theta` runs through the solution's sensitivity, and for theta^h
(:math:`L_{\theta^h y}` picks the obstacle multipliers) through the sensitivity of the
*multipliers*, which ``Solution`` does not provide (it differentiates states, inputs and the
action only).  So :math:`H_i = \nabla Q_i \nabla Q_i^\top` (the :math:`\delta_i \nabla^2 Q_i`
term dropped): the Gauss-Newton curvature of the TD errors' squares, the one mpcrl calls
``hessian_type="approx"`` where the partial Hessian is zero.  Stacking the batch's gradients
into G (rows :math:`\nabla Q_i^\top`) and TD errors into :math:`\boldsymbol\delta`, the step is
the ridge regression of the TD errors on the gradients,

.. math::

    d = -\big(\tfrac1B G^\top G + \lambda I\big)^{-1} \tfrac1B G^\top \boldsymbol\delta ,

which is what LSTD is: the parameter change that best zeroes the linearised TD errors of the
batch.  The buffer therefore stores :math:`(\nabla_\theta Q_i, \delta_i)`, n + 1 numbers per
transition, and :math:`\bar g`, :math:`\bar H` are formed from them.

**Descent.**  :math:`\bar H` is a mean of outer products, positive semi-definite, so with
:math:`\lambda > 0` the matrix :math:`\bar H + \lambda I` is positive definite and
:math:`\bar g^\top (\bar H + \lambda I)^{-1} \bar g > 0` for :math:`\bar g \ne 0`: the step is a
descent direction of the batch's mean :math:`\tfrac12\delta^2` (semi-gradient: the targets held
fixed).  If the Cholesky factorisation fails in floating point (entries ~1e8 against a small
lambda), lambda is raised tenfold until it succeeds (Levenberg-Marquardt; at lambda = trace(H)
it must).  The guarantee holds
for one learning rate over all of theta (``SGD``, one rate or equal rates per group): rates
that differ per parameter group scale the blocks of the direction, which keeps each block's
step but not, in general, the descent property of the whole; an optimiser with its own
preconditioning (Adam, RMSprop) would rescale the Newton direction and is not what this is for.
``max_step_norm`` (optional) scales each group's block of d to at most that 2-norm, a trust
region per part (d scaled by a positive factor per block: still the block's own direction).

**Replay.**  The stored gradients and TD errors are those of the theta at which each
transition was solved; replaying them does not re-solve the MPC.  A transition stays in a full
buffer of capacity C for C / U updates (U = ``update_every``) and is in a batch of B with
probability B / C each time, so it is used B / U times on average: alpha ~ U / B applies each
transition's Newton correction about once.

Guards are those of :class:`~torchship.rl.QLearningUpdate` (same ``SKIP_REASONS``; a
guarded-out transition is not stored): ``solve_failed``, ``nonfinite_delta``, ``no_gradient``,
``nonfinite_grad`` (a gradient of Q, or the Newton direction), and ``nonfinite_theta`` (the
step produced NaN/inf: theta and the optimiser state are rolled back; the transition stays in
the buffer).  ``counts`` has one more key than ``QLearningUpdate``'s, ``stored``: transitions
put into the buffer; ``applied`` counts Newton steps.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import torch
from torch import Tensor

from torchship.rl.base import UpdateResult, check_max_norm
from torchship.rl.update import TDLearner

__all__ = ["LstdQLearningUpdate"]


class LstdQLearningUpdate(TDLearner):
    """Replay buffer of (grad Q, delta) and a damped Gauss-Newton step every ``update_every``
    transitions; a drop-in replacement for :class:`~torchship.rl.QLearningUpdate`.

    Args:
        optimizer: Over (a part of) theta; ``SGD(lr=alpha)`` applies exactly theta - alpha d.
        project: Called after each applied step (e.g. ``mpc.theta.project_``).
        gamma: The MDP discount in (0, 1].
        buffer_size: Capacity C of the replay buffer (>= 1); the oldest transition leaves first.
        batch_size: Transitions per update B (>= 1), sampled without replacement; all of the buffer while
            it holds fewer.
        update_every: A step after every U-th stored transition (>= 1).
        ridge: lambda > 0 of the damping lambda I (in (units of Q / units of theta)^2).
        max_step_norm: Scale each parameter group's block of the direction d to at most this 2-norm (> 0).
        seed: Seed of the generator that samples the batches.

    Called as :class:`~torchship.rl.QLearningUpdate` is, ``learner(cost, q, v_next, ok=...,
    terminal=...)``; its :class:`~torchship.rl.UpdateResult`: ``applied``, a step was taken at
    this call; ``skipped``, why the transition was not stored (or, ``nonfinite_theta``, why the
    step was rolled back); ``grad_norm``, ``|delta| |grad Q|`` of this transition; ``clipped``,
    ``max_step_norm`` acted.
    """

    count_keys = (*TDLearner.count_keys, "stored")

    def __init__(
        self,
        optimizer: torch.optim.Optimizer,
        *,
        project: Callable[[], None] | None = None,
        gamma: float = 1.0,
        buffer_size: int = 1000,
        batch_size: int = 100,
        update_every: int = 10,
        ridge: float = 1e-2,
        max_step_norm: float | None = None,
        seed: int = 0,
    ) -> None:
        super().__init__(optimizer, project=project, gamma=gamma)
        for name, v in (("buffer_size", buffer_size), ("batch_size", batch_size), ("update_every", update_every)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if not (math.isfinite(ridge) and ridge > 0):
            raise ValueError(f"ridge must be > 0, got {ridge}")
        self.max_step_norm = check_max_norm("max_step_norm", max_step_norm)
        self.buffer_size, self.batch_size, self.update_every = buffer_size, batch_size, update_every
        self.ridge = float(ridge)
        self.generator = torch.Generator().manual_seed(int(seed))
        self.since_update = 0
        self.last_ridge = math.nan  # the lambda the last step's factorisation needed
        self._grads: list[Tensor] = []  # grad_theta Q_i, flat [n]
        self._deltas: list[float] = []

    def __len__(self) -> int:
        """Transitions in the buffer."""
        return len(self._deltas)

    # ------------------------------------------------------------------ one transition
    def _from_td(self, cost: Tensor | float, q: Tensor, v_next: Tensor | float, terminal: bool, delta: float,
                 params: list[Tensor]) -> UpdateResult:
        """Store the transition's (grad Q, delta); every ``update_every``-th one, one step."""
        grads = torch.autograd.grad(q.reshape(()), params, allow_unused=True)
        if all(g is None for g in grads):
            return self._skip("no_gradient", delta)
        flat = torch.cat([(torch.zeros_like(p) if g is None else g).detach().reshape(-1)
                          for p, g in zip(params, grads)])
        norm = abs(delta) * float(torch.linalg.vector_norm(flat))
        if not bool(torch.isfinite(flat).all()):
            return self._skip("nonfinite_grad", delta, math.inf)
        if self._grads and flat.numel() != self._grads[0].numel():
            raise ValueError(f"theta's learned size changed from {self._grads[0].numel()} to {flat.numel()} "
                             "with transitions in the buffer")
        self._store(flat, delta)
        if self.since_update < self.update_every:
            return UpdateResult(delta, False, None, norm, False)
        self.since_update = 0
        return self._step(params, delta, norm)

    def _store(self, grad_q: Tensor, delta: float) -> None:
        self._grads.append(grad_q)
        self._deltas.append(delta)
        if len(self._deltas) > self.buffer_size:
            del self._grads[0], self._deltas[0]
        self.counts["stored"] += 1
        self.since_update += 1

    # ------------------------------------------------------------------ the step
    def sample(self) -> Tensor:
        """Indices of the next batch (sorted; the whole buffer while it holds <= B; draws from
        the generator only when it holds more)."""
        n = len(self)
        if n <= self.batch_size:
            return torch.arange(n)
        return torch.sort(torch.randperm(n, generator=self.generator)[: self.batch_size]).values

    def moments(self, index: Tensor) -> tuple[Tensor, Tensor]:
        """(mean g, mean H) over the transitions ``index``: -G^T delta / B and G^T G / B."""
        G = torch.stack([self._grads[int(i)] for i in index])
        d = torch.tensor([self._deltas[int(i)] for i in index], dtype=G.dtype)
        B = G.shape[0]
        return -(G.T @ d) / B, (G.T @ G) / B

    def direction(self, g: Tensor, H: Tensor) -> Tensor:
        """d = (H + lambda I)^{-1} g by Cholesky, lambda raised tenfold while it fails; at
        lambda >= trace(H) >= every eigenvalue the condition number is <= 2, so that try is the
        last one needed (NaN only for a non-finite H)."""
        eye = torch.eye(H.shape[0], dtype=H.dtype)
        top = max(float(torch.trace(H)), self.ridge)
        lam = self.ridge
        while True:
            L, info = torch.linalg.cholesky_ex(H + lam * eye)
            if int(info) == 0:
                self.last_ridge = lam
                return torch.cholesky_solve(g.reshape(-1, 1), L).reshape(-1)
            if not lam < top:  # also ends on a NaN trace
                break
            lam = min(10.0 * lam, top)
        self.last_ridge = math.nan
        return torch.full_like(g, math.nan)

    def _step(self, params: list[Tensor], delta: float, norm: float) -> UpdateResult:
        g, H = self.moments(self.sample())
        d = self.direction(g, H)
        if not bool(torch.isfinite(d).all()):
            return self._skip("nonfinite_grad", delta, norm)
        # max_step_norm: a trust region per part (parameter group)
        return self._apply(params, self._split(params, d), delta, norm, self.max_step_norm)

    @staticmethod
    def _split(params: list[Tensor], flat: Tensor) -> list[Tensor]:
        """The flat direction as one tensor per parameter (shapes and dtypes of ``params``)."""
        out, i = [], 0
        for p in params:
            out.append(flat[i: i + p.numel()].reshape(p.shape).to(p.dtype).clone())
            i += p.numel()
        return out

    # ------------------------------------------------------------------ checkpointing
    def _extra_state(self) -> dict[str, Any]:
        """The buffer, the sampling generator and the transitions since the last step: a
        resumed learner samples and steps as an uninterrupted one."""
        n = self._grads[0].numel() if self._grads else 0
        return {
            "since_update": self.since_update,
            "grads": torch.stack(self._grads) if self._grads else torch.zeros(0, n, dtype=torch.float64),
            "deltas": torch.tensor(self._deltas, dtype=torch.float64),
            "generator": self.generator.get_state(),
            "last_ridge": self.last_ridge,
        }

    def _load_extra_state(self, state: Mapping[str, Any]) -> None:
        grads, deltas = state["grads"], state["deltas"]
        if grads.ndim != 2 or grads.shape[0] != deltas.numel() or deltas.numel() > self.buffer_size:
            raise ValueError(f"the buffer must hold <= {self.buffer_size} (grad Q, delta) pairs, "
                             f"got grads {tuple(grads.shape)} and deltas {tuple(deltas.shape)}")
        self.since_update = int(state["since_update"])
        self._grads = [g.clone() for g in grads]
        self._deltas = [float(x) for x in deltas]
        self.generator.set_state(state["generator"])
        self.last_ridge = float(state["last_ridge"])
