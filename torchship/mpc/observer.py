r"""Disturbance observer for offset-free prediction: the plant's one-step prediction error.

The MPC's model knows neither the ocean current nor the wind.  Near the target a constant
push makes any MPC with a quadratic cost settle at an offset (measured here: the ship hovering
1-3 m from the target, outside the 1 m target radius, until the time limit).  The textbook
remedy (offset-free MPC, Pannocchia & Rawlings) adds a disturbance to the prediction model,
:math:`x_{+} = f(x, u) + \hat d`, with :math:`\hat d` the filtered one-step error

.. math::

    \hat d_{t+1} = (1 - \beta)\, \hat d_t + \beta\, \big(s_{t+1} - f(s_t, a_t)\big),
    \qquad 0 < \beta \le 1,

of the nominal model f (all thrusters healthy, no current, no wind).  For a disturbance that
is constant over the samples the estimate converges to it geometrically (rate 1 - beta) and
the closed loop has no steady-state offset.  ``ScenarioTreeMPC.value(s, disturbance=d_hat)``
uses it; d = 0 is the paper's model.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from torchship.vessel import CyberShip2

__all__ = ["PredictionErrorObserver"]


class PredictionErrorObserver:
    """Filtered one-step prediction error d_hat [6] of ``vessel``'s nominal model.

    Args:
        vessel: the prediction model (the MPC's).
        dt: sampling time (s).
        gain: beta in (0, 1]: the weight of the newest error.
    """

    def __init__(self, vessel: CyberShip2, dt: float, gain: float = 0.3) -> None:
        if not (isinstance(gain, (int, float)) and 0.0 < gain <= 1.0):
            raise ValueError(f"gain must be in (0, 1], got {gain!r}")
        if not (isinstance(dt, (int, float)) and dt > 0):
            raise ValueError(f"dt must be > 0 seconds, got {dt!r}")
        self.vessel, self.dt, self.gain = vessel, float(dt), float(gain)
        self._d = np.zeros(6)

    @property
    def estimate(self) -> Tensor:
        """The current estimate d_hat [6] (a copy)."""
        return torch.tensor(self._d)

    def reset(self) -> None:
        self._d = np.zeros(6)

    def update(self, state: Tensor, action: Tensor, next_state: Tensor) -> Tensor:
        """Take one transition (s_t, a_t, s_{t+1}) of the plant; returns the new estimate."""
        s, a, s1 = (np.asarray(torch.as_tensor(t, dtype=torch.float64), dtype=float) for t in (state, action, next_state))
        error = s1 - self.vessel.step_np(s[None], a[None], self.dt)[0]
        if not np.isfinite(error).all():
            raise ValueError("the transition contains NaN or inf")
        self._d = (1.0 - self.gain) * self._d + self.gain * error
        return self.estimate

    def state_dict(self) -> dict[str, Any]:
        return {"estimate": self._d.tolist(), "gain": self.gain}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._d = np.asarray(state["estimate"], dtype=float).reshape(6)
