r"""A mission: start, target, obstacles, current map, wind and the cost weights (paper "Simulation").

The task is target tracking: leave ``start`` and reach the disc of radius ``target_radius``
around ``target`` while avoiding the elliptic obstacles (eq. obs) under a random current map
(RBF gradient) and a random wind, trading time against energy through the baseline stage
cost L (:mod:`torchship.environment.cost`):

.. math::

    L(s, a) = |X u| + |Y v| + |N r| + T + c^\top \max(0, h(p) + d).

A :class:`Mission` is a value (frozen, compared by content) and round-trips exactly through
:meth:`Mission.to_dict` / :meth:`Mission.to_json` (floats are written with Python's shortest
round-trip repr).  The wind entry is the *configuration* of the wind process; the environment
runs its own copy, so a mission never carries random state.

``Mission.paper`` numbers (the paper does not give its geometry; these are chosen to match its
description and figure):

- start at rest at the origin, heading straight at the target;
- target (40, 10) m, 41.2 m away: well beyond the MPC's reach (N = 20 x dt = 0.5 s = 10 s,
  ~13 m at the ~1.3 m/s top speed), so the learned terminal cost matters;
- obstacle 1 centre (13, 4.5), radii (2.5, 3.5): the straight route crosses it;
  obstacle 2 centre (26, 4), radii (3, 2), on the other side of the route: the straight route
  clips its edge (h up to 0.2: the ship's circle would overlap it by 0.3 m); the ship weaves
  between them (west of 1, east of 2) or goes around both;
- vessel radius 0.65 m (half the 1.255 m hull length: a circle covering the hull);
- target radius 1 m; time limit 120 s (~3.5x the 32 s straight run at top speed);
- time penalty T = 20 per step, comparable to the ~21 W power of full ahead (16 N at 1.3 m/s),
  so that going slower to save energy and arriving sooner are a real trade-off;
- danger distance d = 0.3 (the penalty starts where the inflated ellipse scaled by
  sqrt(1.3) ~ 1.14 would be touched) with weights c = (200, 200): one step of the deepest
  violation (h + d = 1.3) costs 260, ~13 steps of time penalty;
- current: N_c = 2 RBFs, centres uniform in the mission area (-5..45 north, -5..15 east),
  widths 6-15 m, peak speeds 0.1-0.25 m/s; wind: the default Gauss–Markov process; both from
  the seed.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from torchship.environment._checks import (
    DTYPE,
    as_float,
    as_generator,
    as_int,
    as_pair,
    as_vector,
    check_keys,
)
from torchship.environment.current import CurrentField
from torchship.environment.obstacles import Ellipse, obstacles_distance, obstacles_h
from torchship.environment.wind import GaussMarkovWind

__all__ = ["Mission"]

_FORMAT = "torchship.Mission/1"

# Mission.paper geometry (see the module docstring for the reasons)
_PAPER_TARGET = (40.0, 10.0)
_PAPER_OBSTACLES = (((13.0, 4.5), (2.5, 3.5)), ((26.0, 4.0), (3.0, 2.0)))
_PAPER_CURRENT_REGION = ((-5.0, 45.0), (-5.0, 15.0))
_DEFAULT_VESSEL_RADIUS = 0.65
_DEFAULT_OBSTACLE_WEIGHT = 200.0


@dataclass(frozen=True, eq=False)
class Mission:
    """One mission (see the module docstring). Tensors are float64 copies; treat as read-only.

    Args:
        start: initial state [x, y, psi, u, v, r] (6,).
        target: target position [x, y] (2,) in m.
        target_radius: the mission ends when |p - target| < target_radius (m, > 0).
        obstacles: elliptic obstacles. An Ellipse given with ``vessel_radius`` 0 (plain
            geometry) takes the mission's ``vessel_radius``; any other value must equal it.
        current: the true current map (the MPC never sees it).
        wind: the wind process configuration (the env runs a copy).
        time_limit: episode length in s (truncation), >= dt.
        dt: control period in s (the MPC's sampling time), > 0.
        substeps: RK4 substeps of the plant per control period, >= 1.
        time_penalty: T in L, >= 0.
        danger_distance: d in L, >= 0.
        obstacle_weights: c in L, one per obstacle, >= 0; default 200 each.
        vessel_radius: r_o in m, >= 0.
        seed: default seed of the episode's randomness (the wind), >= 0.
    """

    start: Tensor
    target: Tensor
    target_radius: float = 1.0
    obstacles: Sequence[Ellipse] = ()
    current: CurrentField = field(default_factory=CurrentField.zero)
    wind: GaussMarkovWind = field(default_factory=GaussMarkovWind)
    time_limit: float = 120.0
    dt: float = 0.5
    substeps: int = 10
    time_penalty: float = 20.0
    danger_distance: float = 0.3
    obstacle_weights: Tensor | Sequence[float] | None = None
    vessel_radius: float = _DEFAULT_VESSEL_RADIUS
    seed: int = 0

    def __post_init__(self) -> None:
        put = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731 (frozen)
        put("start", as_vector(self.start, "start", 6))
        put("target", as_vector(self.target, "target", 2))
        put("target_radius", as_float(self.target_radius, "target_radius", low=0.0, strict=True))
        put("vessel_radius", as_float(self.vessel_radius, "vessel_radius", low=0.0))
        put("obstacles", self._check_obstacles(self.obstacles, self.vessel_radius))
        if not isinstance(self.current, CurrentField):
            raise ValueError(f"current must be a CurrentField, got {type(self.current).__name__}")
        if not isinstance(self.wind, GaussMarkovWind):
            raise ValueError(f"wind must be a GaussMarkovWind, got {type(self.wind).__name__}")
        put("dt", as_float(self.dt, "dt", low=0.0, strict=True))
        put("time_limit", as_float(self.time_limit, "time_limit", low=self.dt))
        put("substeps", as_int(self.substeps, "substeps", low=1))
        put("time_penalty", as_float(self.time_penalty, "time_penalty", low=0.0))
        put("danger_distance", as_float(self.danger_distance, "danger_distance", low=0.0))
        put("obstacle_weights", self._check_weights(self.obstacle_weights, len(self.obstacles)))
        put("seed", as_int(self.seed, "seed", low=0))
        self._check_geometry()

    @staticmethod
    def _check_obstacles(obstacles: object, vessel_radius: float) -> tuple[Ellipse, ...]:
        if isinstance(obstacles, (str, bytes)) or not isinstance(obstacles, Sequence):
            raise ValueError(f"obstacles must be a sequence of Ellipse, got {type(obstacles).__name__}")
        out = []
        for j, obs in enumerate(obstacles):
            if not isinstance(obs, Ellipse):
                raise ValueError(f"obstacles[{j}] must be an Ellipse, got {type(obs).__name__}")
            if obs.vessel_radius == 0.0:
                obs = obs.with_vessel_radius(vessel_radius)
            elif obs.vessel_radius != vessel_radius:
                raise ValueError(
                    f"obstacles[{j}].vessel_radius = {obs.vessel_radius} differs from the mission's "
                    f"vessel_radius = {vessel_radius}"
                )
            out.append(obs)
        return tuple(out)

    @staticmethod
    def _check_weights(weights: object, n: int) -> Tensor:
        if weights is None:
            return torch.full((n,), _DEFAULT_OBSTACLE_WEIGHT, dtype=DTYPE)
        w = as_vector(weights, "obstacle_weights")
        if w.shape != (n,):
            raise ValueError(f"obstacle_weights must have one entry per obstacle ({n}), got {tuple(w.shape)}")
        if not bool((w >= 0).all()):
            raise ValueError(f"obstacle_weights must be >= 0, got {w.tolist()}")
        return w

    def _check_geometry(self) -> None:
        # A mission that starts in collision or ends inside an obstacle is a set-up error.
        for name, p in (("start", self.start[:2]), ("target", self.target)):
            h = obstacles_h(self.obstacles, p)
            for j, hj in enumerate(h.tolist()):
                if hj > 0:
                    raise ValueError(f"{name} lies inside obstacles[{j}] (h = {hj:.3g} > 0)")
        gap = float(torch.linalg.vector_norm(self.start[:2] - self.target))
        if gap < self.target_radius:
            raise ValueError(f"target is within target_radius of start ({gap:.3g} < {self.target_radius})")

    # ------------------------------------------------------------------ value semantics
    def __eq__(self, other: object) -> bool:
        return isinstance(other, Mission) and self.to_dict() == other.to_dict()

    def __hash__(self) -> int:
        return hash(self.to_json())

    def replace(self, **changes: Any) -> Mission:
        """A validated copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    # ------------------------------------------------------------------ geometry helpers
    @property
    def max_steps(self) -> int:
        """Control steps before truncation: round(time_limit / dt), at least 1."""
        return max(1, round(self.time_limit / self.dt))

    def h(self, position: Tensor) -> Tensor:
        """Obstacle functions h_j(p) [..., N_o] (eq. obs; > 0 means collision)."""
        return obstacles_h(self.obstacles, position)

    def clearance(self, position: Tensor) -> Tensor:
        """Signed Euclidean clearance of the ship's circle to each obstacle [..., N_o] (m)."""
        return obstacles_distance(self.obstacles, position)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def paper(cls, seed: int = 0, **overrides: Any) -> Mission:
        """The paper's set-up: fixed start, target and two obstacles; current and wind from ``seed``.

        The current map is ``CurrentField.random(seed, region=(-5..45, -5..15))`` and the wind
        process's seed is ``seed``, so missions with different seeds differ only in them (the
        paper's 7 missions).  ``overrides`` replace any other field.
        """
        seed = as_int(seed, "seed", low=0)
        target = torch.tensor(_PAPER_TARGET, dtype=DTYPE)
        heading = math.atan2(float(target[1]), float(target[0]))
        fields: dict[str, Any] = dict(
            start=torch.tensor([0.0, 0.0, heading, 0.0, 0.0, 0.0], dtype=DTYPE),
            target=target,
            obstacles=[Ellipse(c, r) for c, r in _PAPER_OBSTACLES],
            current=CurrentField.random(seed, region=_PAPER_CURRENT_REGION, n=2),
            wind=GaussMarkovWind(seed=seed),
            seed=seed,
        )
        fields.update(overrides)
        return cls(**fields)

    @classmethod
    def random(
        cls,
        seed: int,
        n_obstacles: int = 2,
        distance: tuple[float, float] = (35.0, 45.0),
        bearing: tuple[float, float] = (-math.pi / 4, math.pi / 4),
        radii: tuple[float, float] = (1.5, 4.0),
        lateral: float = 3.0,
        clearance: float = 2.0,
        **overrides: Any,
    ) -> Mission:
        """A random mission for generalisation studies.

        Start at rest at the origin heading at the target; target at a distance uniform in
        ``distance`` (m) and a bearing uniform in ``bearing`` (rad from north).  Each obstacle's
        centre lies at a uniform fraction 0.25-0.75 of the start-target segment, shifted sideways
        by up to +-``lateral`` m; its radii are uniform in ``radii``.  An obstacle is redrawn
        while the ship's circle at the start or at the target would be closer than
        ``clearance`` m to it.  The current map (region: the mission's bounding box + 5 m) and
        the wind seed follow.  Everything comes from one generator seeded with ``seed``, drawn
        in this order: target, obstacles, current.
        """
        seed = as_int(seed, "seed", low=0)
        n_obstacles = as_int(n_obstacles, "n_obstacles", low=0)
        d0, d1 = as_pair(distance, "distance", low=0.0, strict=True)
        b0, b1 = as_pair(bearing, "bearing")
        r0, r1 = as_pair(radii, "radii", low=0.0, strict=True)
        lateral = as_float(lateral, "lateral", low=0.0)
        clearance = as_float(clearance, "clearance", low=0.0)
        vessel_radius = as_float(overrides.get("vessel_radius", _DEFAULT_VESSEL_RADIUS), "vessel_radius", low=0.0)
        gen = as_generator(seed)

        u = torch.rand(2, generator=gen, dtype=DTYPE)
        length = d0 + (d1 - d0) * float(u[0])
        angle = b0 + (b1 - b0) * float(u[1])
        along = torch.tensor([math.cos(angle), math.sin(angle)], dtype=DTYPE)
        normal = torch.tensor([-math.sin(angle), math.cos(angle)], dtype=DTYPE)
        target = length * along
        start_p = torch.zeros(2, dtype=DTYPE)

        obstacles = []
        for j in range(n_obstacles):
            for _attempt in range(1000):
                w = torch.rand(4, generator=gen, dtype=DTYPE)
                center = (0.25 + 0.5 * float(w[0])) * length * along + lateral * (2 * float(w[1]) - 1) * normal
                obs = Ellipse(center, r0 + (r1 - r0) * w[2:], vessel_radius)
                if min(float(obs.distance(start_p)), float(obs.distance(target))) >= clearance:
                    obstacles.append(obs)
                    break
            else:
                raise ValueError(
                    f"could not place obstacle {j} with clearance {clearance} m from start and "
                    f"target; lower radii or clearance"
                )

        corners = torch.stack((start_p, target))
        lo, hi = corners.min(0).values - 5.0, corners.max(0).values + 5.0
        region = ((float(lo[0]), float(hi[0])), (float(lo[1]), float(hi[1])))
        fields: dict[str, Any] = dict(
            start=torch.tensor([0.0, 0.0, angle, 0.0, 0.0, 0.0], dtype=DTYPE),
            target=target,
            obstacles=obstacles,
            current=CurrentField.random(gen, region=region, n=2),
            wind=GaussMarkovWind(seed=seed),
            seed=seed,
            vessel_radius=vessel_radius,
        )
        fields.update(overrides)
        return cls(**fields)

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict[str, Any]:
        """Plain Python data (JSON-safe); :meth:`from_dict` rebuilds an equal Mission."""
        return {
            "format": _FORMAT,
            "start": self.start.tolist(),
            "target": self.target.tolist(),
            "target_radius": self.target_radius,
            "obstacles": [o.to_dict() for o in self.obstacles],
            "current": self.current.to_dict(),
            "wind": self.wind.to_dict(),
            "time_limit": self.time_limit,
            "dt": self.dt,
            "substeps": self.substeps,
            "time_penalty": self.time_penalty,
            "danger_distance": self.danger_distance,
            "obstacle_weights": self.obstacle_weights.tolist(),
            "vessel_radius": self.vessel_radius,
            "seed": self.seed,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Mission:
        """Inverse of :meth:`to_dict`; unknown or missing keys raise ValueError."""
        keys = {f.name for f in dataclasses.fields(cls)} | {"format"}
        check_keys(data, keys, "Mission")
        if data["format"] != _FORMAT:
            raise ValueError(f"Mission data format must be {_FORMAT!r}, got {data['format']!r}")
        kwargs = {k: v for k, v in data.items() if k != "format"}
        if not isinstance(kwargs["obstacles"], Sequence):
            raise ValueError("obstacles must be a list of obstacle dicts")
        kwargs["obstacles"] = [Ellipse.from_dict(o) for o in kwargs["obstacles"]]
        kwargs["current"] = CurrentField.from_dict(kwargs["current"])
        kwargs["wind"] = GaussMarkovWind.from_dict(kwargs["wind"])
        return cls(**kwargs)

    def to_json(self, indent: int | None = 2) -> str:
        """JSON text (exact: Python writes floats in shortest round-trip form)."""
        return json.dumps(self.to_dict(), indent=indent)

    @classmethod
    def from_json(cls, text: str) -> Mission:
        """Inverse of :meth:`to_json`."""
        return cls.from_dict(json.loads(text))
