r"""Elliptic obstacles (paper Section "Obstacle Avoidance", eq. obs).

The ship (a circle of radius :math:`r_o`) at :math:`p = [x, y]` (north, east) avoids the
ellipse with centre :math:`o = [o_x, o_y]` and radii :math:`r = [r_x, r_y]` when (eq. obs)

.. math::

    \Big(\frac{x - o_x}{r_x + r_o}\Big)^2 + \Big(\frac{y - o_y}{r_y + r_o}\Big)^2 \ge 1
    \iff h(p) := 1 - \Big(\frac{x - o_x}{r_x + r_o}\Big)^2 - \Big(\frac{y - o_y}{r_y + r_o}\Big)^2
    \le 0,

so :math:`h \le 0` is safe.  The gradient is :math:`\partial h/\partial p = -2 (p - o) /
(r + r_o)^2` (elementwise).  :math:`h` is concave, so its linearisation at any
:math:`\bar p` over-estimates it, :math:`h(p) \le h(\bar p) + \nabla h(\bar p)^\top (p - \bar p)`:
the linearised constraint ``<= 0`` is an *inner* convex approximation of the safe set — a point
feasible for it is feasible for eq. obs.  This is what the SQP in ``torchship.mpc`` relies on.

:meth:`Ellipse.distance` is the true signed Euclidean clearance between the ship's circle and the
physical ellipse (radii :math:`r`): the distance from :math:`p` to the ellipse boundary (negative
inside) minus :math:`r_o`.  It solves the point-to-ellipse problem (closest point
:math:`x = (t I + \mathrm{diag}(e^2))^{-1}\mathrm{diag}(e^2)\, y` with the Lagrange multiplier
:math:`t` the root of a convex decreasing secular function) by safeguarded Newton.

Note: the paper's inflation :math:`r + r_o` gives an ellipse *inside* the ship-circle Minkowski
sum of the obstacle (support function :math:`\sqrt{\sum (r_i + r_o)^2 n_i^2} \le \sqrt{\sum r_i^2
n_i^2} + r_o`), equal on the axes.  Off the axes :math:`h \le 0` can therefore hold with a
slightly negative clearance; :meth:`distance` is the check that does not have that gap.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from numba import njit
from torch import Tensor

from torchship.environment._checks import DTYPE, as_float, as_tensor, as_vector, check_keys

__all__ = ["Ellipse", "obstacles_h", "obstacles_distance"]

# Newton on the secular function: the root is bracketed, so these bounds only guard against
# pathological input; ~5-8 iterations reach machine precision for ordinary points.
_NEWTON_MAX_ITERS = 100
_EPS = float(torch.finfo(DTYPE).eps)
_TINY = float(torch.finfo(DTYPE).tiny)


@dataclass(frozen=True, eq=False)
class Ellipse:
    """An axis-aligned elliptic obstacle (eq. obs). A value: treat its tensors as read-only.

    Args:
        center: [o_x, o_y] (north, east) in m.
        radii: [r_x, r_y] in m, > 0 (r_x along north, r_y along east).
        vessel_radius: r_o in m, >= 0; the constraint uses the inflated radii r + r_o.
    """

    center: Tensor
    radii: Tensor
    vessel_radius: float = 0.0

    def __post_init__(self) -> None:
        center = as_vector(self.center, "center", 2)
        radii = as_vector(self.radii, "radii", 2)
        if not bool((radii > 0).all()):
            raise ValueError(f"radii must be > 0, got {radii.tolist()}")
        vessel_radius = as_float(self.vessel_radius, "vessel_radius", low=0.0)
        # frozen dataclass: the validated, converted values replace the raw input once
        object.__setattr__(self, "center", center)
        object.__setattr__(self, "radii", radii)
        object.__setattr__(self, "vessel_radius", vessel_radius)

    # value semantics (tensors have no scalar ==, so the dataclass default cannot be used)
    def _key(self) -> tuple[float, ...]:
        return (*self.center.tolist(), *self.radii.tolist(), self.vessel_radius)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Ellipse) and self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    def __repr__(self) -> str:
        c, r = self.center.tolist(), self.radii.tolist()
        return f"Ellipse(center={c}, radii={r}, vessel_radius={self.vessel_radius})"

    @property
    def inflated_radii(self) -> Tensor:
        """r + r_o: the radii the constraint h uses (eq. obs)."""
        return self.radii + self.vessel_radius

    def with_vessel_radius(self, vessel_radius: float) -> Ellipse:
        """The same obstacle for a ship of another radius."""
        return Ellipse(self.center, self.radii, vessel_radius)

    # ------------------------------------------------------------------ eq. obs
    def h(self, position: Tensor) -> Tensor:
        """The obstacle function h [...] at positions p [..., 2] (eq. obs): > 0 inside the inflated ellipse, <= 0 safe.

        Plain torch ops, so autograd (and torch.func) differentiate it.
        """
        p = as_tensor(position, "position", 2)
        z = (p - self.center) / self.inflated_radii
        return 1.0 - (z * z).sum(-1)

    # ------------------------------------------------------------------ Euclidean clearance
    def closest_point(self, position: Tensor) -> Tensor:
        """The point of the physical ellipse boundary (radii r) nearest to p; [..., 2]."""
        p = as_tensor(position, "position", 2).detach()
        return _closest_point(p - self.center, self.radii) + self.center

    def distance(self, position: Tensor) -> Tensor:
        """Signed clearance [...] between the ship's circle and the ellipse, in m.

        = (distance from p to the boundary of the ellipse with radii r, negative inside) - r_o.
        Exact to ~1e-12 m for ordinary geometry (safeguarded Newton, see module docstring).
        Not differentiable (it is a measurement for reporting and tests, computed detached).
        """
        p = as_tensor(position, "position", 2).detach()
        d = p - self.center
        x = _closest_point(d, self.radii)
        gap = torch.linalg.vector_norm(d - x, dim=-1)
        z = d / self.radii
        inside = (z * z).sum(-1) < 1.0
        return torch.where(inside, -gap, gap) - self.vessel_radius

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict[str, Any]:
        """Plain floats (JSON-safe; Python float repr round-trips exactly)."""
        return {
            "center": self.center.tolist(),
            "radii": self.radii.tolist(),
            "vessel_radius": self.vessel_radius,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Ellipse:
        """Inverse of :meth:`to_dict`; unknown or missing keys raise ValueError."""
        check_keys(data, {"center", "radii", "vessel_radius"}, "Ellipse")
        return cls(data["center"], data["radii"], data["vessel_radius"])


# ---------------------------------------------------------------------- point-to-ellipse
def _closest_point(d: Tensor, radii: Tensor) -> Tensor:
    """Closest boundary point [..., 2] of the centred ellipse with radii [2] to points d [..., 2]
    (detached; a compiled loop over the points: the ~300 tensor operations of a vectorised
    Newton cost ~5 ms per position, the clearance of every simulated step)."""
    rows = np.ascontiguousarray(d.detach().reshape(-1, 2).numpy(), dtype=float)
    x = _closest_point_rows(rows, float(radii[0]), float(radii[1]))
    return torch.from_numpy(x).reshape(d.shape)


@njit(cache=True)
def _closest_point_rows(d, r0, r1):
    """:func:`_closest_point` of each row of d [n, 2]: reduced to the first quadrant with the
    larger radius first (the problem is symmetric in both axes), solved there, mapped back (the
    closest point lies in the query point's quadrant)."""
    swap = r1 > r0
    i0, i1 = (1, 0) if swap else (0, 1)
    e0, e1 = (r1, r0) if swap else (r0, r1)
    out = np.empty_like(d)
    for k in range(d.shape[0]):
        x0, x1 = _closest_point_quadrant(abs(d[k, i0]), abs(d[k, i1]), e0, e1)
        out[k, i0] = np.copysign(x0, d[k, i0])
        out[k, i1] = np.copysign(x1, d[k, i1])
    return out


@njit(cache=True)
def _closest_point_quadrant(y0, y1, e0, e1):
    """First quadrant, e0 >= e1 > 0, y >= 0 (D. Eberly, "Distance from a point to an ellipse").

    Generic case (y0, y1 > 0): with z = y / e and r0 = (e0 / e1)^2, the closest point is
    x0 = r0 y0 / (s + r0), x1 = y1 / (s + 1) where s is the root of the convex, decreasing
    G(s) = (r0 z0 / (s + r0))^2 + (z1 / (s + 1))^2 - 1 on s > -1, bracketed by
    [z1 - 1, 0] inside and [0, |(r0 z0, z1)| - 1] outside.
    Degenerate cases: y0 = 0 -> (0, e1); y1 = 0 -> on the major axis, or the "evolute" point
    x0 = e0^2 y0 / (e0^2 - e1^2) when y0 is close enough to the centre.
    """
    if y0 > 0.0 and y1 > 0.0:
        z0, z1 = y0 / e0, y1 / e1
        r0 = (e0 / e1) ** 2
        g = z0 * z0 + z1 * z1 - 1.0
        s = 0.0  # g == 0: on the boundary already
        if g > 0.0:
            s = _secular_root(r0 * z0, z1, r0, 0.0, np.hypot(r0 * z0, z1) - 1.0)
        elif g < 0.0:
            s = _secular_root(r0 * z0, z1, r0, z1 - 1.0, 0.0)
        return r0 * y0 / (s + r0), y1 / (s + 1.0)
    if y0 == 0.0 and y1 > 0.0:
        return 0.0, e1
    # y1 = 0: the secular function degenerates; the closed form
    denom = e0 * e0 - e1 * e1
    xde0 = e0 * y0 / denom if e0 * y0 < denom else 1.0
    return e0 * xde0, e1 * np.sqrt(max(1.0 - xde0 * xde0, 0.0))


@njit(cache=True)
def _secular_root(a, b, r0, lo, hi):
    """Root of G(s) = (a / (s + r0))^2 + (b / (s + 1))^2 - 1 in [lo, hi] (a, b > 0).

    G is convex and decreasing there, so Newton from the left is monotone; the bracket is kept
    up to date and any Newton iterate leaving it is replaced by bisection (safeguard).  It
    stops once the step or the bracket is at rounding level.
    """
    tiny = _TINY
    s = lo
    for _ in range(_NEWTON_MAX_ITERS):
        qa = a / (s + r0)
        qb = b / max(s + 1.0, tiny)
        G = qa * qa + qb * qb - 1.0
        if G == 0.0:
            return s
        dG = -2.0 * (qa * qa / (s + r0) + qb * qb / max(s + 1.0, tiny))
        if G > 0.0:
            lo = s
        else:
            hi = s
        newton = s - G / (dG if dG < 0.0 else -1.0)
        s_new = newton if lo < newton < hi else 0.5 * (lo + hi)
        scale = max(abs(s), 1.0)
        small = abs(s_new - s) <= 4.0 * _EPS * scale or hi - lo <= 4.0 * _EPS * scale
        s = s_new
        if small:
            return s
    return s


# ---------------------------------------------------------------------- several obstacles
def obstacles_h(obstacles: Sequence[Ellipse], position: Tensor) -> Tensor:
    """h_j(p) stacked over obstacles: [..., N_o] (N_o may be 0)."""
    p = as_tensor(position, "position", 2)
    if not obstacles:
        return p.new_zeros(p.shape[:-1] + (0,))
    return torch.stack([o.h(p) for o in obstacles], dim=-1)


def obstacles_distance(obstacles: Sequence[Ellipse], position: Tensor) -> Tensor:
    """Clearance to each obstacle: [..., N_o] (see :meth:`Ellipse.distance`)."""
    p = as_tensor(position, "position", 2)
    if not obstacles:
        return p.new_zeros(p.shape[:-1] + (0,))
    return torch.stack([o.distance(p) for o in obstacles], dim=-1)
