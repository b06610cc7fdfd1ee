r"""Wind disturbance tau_w (paper eq. con-dyn, Section "Simulation": "random wind").

The paper only says the wind is random; here it is a bounded first-order Gauss–Markov
(Ornstein–Uhlenbeck) force and moment :math:`\tau_w = [X, Y, N]` in the body frame,

.. math::

    \dot\tau_w = -\tau_w / T + \sqrt{2/T}\,\sigma\, w(t),

whose stationary standard deviation is :math:`\sigma` and correlation time :math:`T`.  Its exact
discretisation over a step dt (no Euler error, any dt) is

.. math::

    \tau_{k+1} = e^{-dt/T}\,\tau_k + \sigma \sqrt{1 - e^{-2 dt/T}}\;\xi_k,\qquad
    \xi_k \sim \mathcal N(0, I_3),

and the result is clipped to :math:`\pm` ``bound`` (the clipped value is the process state, so
the disturbance is bounded, as the robust MPC setting assumes, and stays Markov).  The default
0.3 N / 0.05 N m standard deviations are "a few tenths of a newton" against 16 N of full thrust.

Randomness comes only from the process's own ``torch.Generator``; :meth:`state_dict` captures
it with the current value, so a checkpoint resumes bit-identically.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor

from torchship.environment._checks import DTYPE, as_float, as_int, check_keys

__all__ = ["GaussMarkovWind"]


def _triple(value: object, name: str, *, strict: bool = False) -> tuple[float, float, float]:
    if isinstance(value, Tensor):
        value = value.tolist()
    if not isinstance(value, Sequence) or isinstance(value, str) or len(value) != 3:
        raise ValueError(f"{name} must have 3 entries [X, Y, N], got {value!r}")
    x, y, n = (as_float(v, f"{name}[{i}]", low=0.0, strict=strict) for i, v in enumerate(value))
    return x, y, n


class GaussMarkovWind:
    """Bounded first-order Gauss–Markov wind force/moment [X (N), Y (N), N (N m)], body frame.

    Args:
        time_constant: T in s, > 0 (correlation time).
        sigma: stationary standard deviations [3], >= 0.
        bound: clip limits [3], >= 0 (|tau_w| <= bound elementwise).
        seed: default seed (>= 0) used by :meth:`reset` when none is given.

    The process starts (at construction and on :meth:`reset`) from a draw of its stationary
    distribution, clipped, so a mission does not always begin in calm air.
    """

    def __init__(
        self,
        time_constant: float = 5.0,
        sigma: Sequence[float] = (0.3, 0.3, 0.05),
        bound: Sequence[float] = (0.6, 0.6, 0.1),
        seed: int = 0,
    ) -> None:
        self.time_constant = as_float(time_constant, "time_constant", low=0.0, strict=True)
        self.sigma = _triple(sigma, "sigma")
        self.bound = _triple(bound, "bound")
        self.seed = as_int(seed, "seed", low=0)
        self._sigma = torch.tensor(self.sigma, dtype=DTYPE)
        self._bound = torch.tensor(self.bound, dtype=DTYPE)
        self._generator = torch.Generator()
        self._value = torch.zeros(3, dtype=DTYPE)
        self.reset()

    def __repr__(self) -> str:
        return (f"GaussMarkovWind(time_constant={self.time_constant}, sigma={self.sigma}, "
                f"bound={self.bound}, seed={self.seed})")

    def __eq__(self, other: object) -> bool:
        """Configuration equality (the random state is not compared)."""
        return isinstance(other, GaussMarkovWind) and self.to_dict() == other.to_dict()

    def __hash__(self) -> int:
        return hash(repr(self))

    @property
    def value(self) -> Tensor:
        """The current tau_w [3] (a copy)."""
        return self._value.clone()

    def reset(self, seed: int | None = None) -> Tensor:
        """Re-seed (``seed`` or the configured one) and draw the initial value; returns it."""
        seed = self.seed if seed is None else as_int(seed, "seed", low=0)
        self._generator.manual_seed(seed)
        xi = torch.randn(3, generator=self._generator, dtype=DTYPE)
        self._value = self._clip(self._sigma * xi)
        return self.value

    def sample(self, dt: float) -> Tensor:
        """Advance the process by dt seconds (exact discretisation) and return the new tau_w."""
        dt = as_float(dt, "dt", low=0.0, strict=True)
        decay = math.exp(-dt / self.time_constant)
        # sqrt(1 - e^{-2dt/T}) via expm1 keeps precision for dt << T
        gain = math.sqrt(-math.expm1(-2.0 * dt / self.time_constant))
        xi = torch.randn(3, generator=self._generator, dtype=DTYPE)
        self._value = self._clip(decay * self._value + gain * self._sigma * xi)
        return self.value

    def _clip(self, tau: Tensor) -> Tensor:
        return torch.maximum(torch.minimum(tau, self._bound), -self._bound)

    # ------------------------------------------------------------------ checkpointing
    def state_dict(self) -> dict[str, Tensor]:
        """Generator state and current value: what a bit-exact resume needs."""
        return {"generator": self._generator.get_state(), "value": self._value.clone()}

    def load_state_dict(self, state: Mapping[str, Tensor]) -> None:
        """Restore :meth:`state_dict` (the configuration is this object's own)."""
        check_keys(state, {"generator", "value"}, "GaussMarkovWind state")
        value = torch.as_tensor(state["value"], dtype=DTYPE)
        if value.shape != (3,) or not bool(torch.isfinite(value).all()):
            raise ValueError(f"state['value'] must be a finite tensor of shape (3,), got {value!r}")
        gen = state["generator"]
        if not isinstance(gen, Tensor) or gen.dtype != torch.uint8:
            raise ValueError("state['generator'] must be the uint8 tensor from Generator.get_state()")
        self._generator.set_state(gen.clone())
        self._value = value.clone()

    # ------------------------------------------------------------------ configuration
    def to_dict(self) -> dict[str, Any]:
        """The configuration (not the random state): JSON-safe, exact round trip."""
        return {
            "time_constant": self.time_constant,
            "sigma": list(self.sigma),
            "bound": list(self.bound),
            "seed": self.seed,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> GaussMarkovWind:
        """Inverse of :meth:`to_dict`; unknown or missing keys raise ValueError."""
        check_keys(data, {"time_constant", "sigma", "bound", "seed"}, "GaussMarkovWind")
        return cls(data["time_constant"], data["sigma"], data["bound"], data["seed"])

    @classmethod
    def calm(cls) -> GaussMarkovWind:
        """No wind (sigma = bound = 0)."""
        return cls(sigma=(0.0, 0.0, 0.0), bound=(0.0, 0.0, 0.0))
