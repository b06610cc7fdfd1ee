r"""Ocean current map: the gradient of a Gaussian RBF sum (paper Section "Simulation").

The paper draws a random current per mission as (equation after ":math:`N_c = 2`")

.. math::

    v_c(p) = \frac{\partial}{\partial p}\,\phi(p),\qquad
    \phi(p) = \sum_{l=1}^{N_c} q_l \exp\!\Big(-\frac{\|p - b_l\|^2}{2\rho_l^2}\Big),

with :math:`p = [x, y]` (north, east); :math:`V_c, \beta_c` are the magnitude and angle of
:math:`v_c`.  With :math:`d_l = p - b_l` and :math:`g_l = \exp(-\|d_l\|^2 / 2\rho_l^2)`:

.. math::

    v_c(p) = -\sum_l \frac{q_l g_l}{\rho_l^2} d_l, \qquad
    \frac{\partial v_c}{\partial p} = \sum_l \frac{q_l g_l}{\rho_l^2}
        \Big(\frac{d_l d_l^\top}{\rho_l^2} - I\Big)
    \quad(\text{the Hessian of } \phi, \text{ hence symmetric}).

The plant (``CyberShip2.dynamics``) needs the Jacobian for the time derivative of the current
seen from the moving ship; :class:`CurrentField` implements the vessel's ``VelocityField``
protocol ``velocity_and_jacobian``.  One RBF's speed :math:`|q| r g / \rho^2` (at distance r
from its centre) peaks at :math:`r = \rho` with :math:`|q| e^{-1/2} / \rho`; :meth:`random`
draws that peak speed, so the strength of a map does not depend on its length scales.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from torchship.environment._checks import (
    DTYPE,
    as_generator,
    as_int,
    as_pair,
    as_tensor,
    as_vector,
    check_keys,
)

__all__ = ["CurrentField"]

Region = tuple[tuple[float, float], tuple[float, float]]


class CurrentField:
    """v_c(p) = grad of sum_l q_l exp(-|p - b_l|^2 / (2 rho_l^2)); a value, earth frame, m/s.

    Args:
        strengths: q [N_c] in m^2/s (sign: > 0 flows towards b_l, < 0 away from it).
        centers: b [N_c, 2] in m (north, east).
        widths: rho [N_c] in m, > 0.
    """

    def __init__(self, strengths: Tensor | Sequence[float], centers: Tensor | Sequence[Sequence[float]],
                 widths: Tensor | Sequence[float]) -> None:
        q = as_vector(strengths, "strengths")
        n = q.shape[0]
        b = as_tensor(centers, "centers", None).detach().clone()
        if n == 0 and b.numel() == 0:
            b = b.reshape(0, 2)  # [] from JSON for the zero field
        if b.shape != (n, 2):
            raise ValueError(f"centers must have shape ({n}, 2) to match strengths, got {tuple(b.shape)}")
        rho = as_vector(widths, "widths", n)
        if not bool((rho > 0).all()):
            raise ValueError(f"widths must be > 0, got {rho.tolist()}")
        self._q, self._b, self._rho = q, b, rho

    @property
    def strengths(self) -> Tensor:
        """q [N_c] (a copy)."""
        return self._q.clone()

    @property
    def centers(self) -> Tensor:
        """b [N_c, 2] (a copy)."""
        return self._b.clone()

    @property
    def widths(self) -> Tensor:
        """rho [N_c] (a copy)."""
        return self._rho.clone()

    @property
    def n(self) -> int:
        """N_c, the number of RBFs."""
        return int(self._q.shape[0])

    def __repr__(self) -> str:
        return (f"CurrentField(strengths={self._q.tolist()}, centers={self._b.tolist()}, "
                f"widths={self._rho.tolist()})")

    def __eq__(self, other: object) -> bool:
        return isinstance(other, CurrentField) and self.to_dict() == other.to_dict()

    def __hash__(self) -> int:
        return hash(repr(self))

    # ------------------------------------------------------------------ the field
    def potential(self, position: Tensor) -> Tensor:
        """phi(p) [...]: the RBF sum whose gradient is the current (differentiable)."""
        d, w = self._offsets(position)
        return (self._q * w).sum(-1)

    def velocity(self, position: Tensor) -> Tensor:
        """v_c(p) [..., 2] in m/s for p [..., 2]."""
        d, w = self._offsets(position)
        coef = self._q * w / self._rho**2  # [..., N_c]
        return -(coef.unsqueeze(-1) * d).sum(-2)

    def velocity_and_jacobian(self, position: Tensor) -> tuple[Tensor, Tensor]:
        """(v_c [..., 2], dv_c/dp [..., 2, 2]) exactly: the gradient and Hessian of phi.

        This is the vessel's ``CurrentField`` protocol.  It runs under ``torch.func`` (the
        vessel differentiates the plant with it), so it has no data-dependent branches.
        """
        d, w = self._offsets(position)
        coef = self._q * w / self._rho**2  # [..., N_c]
        v = -(coef.unsqueeze(-1) * d).sum(-2)
        outer = d.unsqueeze(-1) * d.unsqueeze(-2) / (self._rho**2)[..., None, None]
        eye = torch.eye(2, dtype=DTYPE)
        jac = (coef[..., None, None] * (outer - eye)).sum(-3)
        return v, jac

    def rbf_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q [N_c], b [N_c, 2], rho [N_c]) as contiguous float64 arrays: the field's data for the
        vessel's compiled plant (``CyberShip2.plant_step_np``)."""
        return tuple(np.ascontiguousarray(t.detach().numpy(), dtype=float) for t in (self._q, self._b, self._rho))

    def speed_and_angle(self, position: Tensor) -> tuple[Tensor, Tensor]:
        """(V_c, beta_c) [...]: magnitude and earth-frame angle atan2(v_east, v_north)."""
        v = self.velocity(position)
        return torch.linalg.vector_norm(v, dim=-1), torch.atan2(v[..., 1], v[..., 0])

    def _offsets(self, position: Tensor) -> tuple[Tensor, Tensor]:
        """d_l = p - b_l [..., N_c, 2] and g_l [..., N_c]."""
        p = as_tensor(position, "position", 2)
        d = p.unsqueeze(-2) - self._b
        w = torch.exp(-(d * d).sum(-1) / (2.0 * self._rho**2))
        return d, w

    # ------------------------------------------------------------------ construction
    @classmethod
    def zero(cls) -> CurrentField:
        """No current (N_c = 0): v_c = 0 and a zero Jacobian everywhere."""
        return cls(torch.zeros(0, dtype=DTYPE), torch.zeros(0, 2, dtype=DTYPE), torch.zeros(0, dtype=DTYPE))

    @classmethod
    def random(
        cls,
        generator_or_seed: torch.Generator | int,
        region: Region = ((0.0, 40.0), (-10.0, 20.0)),
        n: int = 2,
        speed: tuple[float, float] = (0.1, 0.25),
        width: tuple[float, float] = (6.0, 15.0),
    ) -> CurrentField:
        """A random map (the paper's "random current map for each mission").

        Draws, in this order from one generator (the order fixes the bits for a seed): centres
        uniform in ``region`` = ((x_min, x_max), (y_min, y_max)) [n, 2], widths uniform in
        ``width`` [n], signs +-1 [n], peak speeds uniform in ``speed`` m/s [n]; then
        q = sign * peak_speed * rho * e^{1/2} so each RBF's peak speed is the drawn one.  The
        default speeds are 8-20 % of the ship's ~1.3 m/s top speed: noticeable, never
        overpowering (two RBFs can add up where they overlap).

        Args:
            generator_or_seed: a torch.Generator (advanced in place) or a seed >= 0.
            region: ((x_min, x_max), (y_min, y_max)) of the centres (m).
            n: N_c, the number of RBFs.
            speed: (low, high) of the peak speeds (m/s).
            width: (low, high) of the widths rho (m).
        """
        gen = as_generator(generator_or_seed)
        n = as_int(n, "n", low=0)
        if (not isinstance(region, Sequence) or len(region) != 2):
            raise ValueError(f"region must be ((x_min, x_max), (y_min, y_max)), got {region!r}")
        (x0, x1), (y0, y1) = as_pair(region[0], "region[0]"), as_pair(region[1], "region[1]")
        s0, s1 = as_pair(speed, "speed", low=0.0)
        w0, w1 = as_pair(width, "width", low=0.0, strict=True)
        u = torch.rand(n, 2, generator=gen, dtype=DTYPE)
        centers = torch.stack((x0 + (x1 - x0) * u[:, 0], y0 + (y1 - y0) * u[:, 1]), dim=-1)
        widths = w0 + (w1 - w0) * torch.rand(n, generator=gen, dtype=DTYPE)
        signs = torch.where(torch.rand(n, generator=gen, dtype=DTYPE) < 0.5, -1.0, 1.0).to(DTYPE)
        peak = s0 + (s1 - s0) * torch.rand(n, generator=gen, dtype=DTYPE)
        strengths = signs * peak * widths * math.exp(0.5)
        return cls(strengths, centers, widths)

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict[str, Any]:
        """Plain floats (JSON-safe, exact round trip)."""
        return {"strengths": self._q.tolist(), "centers": self._b.tolist(), "widths": self._rho.tolist()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> CurrentField:
        """Inverse of :meth:`to_dict`; unknown or missing keys raise ValueError."""
        check_keys(data, {"strengths", "centers", "widths"}, "CurrentField")
        return cls(data["strengths"], data["centers"], data["widths"])
