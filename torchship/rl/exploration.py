r"""Exploration noise on the MPC policy (paper eq. Qlearning: "a = pi_theta(s) with possible
addition of small random exploration").

.. math::

    a_k = \mathrm{clip}\big(\pi_\theta(s_k) + \sigma_k \odot z_k,\ a_{min},\ a_{max}\big),
    \qquad \sigma_k = \max(\sigma_{min},\ \sigma_0\, \kappa^k),

with :math:`k` the number of draws so far (the decay :math:`\kappa \in (0, 1]` is per step) and
:math:`z_k` a unit-variance noise:

- :class:`GaussianExploration`: :math:`z_k \sim \mathcal N(0, I)`, independent draws;
- :class:`OrnsteinUhlenbeckExploration`: the exact discretisation of a unit-variance OU process
  with correlation time :math:`\tau`, :math:`z_{k+1} = \rho z_k + \sqrt{1-\rho^2}\,\xi_k`,
  :math:`\rho = e^{-dt/\tau}`, :math:`z_0 \sim \mathcal N(0, I)` at each :meth:`reset`
  (temporally correlated pushes move a slow ship further than white noise of the same size).

Clipping to the thrust bounds keeps every action admissible for both the plant and
``Q(s, a)`` (eq. action-cons needs an ``a`` the MPC's input constraints allow).  Randomness comes
only from the object's own ``torch.Generator``; :meth:`state_dict` / :meth:`load_state_dict`
capture it with the decay counter and the OU state, so a checkpoint resumes bit-identically.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor

__all__ = ["Exploration", "GaussianExploration", "OrnsteinUhlenbeckExploration", "NoExploration"]

DTYPE = torch.float64


def _vector(value: Sequence[float] | Tensor | float, n: int, name: str, low: float | None = None) -> Tensor:
    t = torch.as_tensor(value, dtype=DTYPE).detach().clone()
    try:
        t = t.expand(n).clone()
    except RuntimeError:
        raise ValueError(f"{name} must be a number or have {n} entries, got shape {tuple(t.shape)}") from None
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} must be finite, got {t.tolist()}")
    if low is not None and bool((t < low).any()):
        raise ValueError(f"{name} must be >= {low}, got {t.tolist()}")
    return t


class Exploration:
    """Noise on the policy's action, clipped to [low, high], with a per-step decay.

    Args:
        low, high: thrust bounds a_min, a_max [n] (N).
        sigma: initial noise scale sigma_0 (N), a number or [n], >= 0.
        decay: kappa in (0, 1], applied once per draw.
        sigma_min: floor of the decayed scale (N), a number or [n], >= 0.
        seed: an int seed (>= 0) or a ``torch.Generator`` (used, and advanced, as given).
    """

    kind = "base"

    def __init__(
        self,
        low: Sequence[float] | Tensor,
        high: Sequence[float] | Tensor,
        sigma: Sequence[float] | Tensor | float,
        *,
        decay: float = 1.0,
        sigma_min: Sequence[float] | Tensor | float = 0.0,
        seed: int | torch.Generator = 0,
    ) -> None:
        self.low = torch.as_tensor(low, dtype=DTYPE).detach().clone().reshape(-1)
        n = self.low.numel()
        self.high = _vector(high, n, "high")
        if not bool(torch.isfinite(self.low).all()) or bool((self.high < self.low).any()):
            raise ValueError(f"bounds must be finite with low <= high, got {self.low.tolist()} .. {self.high.tolist()}")
        self.sigma0 = _vector(sigma, n, "sigma", low=0.0)
        self.sigma_min = _vector(sigma_min, n, "sigma_min", low=0.0)
        if not (isinstance(decay, (int, float)) and 0.0 < float(decay) <= 1.0):
            raise ValueError(f"decay must be in (0, 1], got {decay!r}")
        self.decay = float(decay)
        if isinstance(seed, torch.Generator):
            self.generator = seed
        else:
            if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
                raise ValueError(f"seed must be an integer >= 0 or a torch.Generator, got {seed!r}")
            self.generator = torch.Generator().manual_seed(seed)
        self.draws = 0
        self.reset()

    @property
    def size(self) -> int:
        return self.low.numel()

    @property
    def sigma(self) -> Tensor:
        """The scale the next draw uses: max(sigma_min, sigma_0 * decay^draws)."""
        return torch.maximum(self.sigma_min, self.sigma0 * self.decay**self.draws)

    def reset(self) -> None:
        """Start of an episode (an OU process restarts); the decay and the RNG go on."""

    def _unit(self) -> Tensor:
        raise NotImplementedError

    def noise(self) -> Tensor:
        """One draw sigma_k * z_k [n] (advances the RNG and the decay)."""
        out = self.sigma * self._unit()
        self.draws += 1
        return out

    def __call__(self, action: Tensor) -> Tensor:
        """clip(action + noise, low, high), float64 [n], detached."""
        a = torch.as_tensor(action, dtype=DTYPE).detach()
        if a.shape != (self.size,):
            raise ValueError(f"action must have shape ({self.size},), got {tuple(a.shape)}")
        return torch.minimum(torch.maximum(a + self.noise(), self.low), self.high)

    # ------------------------------------------------------------------ checkpointing
    def state_dict(self) -> dict[str, Any]:
        """RNG state, decay counter and the process state: what a bit-exact resume needs."""
        return {"kind": self.kind, "generator": self.generator.get_state(), "draws": self.draws}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if state.get("kind") != self.kind:
            raise ValueError(f"state is for exploration {state.get('kind')!r}, this is {self.kind!r}")
        draws = state["draws"]
        if isinstance(draws, bool) or not isinstance(draws, int) or draws < 0:
            raise ValueError(f"state['draws'] must be an integer >= 0, got {draws!r}")
        self.generator.set_state(state["generator"].clone())
        self.draws = draws

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(sigma={self.sigma0.tolist()}, decay={self.decay}, "
                f"sigma_min={self.sigma_min.tolist()})")


class NoExploration(Exploration):
    """a = pi(s): no noise (evaluation, or a purely greedy learner)."""

    kind = "none"

    def __init__(self, low: Sequence[float] | Tensor, high: Sequence[float] | Tensor, **kwargs: Any) -> None:
        super().__init__(low, high, 0.0, **kwargs)

    def _unit(self) -> Tensor:
        return torch.zeros(self.size, dtype=DTYPE)


class GaussianExploration(Exploration):
    """White Gaussian noise: z_k ~ N(0, I) independent."""

    kind = "gaussian"

    def _unit(self) -> Tensor:
        return torch.randn(self.size, generator=self.generator, dtype=DTYPE)


class OrnsteinUhlenbeckExploration(Exploration):
    """Unit-variance Ornstein–Uhlenbeck noise scaled by sigma_k.

    Extra args:
        dt: the control period (s), > 0.
        time_constant: the correlation time tau (s), > 0.
    """

    kind = "ou"

    def __init__(self, low: Sequence[float] | Tensor, high: Sequence[float] | Tensor,
                 sigma: Sequence[float] | Tensor | float, *, dt: float, time_constant: float,
                 **kwargs: Any) -> None:
        for name, v in (("dt", dt), ("time_constant", time_constant)):
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        self.rho = math.exp(-float(dt) / float(time_constant))
        # sqrt(1 - rho^2) via expm1: exact for dt << tau
        self.gain = math.sqrt(-math.expm1(-2.0 * float(dt) / float(time_constant)))
        self.state: Tensor | None = None
        super().__init__(low, high, sigma, **kwargs)

    def reset(self) -> None:
        # the first draw of an episode comes from the stationary law (drawn lazily in _unit,
        # so that constructing or resetting never consumes random numbers)
        self.state = None

    def _unit(self) -> Tensor:
        xi = torch.randn(self.size, generator=self.generator, dtype=DTYPE)
        self.state = xi if self.state is None else self.rho * self.state + self.gain * xi
        return self.state.clone()

    def state_dict(self) -> dict[str, Any]:
        out = super().state_dict()
        out["state"] = None if self.state is None else self.state.clone()
        return out

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        super().load_state_dict(state)
        s = state["state"]
        self.state = None if s is None else torch.as_tensor(s, dtype=DTYPE).clone()
