"""Cybership II model parameters (paper Section "Vessel Model", eq. con-dyn and eq. tau).

Sources
-------
Mass, inertia and hydrodynamic coefficients are those of

    R. Skjetne, O. N. Smogeli, T. I. Fossen, "A nonlinear ship manoeuvering model:
    identification and adaptive control with experiments for a model ship",
    Modeling, Identification and Control 25(1), 2004, Tables 1, 2 and 4,

which is the reference ([Cybership]) the paper takes its model from.  Length 1.255 m and
beam 0.29 m are from the same article.  The three-thruster allocation (one bow tunnel
thruster f1, two main propellers f2, f3) with lever arms l_x = 0.5 m and l_y = 0.1 m and the
bounds a_min = [-2, 0, 0] N, a_max = [2, 8, 8] N are the paper's (eq. tau, eq. aleq0).

Sign convention: every damping coefficient below enters D(nu_r) = -[[d11, 0, 0], [0, d22, d23],
[0, d32, d33]] (paper eq. first:main), so the negative X_u, Y_v, ... make D dissipative.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

__all__ = ["CyberShip2Params"]


@dataclass(frozen=True)
class CyberShip2Params:
    """Physical parameters of Cybership II (SI units). Frozen: a model is a value."""

    # rigid body (Skjetne et al. 2004, Table 1)
    m: float = 23.8
    I_z: float = 1.76
    x_g: float = 0.046
    # added mass (Table 2)
    X_udot: float = -2.0
    Y_vdot: float = -10.0
    Y_rdot: float = 0.0
    N_vdot: float = 0.0
    N_rdot: float = -1.0
    # surge damping (Table 4)
    X_u: float = -0.72253
    X_uu: float = -1.32742  # X_{|u|u}
    X_uuu: float = -5.86643
    # sway damping
    Y_v: float = -0.88965
    Y_vv: float = -36.47287  # Y_{|v|v}
    Y_rv: float = -0.805  # Y_{|r|v}
    Y_r: float = -7.250
    Y_vr: float = -0.845  # Y_{|v|r}
    Y_rr: float = -3.450  # Y_{|r|r}
    # yaw damping
    N_v: float = 0.03130
    N_vv: float = 3.95645  # N_{|v|v}
    N_rv: float = 0.130  # N_{|r|v}
    N_r: float = -1.900
    N_vr: float = 0.080  # N_{|v|r}
    N_rr: float = -0.750  # N_{|r|r}
    # geometry and actuators (paper eq. tau, eq. aleq0)
    length: float = 1.255
    beam: float = 0.29
    l_x: float = 0.5
    l_y: float = 0.1
    a_min: tuple[float, float, float] = (-2.0, 0.0, 0.0)
    a_max: tuple[float, float, float] = (2.0, 8.0, 8.0)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            values = value if isinstance(value, tuple) else (value,)
            if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in values):
                raise ValueError(f"CyberShip2Params.{f.name} must be finite, got {value!r}")
        for name in ("m", "I_z", "length", "beam", "l_x", "l_y"):
            if getattr(self, name) <= 0:
                raise ValueError(f"CyberShip2Params.{name} must be > 0, got {getattr(self, name)}")
        if len(self.a_min) != 3 or len(self.a_max) != 3:
            raise ValueError("CyberShip2Params.a_min and a_max must have 3 entries (f1, f2, f3)")
        if any(lo > hi for lo, hi in zip(self.a_min, self.a_max)):
            raise ValueError(
                f"CyberShip2Params.a_min must be <= a_max elementwise, got {self.a_min} > {self.a_max}"
            )

    def replace(self, **changes: float) -> CyberShip2Params:
        """A copy with some fields changed (e.g. a mismatched model for a scenario)."""
        return dataclasses.replace(self, **changes)
