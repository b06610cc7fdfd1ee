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

That additive d is a poor model of an ocean current on this ship, which is directionally
unstable (the sway-yaw linearisation has an eigenvalue of ~ +1.4 /s at 1 m/s, a hand-derived
fact pinned in the vessel tests) and turns all the time: a current enters the dynamics through
the relative velocity nu_r = nu - J(psi)^T v_c, whose body-frame components rotate with psi.
Measured on three evaluation missions whose target lies in a 0.25-0.3 m/s current: the terminal
controller with d_hat circled 2-4 m off the target for 175-362 steps (one until the time
limit), and arrived in 20 steps once the current was removed from the plant (ad hoc replay).

:class:`CurrentObserver` models the current itself.  For a *uniform* current the relative
velocity obeys the no-current dynamics exactly (Galilean invariance, a vessel test) and
:math:`\dot p = J(\psi)\nu_r + v_c`, so in the coordinates
:math:`T_c(s) = (p, \psi, \nu - J(\psi)^\top v_c)` the plant is the MPC's model plus the
constant drift

.. math::

    T_c(s_{t+1}) = f(T_c(s_t), a_t) + d(v_c), \qquad d(v_c) = (v_c\,dt, 0, 0, 0, 0),

i.e. the additive-disturbance form the MPC already has, with the state mapped by T_c.  Each
transition gives the least-squares current :math:`\tilde v_c = \arg\min_c
|T_c(s_{t+1}) - f(T_c(s_t), a_t) - d(c)|^2` (four Gauss-Newton steps from the estimate: from
rest a fit needs ~4, measured), and
:math:`\hat v_c \leftarrow (1 - \beta)\hat v_c + \beta \tilde v_c`.  The wind and the
current's variation in space are what remains of the one-step error.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from torchship.vessel import CyberShip2

__all__ = ["CurrentObserver", "PredictionErrorObserver"]


def _transition(state: Tensor, action: Tensor, next_state: Tensor) -> tuple[np.ndarray, ...]:
    s, a, s1 = (np.asarray(torch.as_tensor(t, dtype=torch.float64), dtype=float) for t in (state, action, next_state))
    if not (np.isfinite(s).all() and np.isfinite(a).all() and np.isfinite(s1).all()):
        raise ValueError("the transition contains NaN or inf")
    return s, a, s1


class _FilteredObserver:
    """An estimate x_hat <- (1 - beta) x_hat + beta m(s_t, a_t, s_{t+1}) of one measurement per
    transition; subclasses give ``size``, ``_measure`` and how the MPC uses the estimate
    (``model_state``, ``disturbance``)."""

    size: int

    def __init__(self, vessel: CyberShip2, dt: float, gain: float = 0.3) -> None:
        if not (isinstance(gain, (int, float)) and not isinstance(gain, bool) and 0.0 < gain <= 1.0):
            raise ValueError(f"gain must be in (0, 1], got {gain!r}")
        if not (isinstance(dt, (int, float)) and dt > 0):
            raise ValueError(f"dt must be > 0 seconds, got {dt!r}")
        self.vessel, self.dt, self.gain = vessel, float(dt), float(gain)
        self._x = np.zeros(self.size)

    @property
    def estimate(self) -> Tensor:
        """The current estimate (a copy)."""
        return torch.tensor(self._x)

    def reset(self) -> None:
        self._x = np.zeros(self.size)

    def _measure(self, s: np.ndarray, a: np.ndarray, s1: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def update(self, state: Tensor, action: Tensor, next_state: Tensor) -> Tensor:
        """Take one transition (s_t, a_t, s_{t+1}) of the plant; returns the new estimate."""
        m = self._measure(*_transition(state, action, next_state))
        if not np.isfinite(m).all():  # a singular fit (cannot happen with a finite transition)
            raise ValueError(f"the measurement is not finite: {m.tolist()}")
        self._x = (1.0 - self.gain) * self._x + self.gain * m
        return self.estimate

    def state_dict(self) -> dict[str, Any]:
        return {"estimate": self._x.tolist(), "gain": self.gain}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._x = np.asarray(state["estimate"], dtype=float).reshape(self.size)


class PredictionErrorObserver(_FilteredObserver):
    """Filtered one-step prediction error d_hat [6] of ``vessel``'s nominal model.

    The MPC solves from :meth:`model_state` (the state itself) with ``disturbance``
    (= ``estimate``), the interface :class:`CurrentObserver` shares.

    Args:
        vessel: the prediction model (the MPC's).
        dt: sampling time (s).
        gain: beta in (0, 1]: the weight of the newest error.
    """

    size = 6

    @property
    def disturbance(self) -> Tensor:
        """The model's additive disturbance d [6]."""
        return self.estimate

    def model_state(self, state: Tensor) -> Tensor:
        """The state the MPC solves from: ``state`` itself."""
        return state

    def _measure(self, s: np.ndarray, a: np.ndarray, s1: np.ndarray) -> np.ndarray:
        return s1 - self.vessel.step_np(s[None], a[None], self.dt)[0]


def relative_state(state: np.ndarray, current: np.ndarray) -> np.ndarray:
    """T_c(s): the body-frame velocities relative to the earth-frame current [2] (rows [n, 6])."""
    out = np.array(state, dtype=float)
    c, s = np.cos(out[..., 2]), np.sin(out[..., 2])
    out[..., 3] -= c * current[..., 0] + s * current[..., 1]
    out[..., 4] -= -s * current[..., 0] + c * current[..., 1]
    return out


class CurrentObserver(_FilteredObserver):
    """Filtered estimate v_c_hat [2] (earth frame, m/s) of a locally uniform current.

    The MPC solves from :meth:`model_state` = T_c(s) with the drift ``disturbance`` = d(v_c_hat)
    (module docstring); its first input is the plant's.

    Args:
        vessel: the prediction model (the MPC's).
        dt: sampling time (s).
        gain: beta in (0, 1]: the weight of the newest transition's least-squares current.
    """

    size = 2
    _FD = 1e-6  # step of the Gauss-Newton Jacobian's differences (the map is smooth in c)

    @property
    def disturbance(self) -> Tensor:
        """d(v_c_hat) = (v_c_hat dt, 0, 0, 0, 0) [6]: the drift of the model in T_c coordinates."""
        return torch.tensor(np.concatenate((self._x * self.dt, np.zeros(4))))

    def model_state(self, state: Tensor) -> Tensor:
        """T_c(state) with the estimate: the velocities relative to the current (with autograd
        to a ``state`` that has it; the estimate is held fixed)."""
        out = torch.from_numpy(relative_state(np.asarray(state.detach(), dtype=float), self._x))
        if not (isinstance(state, Tensor) and state.requires_grad):
            return out
        # the same values, and dT_c/ds: T_c is the identity but for u, v's terms in psi
        c, s = torch.cos(state[..., 2]), torch.sin(state[..., 2])
        vc = torch.as_tensor(self._x, dtype=state.dtype)
        shift = torch.stack((c * vc[0] + s * vc[1], -s * vc[0] + c * vc[1]), -1)
        graph = torch.cat((state[..., :3], state[..., 3:5] - shift, state[..., 5:]), -1)
        return out + (graph - graph.detach())

    def residual(self, s: np.ndarray, a: np.ndarray, s1: np.ndarray, currents: np.ndarray) -> np.ndarray:
        """T_c(s1) - f(T_c(s), a) - d(c) for each row of ``currents`` [n, 2] -> [n, 6]."""
        n = currents.shape[0]
        pred = self.vessel.step_np(relative_state(np.broadcast_to(s, (n, 6)), currents), np.broadcast_to(a, (n, 3)),
                                   self.dt)
        pred[:, :2] += currents * self.dt
        return relative_state(np.broadcast_to(s1, (n, 6)), currents) - pred

    def fit(self, s: np.ndarray, a: np.ndarray, s1: np.ndarray, iterations: int = 4) -> np.ndarray:
        """The least-squares current of one transition (Gauss-Newton from the estimate)."""
        c = self._x.copy()
        h = self._FD
        for _ in range(iterations):
            r = self.residual(s, a, s1, np.stack((c, c + (h, 0.0), c + (0.0, h))))
            jac = (r[1:] - r[0]).T / h  # [6, 2]
            c = c - np.linalg.lstsq(jac, r[0], rcond=None)[0]
        return c

    _measure = fit
