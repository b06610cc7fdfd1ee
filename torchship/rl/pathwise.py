r"""The closed-loop cost's pathwise gradient through the MPC, with a critic learned by TD for
the tail (pure torch, no I/O): an actor-critic whose actor is the MPC.

The learning goal is the closed-loop cost of a mission,
:math:`J(\theta) = \sum_k L(s_k, a_k)` with :math:`a_k = \pi_\theta(s_k)` and the plant
:math:`s_{k+1} = F(s_k, a_k, \zeta_k)` (eq. Qlearning's MDP with the paper's baseline L).  Over a
window of K steps from :math:`s_0` (the plant's noise :math:`\zeta` held as it happened) the
window's cost with the tail valued by a critic,

.. math::

    J_K(\theta) = \sum_{k=0}^{K-1} L(s_k, \pi_\theta(s_k)) + V_w(s_K),

has the pathwise derivative (backpropagation through time, Nguyen and Widrow 1990; with a
critic for the tail, Xu et al., "Accelerated policy learning with parallel differentiable
simulation", ICLR 2022)

.. math::

    \frac{dJ_K}{d\theta} = \sum_{k} \Big(L_s \frac{ds_k}{d\theta} + L_a \frac{da_k}{d\theta}\Big)
        + \nabla V_w(s_K)^\top \frac{ds_K}{d\theta},\quad
    \frac{da_k}{d\theta} = \frac{\partial\pi_\theta}{\partial s}\frac{ds_k}{d\theta}
        + \frac{\partial\pi_\theta}{\partial\theta},\quad
    \frac{ds_{k+1}}{d\theta} = F_s \frac{ds_k}{d\theta} + F_a \frac{da_k}{d\theta},

with :math:`ds_0/d\theta = 0`.  The MPC supplies :math:`\partial\pi/\partial s` and
:math:`\partial\pi/\partial\theta` (its KKT sensitivities, :mod:`torchship.mpc.sensitivity`), the
plant's RK4 supplies :math:`F_s, F_a` and L its own gradient; torch's reverse mode computes the
sum in one backward pass over the window's graph.  The arrival time has no derivative (a step
either reaches the target or not), so the window's time cost T per step is constant in theta:
what a change of theta gains in time shows up as the critic's lower cost-to-go at a nearer
:math:`s_K`, which is why the tail needs a critic even when the window is the whole
learning phase.

**The critic.**  :math:`V_w(s) = w^\top\phi(s)` with features of the state relative to the
mission's target (:data:`CRITIC_FEATURES`), learned by LSTD(lambda) on every transition seen so
far (its TD errors :math:`\delta_i = L_i + V_w(s_{i+1}) - V_w(s_i)`, V = 0 where an episode
ends at the target):

.. math::

    \Big(\frac1n\sum_i z_i(\phi_i - \phi'_i)^\top + \rho I\Big) w = \frac1n\sum_i z_i L_i,
    \qquad z_i = \lambda z_{i-1} + \phi_i,

refitted before each actor step.  Only :math:`\nabla_s V_w` enters the actor's gradient: a
constant feature carries the level, the others its slope (about T per metre of remaining path
over the speed).

**Coordinates.**  ``coordinates`` names what learns, as SPSA's sizes do: name -> a scale whose
shape is the coordinates' shape, broadcast over the parameter.  A tied coordinate's gradient
is the sum over the entries it moves (the derivative in the shared value), times its scale;
a 0 entry leaves its entry where it is.

The step :math:`\theta \leftarrow \mathrm{proj}(\theta - \alpha\, dJ_K/d\theta)` is the torch
optimiser's (``p.grad`` is the estimate), guarded as every learner's: a window with a failed
solve (``solve_failed``: its action is a fallback, not the MPC's), without a graph to theta
(``no_gradient``), with a non-finite gradient (``nonfinite_grad``) or a step that would leave
theta non-finite (``nonfinite_theta``, rolled back) changes nothing.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
from torch import Tensor

from torchship.rl.base import Learner, UpdateResult, check_max_norm, coordinate_scales, total_norm

__all__ = ["PathwiseUpdate", "StateCritic", "CRITIC_FEATURES", "PATHWISE_SKIP_REASONS"]

DTYPE = torch.float64
PATHWISE_SKIP_REASONS = ("solve_failed", "nonfinite_jacobian", "no_gradient", "nonfinite_grad", "nonfinite_theta")
_EPS = 1e-3  # m: the distance's smoothing, so its gradient exists at the target


def _distance(state: Tensor, target: Tensor) -> Tensor:
    d = state[..., :2] - target
    return torch.sqrt((d * d).sum(-1) + _EPS**2)


def _closing_speed(state: Tensor, target: Tensor) -> Tensor:
    """The earth-frame speed towards the target (m/s)."""
    c, s = torch.cos(state[..., 2]), torch.sin(state[..., 2])
    vx = c * state[..., 3] - s * state[..., 4]
    vy = s * state[..., 3] + c * state[..., 4]
    d = target - state[..., :2]
    return (vx * d[..., 0] + vy * d[..., 1]) / _distance(state, target)


#: the critic's state features (with a constant always first): the distance to the target (m),
#: the speed towards it (m/s)
CRITIC_FEATURES: dict[str, Callable[[Tensor, Tensor], Tensor]] = {
    "distance": _distance,
    "closing_speed": _closing_speed,
}


class StateCritic:
    """V_w(s) = w^T [1, phi(s)], fitted by LSTD(lambda) on a buffer of transitions (module docstring).

    Args:
        features: names from :data:`CRITIC_FEATURES`.
        trace_decay: lambda in [0, 1] (1: the observed cost-to-go, bootstrapped only where an
            episode is truncated).
        ridge: rho >= 0 on the diagonal of the 1/n-normalised LSTD matrix.
        buffer_size: the most recent transitions kept (>= 1).
    """

    def __init__(self, features: Sequence[str] = ("distance",), trace_decay: float = 0.9, ridge: float = 1e-3,
                 buffer_size: int = 5000) -> None:
        names = list(features)
        if any(n not in CRITIC_FEATURES for n in names) or len(set(names)) != len(names):
            raise ValueError(f"features must be distinct names from {list(CRITIC_FEATURES)}, got {names}")
        if not 0.0 <= float(trace_decay) <= 1.0:
            raise ValueError(f"trace_decay must be in [0, 1], got {trace_decay}")
        if not (math.isfinite(ridge) and ridge >= 0):
            raise ValueError(f"ridge must be finite and >= 0, got {ridge}")
        if isinstance(buffer_size, bool) or not isinstance(buffer_size, int) or buffer_size < 1:
            raise ValueError(f"buffer_size must be an integer >= 1, got {buffer_size!r}")
        self.features, self.trace_decay, self.ridge = names, float(trace_decay), float(ridge)
        self.buffer_size = buffer_size
        self.weights = torch.zeros(1 + len(names), dtype=DTYPE)
        # one row per transition: s [6], target [2], L, s+ [6], flags (s+ ends at the target,
        # s+ ends the episode otherwise, s starts an episode)
        self._rows: list[Tensor] = []
        self._starts = True

    def phi(self, state: Tensor, target: Tensor) -> Tensor:
        """[..., 1 + n_features]: the constant and the features of ``state`` [..., 6]."""
        cols = [torch.ones(state.shape[:-1], dtype=state.dtype)]
        cols += [CRITIC_FEATURES[n](state, target.to(state)) for n in self.features]
        return torch.stack(cols, -1)

    def __call__(self, state: Tensor, target: Tensor) -> Tensor:
        """V_w(state), differentiable in the state (w is held fixed)."""
        return self.phi(state, target) @ self.weights

    def add(self, state: Tensor, target: Tensor, cost: float, next_state: Tensor, *, terminal: bool,
            truncated: bool) -> None:
        """One transition s --L--> s+; ``terminal``: s+ reached the target (V = 0 there),
        ``truncated``: the episode ends at s+ otherwise (V(s+) bootstraps)."""
        row = torch.cat((state.detach().reshape(6), target.detach().reshape(2).to(DTYPE),
                         torch.tensor([float(cost)], dtype=DTYPE), next_state.detach().reshape(6),
                         torch.tensor([float(terminal), float(truncated), float(self._starts)], dtype=DTYPE)))
        self._rows.append(row)
        if len(self._rows) > self.buffer_size:
            del self._rows[0]
        self._starts = terminal or truncated

    def __len__(self) -> int:
        return len(self._rows)

    def _buffer(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """phi(s_i), phi(s+_i) (0 where s+ reached the target), L_i and episode starts of the buffer."""
        data = torch.stack(self._rows)
        s, target, cost, s_next = data[:, :6], data[:, 6:8], data[:, 8], data[:, 9:15]
        phi = self.phi(s, target)
        phi_next = torch.where(data[:, 15:16] > 0, torch.zeros_like(phi), self.phi(s_next, target))
        return phi, phi_next, cost, data[:, 17] > 0

    def fit(self) -> Tensor:
        """LSTD(lambda) on the buffer; returns (and keeps) w.  An empty buffer leaves w."""
        if not self._rows:
            return self.weights
        phi, phi_next, cost, starts = self._buffer()
        z = torch.empty_like(phi)
        for i in range(len(phi)):  # z_i = lambda z_{i-1} + phi_i, restarted at each episode's start
            z[i] = phi[i] if (i == 0 or starts[i]) else self.trace_decay * z[i - 1] + phi[i]
        n = len(phi)
        A = z.T @ (phi - phi_next) / n + self.ridge * torch.eye(phi.shape[1], dtype=DTYPE)
        b = z.T @ cost / n
        w = torch.linalg.solve(A, b)
        if bool(torch.isfinite(w).all()):
            self.weights = w
        return self.weights

    @torch.no_grad()
    def td_error(self, state: Tensor, target: Tensor, cost: float, next_state: Tensor, *, terminal: bool) -> float:
        """delta = L + V_w(s+) - V_w(s) of one transition (V = 0 at the target) with today's w."""
        v_next = 0.0 if terminal else float(self(next_state.detach(), target))
        return float(cost) + v_next - float(self(state.detach(), target))

    def td_errors(self) -> Tensor:
        """delta_i = L_i + V_w(s+_i) - V_w(s_i) over the buffer (V = 0 at the target)."""
        if not self._rows:
            return torch.zeros(0, dtype=DTYPE)
        phi, phi_next, cost, _ = self._buffer()
        return cost + (phi_next - phi) @ self.weights

    def state_dict(self) -> dict[str, Any]:
        return {"weights": self.weights.clone(), "rows": [r.clone() for r in self._rows], "starts": self._starts}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        w = torch.as_tensor(state["weights"], dtype=DTYPE)
        if w.shape != self.weights.shape:
            raise ValueError(f"critic weights must have shape {list(self.weights.shape)}, got {list(w.shape)}")
        self.weights = w.clone()
        self._rows = [torch.as_tensor(r, dtype=DTYPE).clone() for r in state["rows"]]
        self._starts = bool(state["starts"])


class PathwiseUpdate(Learner):
    """theta <- optimiser step on dJ_K/dtheta of a window's differentiable closed loop.

    Use: run the closed loop with the MPC's action and the plant's next state carrying autograd
    (``Solution.action`` of a solve from a state with a graph; the plant step's own derivative,
    e.g. :meth:`torchship.environment.ShipEnv.transition`), add each transition to
    :attr:`critic`, sum the window's stage costs L(s_k, a_k) as tensors, then
    ``update(window_cost, s_K, target, terminal=...)`` (:meth:`learn_window`, the windowed learners' call).

    Args:
        optimizer: any ``torch.optim.Optimizer`` over (a part of) theta.
        parameters: name -> parameter (``dict(theta.named_parameters())``): the names
            ``coordinates`` uses; each must be among the optimiser's.
        coordinates: name -> scale (>= 0, broadcastable to the parameter; its shape is the
            coordinates' shape), see the module docstring.
        critic: the tail's :class:`StateCritic` (default: the distance to the target).
        project: called after each applied step (e.g. ``theta.project_``), or None.
        max_grad_norm: clip each parameter group's gradient 2-norm to this (> 0), or None.
    """

    needs_q_solve = False
    windowed = True
    count_keys = ("applied", *PATHWISE_SKIP_REASONS)

    def __init__(self, optimizer: torch.optim.Optimizer, parameters: Mapping[str, Tensor],
                 coordinates: Mapping[str, Tensor | float], *, critic: StateCritic | None = None,
                 project: Callable[[], None] | None = None, max_grad_norm: float | None = None) -> None:
        super().__init__(optimizer, project=project)
        self.max_grad_norm = check_max_norm("max_grad_norm", max_grad_norm)
        self.scales = coordinate_scales("coordinates", optimizer, parameters, coordinates, "scale")
        self.parameters = {name: parameters[name] for name in self.scales}
        self.critic = critic if critic is not None else StateCritic()
        #: the last window's J_K and its gradient by name (before tying, scaling and clipping)
        self.last_value: float = math.nan
        self.last_gradient: dict[str, Tensor] = {}

    @property
    def learned(self) -> list[Tensor]:
        """The parameters the window's graph must reach (the coordinates')."""
        return list(self.parameters.values())

    def tail(self, state: Tensor, target: Tensor, *, terminal: bool) -> Tensor:
        """The critic's V_w(s_K) (0 when s_K reached the target)."""
        return torch.zeros((), dtype=DTYPE) if terminal else self.critic(state, target)

    def learn_window(self, window_cost: Tensor, end_state: Tensor, target: Tensor, *, terminal: bool,
                     ok: bool = True, failure: str = "solve_failed") -> UpdateResult:
        """One step on a closed window (the same as calling the learner)."""
        return self(window_cost, end_state, target, terminal=terminal, ok=ok, failure=failure)

    def __call__(self, window_cost: Tensor, end_state: Tensor, target: Tensor, *, terminal: bool,
                 ok: bool = True, failure: str = "solve_failed") -> UpdateResult:
        """One step on J_K = ``window_cost`` + V_w(``end_state``) (critic refitted first).

        ``terminal``: the window ends at the target (no tail).  ``ok``: every solve of the
        window converged and every plant Jacobian was finite; else the step is skipped for
        ``failure`` (``"solve_failed"`` or ``"nonfinite_jacobian"``).  ``UpdateResult.delta``
        is J_K's value.
        """
        if failure not in PATHWISE_SKIP_REASONS[:2]:
            raise ValueError(f"failure must be one of {list(PATHWISE_SKIP_REASONS[:2])}, got {failure!r}")
        self.critic.fit()
        j = window_cost + self.tail(end_state, target, terminal=terminal)
        value = float(j.detach())
        self.last_value, self.last_gradient = value, {}
        if not ok:
            return self._skip(failure, value)
        if not j.requires_grad:
            return self._skip("no_gradient", value)
        raw = torch.autograd.grad(j, self.learned, allow_unused=True)
        if all(g is None for g in raw):
            return self._skip("no_gradient", value)
        by_id = {}
        for (name, p), g in zip(self.parameters.items(), raw):
            g = torch.zeros_like(p) if g is None else g
            self.last_gradient[name] = g.detach().clone()
            by_id[id(p)] = self._tied(g, self.scales[name])
        params = [p for p in self.params if p.requires_grad]
        grads = [by_id.get(id(p), torch.zeros_like(p)) for p in params]
        norm = total_norm(grads)
        if not math.isfinite(norm):
            return self._skip("nonfinite_grad", value, norm)
        return self._apply(params, grads, value, norm, self.max_grad_norm)

    @staticmethod
    def _tied(grad: Tensor, scale: Tensor) -> Tensor:
        """Each entry's gradient: its coordinate's (the sum over the entries it moves) times the scale."""
        shape = (1,) * (grad.dim() - scale.dim()) + tuple(scale.shape)
        dims = tuple(i for i, n in enumerate(shape) if n == 1 and grad.shape[i] > 1)
        summed = grad.sum(dim=dims, keepdim=True) if dims else grad
        return (summed * scale.reshape(shape)).expand_as(grad).clone()

    # ------------------------------------------------------------------ checkpointing
    def _extra_state(self) -> dict[str, Any]:
        """The critic (its weights and transitions)."""
        return {"critic": self.critic.state_dict()}

    def _load_extra_state(self, state: Mapping[str, Any]) -> None:
        self.critic.load_state_dict(state["critic"])
