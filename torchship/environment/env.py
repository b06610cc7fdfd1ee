r"""The simulated ship as a ``gymnasium.Env`` (paper Section "Simulation", MDP of eq. Qlearning).

One step applies the thrust a (held over the control period dt) to the true plant

.. math::

    s_{k+1} = f^{\mathrm{real}}(s_k, a_k, \zeta_k):\quad
    \text{eq. con-dyn with the current map } v_c(p) \text{ and the wind } \tau_{w,k},

integrated with ``mission.substeps`` RK4 substeps (finer than the MPC's model, which sees
neither current nor wind).  The wind is held constant over the step (zero-order hold) and then
advanced by its exact Gauss–Markov discretisation.  The reward is :math:`-L(s_k, a_k)`, the
baseline stage cost at the state where the action is applied (eq. Qlearning's L).

- observation: the state s = [x, y, psi, u, v, r], float64, unbounded Box (psi is not wrapped).
- action: the thrust a = [f1, f2, f3] in N, Box(a_min, a_max). The env **raises** on actions
  outside the bounds by more than 1e-9 (a controller that asks for them has a bug worth seeing);
  within 1e-9 it clips, so solver rounding at an active bound passes.
- terminated: |p - target| < target_radius. truncated: after time_limit (round(T/dt) steps).
  A collision does not end the episode; it is reported in ``info`` and priced by L.
- seeding: ``reset(seed)`` re-seeds the wind with ``seed``, or with ``mission.seed`` when seed is
  None, so an episode is a function of (mission, seed, actions): same inputs, same bits.
  (This differs from gymnasium's usual "None continues the previous stream" on purpose: a
  mission is meant to be replayable.)

Observations and infos are numpy (what gymnasium expects); :attr:`ShipEnv.state` gives the
state as a float64 torch tensor for the MPC.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from torch import Tensor

from torchship.environment._checks import as_int, as_tensor, check_keys
from torchship.environment.cost import StageCost, stage_cost
from torchship.environment.mission import Mission
from torchship.environment.wind import GaussMarkovWind
from torchship.vessel import CyberShip2

__all__ = ["ShipEnv"]

ACTION_TOLERANCE = 1e-9


class ShipEnv(gym.Env[np.ndarray, np.ndarray]):
    """Cybership II on a :class:`Mission` (see the module docstring).

    Args:
        mission: start, target, obstacles, current, wind, timing and cost weights.
        vessel: the true plant; the default Cybership II if None.

    Attributes:
        mission, vessel: as given. t: simulated time in s. state: the state (torch, a copy).
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, mission: Mission, vessel: CyberShip2 | None = None) -> None:
        if not isinstance(mission, Mission):
            raise ValueError(f"mission must be a Mission, got {type(mission).__name__}")
        if vessel is not None and not isinstance(vessel, CyberShip2):
            raise ValueError(f"vessel must be a CyberShip2 or None, got {type(vessel).__name__}")
        self.mission = mission
        self.vessel = vessel if vessel is not None else CyberShip2()
        self.render_mode = None
        self._a_min = self.vessel.a_min.clone()
        self._a_max = self.vessel.a_max.clone()
        self.action_space = spaces.Box(
            low=self._a_min.numpy().copy(), high=self._a_max.numpy().copy(), dtype=np.float64
        )
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(6,), dtype=np.float64)
        # the env's own copy: the mission keeps only the configuration
        self._wind = GaussMarkovWind.from_dict(mission.wind.to_dict())
        # a zero map is passed as None so the plant skips the current terms entirely
        self._current = mission.current if mission.current.n > 0 else None
        # the plant's compiled integrator (~0.03 ms a step against ~20 ms of torch RK4 on 3-vectors);
        # a subclass of CyberShip2 may change the dynamics, so it integrates through its own step
        self._compiled = type(self.vessel) is CyberShip2
        self._rbf = None if self._current is None else self._current.rbf_arrays()
        self._state: Tensor | None = None
        self._steps = 0
        self._done = False

    # ------------------------------------------------------------------ properties
    @property
    def t(self) -> float:
        """Simulated time in s (steps x dt, so it does not drift with rounding)."""
        return self._steps * self.mission.dt

    @property
    def state(self) -> Tensor:
        """The current state [6] (float64 torch, a copy)."""
        return self._require_state().clone()

    def _require_state(self) -> Tensor:
        if self._state is None:
            raise RuntimeError("call reset() before using the environment")
        return self._state

    # ------------------------------------------------------------------ gymnasium API
    def reset(
        self, *, seed: int | None = None, options: Mapping[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start state, wind re-seeded (``seed`` or ``mission.seed``). Returns (obs, info).

        options: ``{"start": state (6,)}`` starts elsewhere than ``mission.start``.
        info: as in :meth:`step` without ``cost``; ``tau_wind`` is the wind the first step applies.
        """
        if seed is not None:
            seed = as_int(seed, "seed", low=0)  # before gymnasium, for a ValueError naming it
        super().reset(seed=seed)
        options = {} if options is None else options
        if not isinstance(options, Mapping) or set(options) - {"start"}:
            raise ValueError(f"options may only contain 'start', got {options!r}")
        start = self.mission.start
        if "start" in options:
            start = as_tensor(options["start"], "options['start']", 6)
            if start.shape != (6,):
                raise ValueError(f"options['start'] must have shape (6,), got {tuple(start.shape)}")
        self._wind.reset(self.mission.seed if seed is None else seed)
        self._state = start.detach().clone()
        self._steps = 0
        self._done = False
        return self._obs(), self._info(None, None)

    def step(self, action: np.ndarray | Tensor) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply the thrust for dt; returns (obs, reward = -L(s, a), terminated, truncated, info).

        info: ``cost`` (dict of the parts of L, floats), ``collision`` (any h(p) > 0 at the new
        state: the paper's constraint eq. obs is violated), ``clearance`` (min signed Euclidean
        clearance of the ship's circle over the obstacles, m; inf without obstacles),
        ``current`` (v_c at the new position, (2,)), ``tau_wind`` (the wind held over this step,
        (3,)), ``time`` (s, after the step).
        """
        s = self._require_state()
        if self._done:
            raise RuntimeError("the episode has ended (terminated or truncated); call reset()")
        a = self.check_action(action)
        tau_w = self._wind.value
        cost = stage_cost(s, a, self.mission, self.vessel)
        s_next = self._integrate(s, a, tau_w)
        if not bool(torch.isfinite(s_next).all()):
            raise RuntimeError(f"the plant diverged (non-finite state) from s = {s.tolist()}, a = {a.tolist()}")
        self._wind.sample(self.mission.dt)
        self._state = s_next
        self._steps += 1
        terminated = self._in_target(s_next)
        truncated = self._steps >= self.mission.max_steps
        self._done = terminated or truncated
        return self._obs(), -float(cost.total), terminated, truncated, self._info(cost, tau_w)

    def _integrate(self, s: Tensor, a: Tensor, tau_w: Tensor) -> Tensor:
        """s_{k+1}: RK4 over dt in ``mission.substeps`` steps, the current at every stage."""
        m = self.mission
        if self._compiled:
            return torch.from_numpy(self.vessel.plant_step_np(
                s.numpy(), a.numpy(), m.dt, current_rbf=self._rbf, tau_wind=tau_w.numpy(), substeps=m.substeps))
        return self.vessel.step(s, a, m.dt, current=self._current, tau_wind=tau_w, substeps=m.substeps)

    def transition_jacobians(self, state: Tensor, action: Tensor, tau_wind: Tensor | np.ndarray,
                             step: float = 1e-6) -> tuple[Tensor, Tensor]:
        """dF/ds [6, 6] and dF/da [6, 3] of the step :meth:`step` made from ``state`` with
        ``action`` and the wind it held (``info["tau_wind"]``): central differences of the
        compiled plant (each 0.03 ms; relative error ~1e-9 at the default ``step``), or
        autograd through the vessel's own torch step for a subclass of CyberShip2."""
        s = torch.as_tensor(state, dtype=torch.float64).detach()
        a = torch.as_tensor(action, dtype=torch.float64).detach()
        tau = torch.as_tensor(tau_wind, dtype=torch.float64)
        if not self._compiled:
            m = self.mission
            f = lambda x, u: self.vessel.step(x, u, m.dt, current=self._current, tau_wind=tau,  # noqa: E731
                                              substeps=m.substeps)
            return torch.func.jacrev(f, argnums=(0, 1))(s, a)
        z = torch.cat((s, a)).numpy()
        cols = []
        for i in range(9):
            e = np.zeros(9)
            e[i] = step * max(1.0, abs(z[i]))
            hi = self._integrate(torch.from_numpy(z[:6] + e[:6]), torch.from_numpy(z[6:] + e[6:]), tau)
            lo = self._integrate(torch.from_numpy(z[:6] - e[:6]), torch.from_numpy(z[6:] - e[6:]), tau)
            cols.append((hi - lo) / (2 * e[i]))
        jac = torch.stack(cols, 1)
        return jac[:, :6], jac[:, 6:]

    def check_action(self, action: np.ndarray | Tensor) -> Tensor:
        """The action as a float64 tensor (3,), clipped within 1e-9 of the bounds; else ValueError."""
        a = as_tensor(action, "action", 3).detach()
        if a.shape != (3,):
            raise ValueError(f"action must have shape (3,), got {tuple(a.shape)}")
        lo, hi = self._a_min, self._a_max
        if bool((a < lo - ACTION_TOLERANCE).any() | (a > hi + ACTION_TOLERANCE).any()):
            raise ValueError(
                f"action {a.tolist()} is outside the allowed range a_min = {lo.tolist()} .. "
                f"a_max = {hi.tolist()} (by more than {ACTION_TOLERANCE:g}; the env does not clip)"
            )
        return torch.minimum(torch.maximum(a, lo), hi)

    # ------------------------------------------------------------------ observation / info
    def _in_target(self, s: Tensor) -> bool:
        return float(torch.linalg.vector_norm(s[:2] - self.mission.target)) < self.mission.target_radius

    def _obs(self) -> np.ndarray:
        # a fresh array every call: users keep what we return (gymnasium checks this)
        return self._require_state().detach().numpy().copy()

    def _info(self, cost: StageCost | None, tau_w: Tensor | None) -> dict[str, Any]:
        s = self._require_state()
        p = s[:2]
        h = self.mission.h(p)
        clearance = self.mission.clearance(p)
        current = self.mission.current.velocity(p)
        info: dict[str, Any] = {
            "time": self.t,
            "collision": bool((h > 0).any()) if h.numel() else False,
            "clearance": float(clearance.min()) if clearance.numel() else math.inf,
            "current": current.detach().numpy().copy(),
            "tau_wind": (self._wind.value if tau_w is None else tau_w).numpy().copy(),
        }
        if cost is not None:
            info["cost"] = cost.as_floats()
        return info

    # ------------------------------------------------------------------ checkpointing
    def get_state(self) -> dict[str, Any]:
        """Everything a resume needs: plant state, step count, wind process, gymnasium RNG."""
        return {
            "mission": self.mission.to_dict(),
            "state": None if self._state is None else self._state.clone(),
            "steps": self._steps,
            "done": self._done,
            "wind": self._wind.state_dict(),
            "np_random": None if self._np_random is None else self._np_random.bit_generator.state,
            "np_random_seed": self._np_random_seed,
        }

    def set_state(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`get_state` (it must come from an env on an equal mission)."""
        check_keys(state, {"mission", "state", "steps", "done", "wind", "np_random", "np_random_seed"}, "ShipEnv state")
        if state["mission"] != self.mission.to_dict():
            raise ValueError("state comes from a different mission")
        s = state["state"]
        if s is not None:
            s = as_tensor(s, "state['state']", 6).detach().clone()
            if s.shape != (6,):
                raise ValueError(f"state['state'] must have shape (6,), got {tuple(s.shape)}")
        self._wind.load_state_dict(state["wind"])
        if state["np_random"] is None:
            self._np_random = None
        else:
            bit_generator = getattr(np.random, state["np_random"]["bit_generator"])()
            bit_generator.state = state["np_random"]
            self._np_random = np.random.Generator(bit_generator)
        self._np_random_seed = state["np_random_seed"]
        self._state = s
        self._steps = as_int(state["steps"], "state['steps']", low=0)
        self._done = bool(state["done"])
