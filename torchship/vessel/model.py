r"""Cybership II 3-DOF dynamics (paper eq. con-dyn), thrust allocation (eq. tau), RK4.

State s = [x (north), y (east), psi, u (surge), v (sway), r (yaw rate)], thrust
a = [f1 (tunnel), f2, f3 (mains)], SI units, batched over leading dimensions, float64.

.. math::

    \dot\eta = J(\psi)\nu, \qquad
    M_{RB}\dot\nu + M_A\dot\nu_r + C_{RB}(\nu)\nu + C_A(\nu_r)\nu_r + D(\nu_r)\nu_r
        = \tau + \tau_w,

with :math:`\nu_r = \nu - \nu_c`, :math:`\nu_c = J(\psi)^\top v_c(p)` and
:math:`\tau = T a`, :math:`T = [[0, 1, 1], [1, 0, 0], [l_x, -l_y, l_y]]` (eq. tau).  Since
:math:`\dot\nu_r = \dot\nu - \dot\nu_c`, the acceleration solved for is

.. math::

    (M_{RB} + M_A)\dot\nu = \tau + \tau_w - C_{RB}(\nu)\nu - C_A(\nu_r)\nu_r - D(\nu_r)\nu_r
        + M_A\dot\nu_c,\qquad
    \dot\nu_c = \tfrac{dJ^\top}{d\psi} r\, v_c + J^\top \tfrac{\partial v_c}{\partial p}\dot p .

The time derivative of the current in the body frame matters: the heading turns a uniform
current, and a spatially varying current changes along the path.

Two numeric paths, one definition each: the torch model (:meth:`CyberShip2.dynamics`,
:meth:`CyberShip2.step`, with autograd; :meth:`CyberShip2.step_jacobian` is its ``torch.func``
Jacobian) and the compiled row kernels of :mod:`torchship.vessel._kernels`, which the SQP
calls (:meth:`CyberShip2.step_np`, :meth:`CyberShip2.step_derivatives_np`: the RK4 step, its
Jacobian chained analytically through the stages and the multiplier-weighted Hessian, without
a current, which only the plant sees; :meth:`CyberShip2.plant_step_np`).  The tests hold the
kernels equal to ``torch.func`` derivatives of the torch model.
"""

from __future__ import annotations

import numbers
from typing import Protocol, Union, runtime_checkable

import numpy as np
import torch
from torch import Tensor

from torchship.vessel import _kernels
from torchship.vessel.parameters import CyberShip2Params

__all__ = ["CyberShip2", "VelocityField", "Current"]

DTYPE = torch.float64
_NO_CURRENT = (np.zeros(0), np.zeros((0, 2)), np.ones(0))  # an RBF field of no terms


@runtime_checkable
class VelocityField(Protocol):
    """An earth-frame current velocity field v_c(p) with its exact spatial Jacobian.

    :class:`torchship.environment.CurrentField` (the RBF map of a mission) is one.
    """

    def velocity_and_jacobian(self, position: Tensor) -> tuple[Tensor, Tensor]:
        """position [..., 2] -> (v_c [..., 2], dv_c/dp [..., 2, 2])."""
        ...


Current = Union[None, Tensor, VelocityField]


def hydrodynamic_forces(p: CyberShip2Params, u, v, r, ur, vr, aur, avr, ar):
    """C_RB(nu) nu + C_A(nu_r) nu_r + D(nu_r) nu_r componentwise (eq. con-dyn), with the damping
    coefficients; aur, avr, ar are |u_r|, |v_r|, |r| (or their smoothing).

    Plain arithmetic only, so torch tensors, numpy arrays and CasADi symbols all go through
    the same lines (the IPOPT peer in scripts/ uses it too).
    Returns ((n1, n2, n3), (d11, d22, d23, d32, d33)).
    """
    m = p.m
    c13 = p.Y_vdot * vr + 0.5 * (p.N_vdot + p.Y_rdot) * r
    c23 = -p.X_udot * ur
    d11 = p.X_u + p.X_uu * aur + p.X_uuu * ur * ur
    d22 = p.Y_v + p.Y_vv * avr + p.Y_rv * ar
    d23 = p.Y_r + p.Y_vr * avr + p.Y_rr * ar
    d32 = p.N_v + p.N_vv * avr + p.N_rv * ar
    d33 = p.N_r + p.N_vr * avr + p.N_rr * ar
    n1 = -m * (p.x_g * r + v) * r + c13 * r - d11 * ur
    n2 = m * u * r + c23 * r - (d22 * vr + d23 * r)
    n3 = m * (p.x_g * r + v) * u - m * u * v - c13 * ur - c23 * vr - (d32 * vr + d33 * r)
    return (n1, n2, n3), (d11, d22, d23, d32, d33)


def _is_transformed(t: Tensor) -> bool:
    # Under vmap/grad (torch.func) a data-dependent check like isnan(t).any() cannot run;
    # the checks are for user input, which arrives as plain tensors.
    return torch._C._functorch.is_functorch_wrapped_tensor(t)


def _as_tensor(value: object, name: str, last: int) -> Tensor:
    t = value if isinstance(value, Tensor) else torch.as_tensor(value, dtype=DTYPE)
    if t.dtype != DTYPE:  # float32 input would silently lose the solver's precision
        t = t.to(DTYPE)
    if t.ndim == 0 or t.shape[-1] != last:
        raise ValueError(f"{name} must have shape [..., {last}], got {tuple(t.shape)}")
    if not _is_transformed(t) and not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} contains NaN or inf")
    return t


class CyberShip2:
    """The Cybership II model ship: dynamics, allocation and RK4 (paper Section "Vessel Model").

    Args:
        params: physical parameters; defaults to Skjetne et al. (2004), see
            :class:`~torchship.vessel.parameters.CyberShip2Params`.
        abs_smoothing: eps >= 0.  The damping's |z| terms make the model C^1 but not C^2
            (|r| v has a kink at r = 0, where a straight course lives), which stalls SQP.
            With eps > 0 every |z| is replaced by sqrt(z^2 + eps^2) - eps (error <= eps,
            exact at 0): the MPC's prediction model uses eps = 0.01; the plant keeps eps = 0.
    """

    state_dim = 6
    input_dim = 3

    def __init__(self, params: CyberShip2Params | None = None, abs_smoothing: float = 0.0) -> None:
        if not (isinstance(abs_smoothing, (int, float)) and 0.0 <= abs_smoothing < 1.0):
            raise ValueError(f"abs_smoothing must be in [0, 1) (m/s, rad/s), got {abs_smoothing!r}")
        self.params = params if params is not None else CyberShip2Params()
        self.abs_smoothing = float(abs_smoothing)
        p = self.params
        self.mass_matrix = torch.tensor(
            [
                [p.m - p.X_udot, 0.0, 0.0],
                [0.0, p.m - p.Y_vdot, p.m * p.x_g - p.Y_rdot],
                [0.0, p.m * p.x_g - p.N_vdot, p.I_z - p.N_rdot],
            ],
            dtype=DTYPE,
        )
        self.added_mass = torch.tensor(
            [[-p.X_udot, 0.0, 0.0], [0.0, -p.Y_vdot, -p.Y_rdot], [0.0, -p.N_vdot, -p.N_rdot]],
            dtype=DTYPE,
        )
        self.mass_inv = torch.linalg.inv(self.mass_matrix)
        self.allocation = torch.tensor(
            [[0.0, 1.0, 1.0], [1.0, 0.0, 0.0], [p.l_x, -p.l_y, p.l_y]], dtype=DTYPE
        )
        self.a_min = torch.tensor(p.a_min, dtype=DTYPE)
        self.a_max = torch.tensor(p.a_max, dtype=DTYPE)
        # M^-1 T: the input matrix of the accelerations, constant for this model
        self._accel_per_thrust = self.mass_inv @ self.allocation
        self._np_allocation_T = self.allocation.numpy().T
        # the constants of the compiled row kernels of step_np / step_derivatives_np
        self._kernel_constants = _kernels.pack_constants(
            p, self.abs_smoothing, self.mass_inv.numpy(), self._accel_per_thrust.numpy(), self.added_mass.numpy()
        )

    def __repr__(self) -> str:
        return f"CyberShip2({self.params!r}, abs_smoothing={self.abs_smoothing})"

    def _abs(self, z: Tensor) -> Tensor:
        """|z|, or its smoothing sqrt(z^2 + eps^2) - eps."""
        eps = self.abs_smoothing
        if eps == 0.0:
            return torch.abs(z)
        return torch.sqrt(z * z + eps * eps) - eps

    # ------------------------------------------------------------------ allocation (eq. tau)
    @staticmethod
    def health(failed: int | None) -> Tensor:
        """Thrust multiplier [3]: ones, with a zero at the failed thruster (1, 2 or 3)."""
        if failed is not None and (
            isinstance(failed, bool) or not isinstance(failed, numbers.Integral) or failed not in (1, 2, 3)
        ):
            raise ValueError(f"failed must be None or a thruster number 1, 2 or 3, got {failed!r}")
        mask = torch.ones(3, dtype=DTYPE)
        if failed is not None:
            mask[failed - 1] = 0.0
        return mask

    def allocate(self, thrust: Tensor, failed: int | None = None) -> Tensor:
        """tau = [X, Y, N] = T (a * health) (eq. tau); thrust [..., 3] -> tau [..., 3]."""
        thrust = _as_tensor(thrust, "thrust", 3)
        return (thrust * self.health(failed)) @ self.allocation.T

    # ------------------------------------------------------------------ dynamics (eq. con-dyn)
    def dynamics(
        self,
        state: Tensor,
        thrust: Tensor,
        current: Current = None,
        tau_wind: Tensor | None = None,
        failed: int | None = None,
    ) -> Tensor:
        """Continuous-time state derivative s_dot [..., 6] (eq. con-dyn).

        Args:
            state: [..., 6] = [x, y, psi, u, v, r].
            thrust: [..., 3] = [f1, f2, f3] in N; not clipped (bounds are the caller's).
            current: None, an earth-frame current velocity [..., 2] (uniform around the ship),
                or a :class:`VelocityField` evaluated at the ship's position.
            tau_wind: wind force and moment [..., 3] = [X, Y, N], or None.
            failed: None or the thruster number (1, 2, 3) that gives no force.
        """
        state, tau, current = self._prepare(state, thrust, current, tau_wind, failed)
        return self._dynamics(state, tau, current)

    def _prepare(self, state, thrust, current, tau_wind, failed) -> tuple[Tensor, Tensor, Current]:
        """Validated, broadcast (state, tau incl. wind, current) of a public call."""
        state, thrust = _broadcast(_as_tensor(state, "state", 6), _as_tensor(thrust, "thrust", 3))
        tau = self.allocate(thrust, failed)
        if tau_wind is not None:
            tau = tau + _as_tensor(tau_wind, "tau_wind", 3)
        if current is not None and not isinstance(current, VelocityField):
            current = _as_tensor(current, "current", 2)
            tau = tau.expand(*torch.broadcast_shapes(tau.shape[:-1], current.shape[:-1]), 3)
        state = state.expand(*tau.shape[:-1], 6)
        return state, tau, current

    def _dynamics(self, state: Tensor, tau: Tensor, current: Current) -> Tensor:
        psi, nu = state[..., 2], state[..., 3:]
        c, s = torch.cos(psi), torch.sin(psi)
        u, v, r = nu.unbind(-1)
        eta_dot = torch.stack((c * u - s * v, s * u + c * v, r), dim=-1)
        if current is None:
            nu_r, nu_c_dot = nu, None
        else:
            if isinstance(current, VelocityField):
                vc, dvc_dp = current.velocity_and_jacobian(state[..., :2])
            else:
                vc, dvc_dp = current, None
            vcx, vcy = vc[..., 0], vc[..., 1]
            zero = torch.zeros_like(u + vcx)
            nu_c = torch.stack((c * vcx + s * vcy, -s * vcx + c * vcy, zero), dim=-1)
            nu_r = nu - nu_c
            # d/dt J^T v_c = dJ^T/dpsi r v_c + J^T (dv_c/dp) p_dot
            dnu1 = (-s * vcx + c * vcy) * r
            dnu2 = (-c * vcx - s * vcy) * r
            if dvc_dp is not None:
                vc_dot = (dvc_dp @ eta_dot[..., :2].unsqueeze(-1)).squeeze(-1)
                dnu1 = dnu1 + c * vc_dot[..., 0] + s * vc_dot[..., 1]
                dnu2 = dnu2 - s * vc_dot[..., 0] + c * vc_dot[..., 1]
            nu_c_dot = torch.stack((dnu1, dnu2, zero), dim=-1)
        rhs = tau - self._coriolis_damping(nu, nu_r)
        if nu_c_dot is not None:
            rhs = rhs + nu_c_dot @ self.added_mass.T
        nu_dot = rhs @ self.mass_inv.T
        return torch.cat((eta_dot, nu_dot), dim=-1)

    def _coriolis_damping(self, nu: Tensor, nu_r: Tensor) -> Tensor:
        """C_RB(nu) nu + C_A(nu_r) nu_r + D(nu_r) nu_r  [..., 3]."""
        u, v, r = nu.unbind(-1)
        ur, vr = nu_r[..., 0], nu_r[..., 1]
        aur, avr, ar = self._abs(ur), self._abs(vr), self._abs(r)
        (n1, n2, n3), _ = hydrodynamic_forces(self.params, u, v, r, ur, vr, aur, avr, ar)
        return torch.stack((n1, n2, n3), dim=-1)

    # ------------------------------------------------------------------ integration
    def step(
        self,
        state: Tensor,
        thrust: Tensor,
        dt: float,
        current: Current = None,
        tau_wind: Tensor | None = None,
        failed: int | None = None,
        substeps: int = 1,
    ) -> Tensor:
        """One explicit RK4 step of length dt (split in ``substeps``), thrust, wind and a
        uniform current held over the step; a current field is evaluated at every stage."""
        dt, substeps = _check_dt(dt, substeps)
        state, tau, current = self._prepare(state, thrust, current, tau_wind, failed)
        h = dt / substeps
        for _ in range(substeps):
            k1 = self._dynamics(state, tau, current)
            k2 = self._dynamics(state + 0.5 * h * k1, tau, current)
            k3 = self._dynamics(state + 0.5 * h * k2, tau, current)
            k4 = self._dynamics(state + h * k3, tau, current)
            state = state + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return state

    def step_jacobian(
        self,
        state: Tensor,
        thrust: Tensor,
        dt: float,
        current: Current = None,
        tau_wind: Tensor | None = None,
        failed: int | None = None,
        substeps: int = 1,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """(s_next, ds_next/ds [..., 6, 6], ds_next/da [..., 6, 3]) of :meth:`step`, exact.

        ``torch.func.jacrev`` under ``vmap`` differentiates :meth:`step`: the reference the
        compiled :meth:`step_derivatives_np` is tested against, and the Jacobian with a current.
        """
        _check_dt(dt, substeps)
        s_b, _, _ = self._prepare(state, thrust, current, tau_wind, failed)  # validates all
        state = _as_tensor(state, "state", 6)
        thrust = _as_tensor(thrust, "thrust", 3)
        batch = s_b.shape[:-1]
        s = state.expand(*batch, 6).reshape(-1, 6)
        a = thrust.expand(*batch, 3).reshape(-1, 3)
        extra = {}
        if isinstance(current, Tensor):
            extra["current"] = current.expand(*batch, 2).reshape(-1, 2)
        if tau_wind is not None:
            extra["tau_wind"] = torch.as_tensor(tau_wind, dtype=DTYPE).expand(*batch, 3).reshape(-1, 3)
        field = current if isinstance(current, VelocityField) else None

        def one(s1, a1, kw):
            cur = kw.get("current", field)
            return self.step(s1, a1, dt, cur, kw.get("tau_wind"), failed, substeps)

        nxt = torch.func.vmap(one)(s, a, extra)
        A, B = torch.func.vmap(torch.func.jacrev(one, argnums=(0, 1)))(s, a, extra)
        return nxt.reshape(*batch, 6), A.reshape(*batch, 6, 6), B.reshape(*batch, 6, 3)

    def step_derivatives_np(
        self, state: np.ndarray, thrust: np.ndarray, dt: float, weights: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """(s_next, A, B, H) of one RK4 step without current or wind, on numpy float64 arrays.

        state [..., 6], thrust [..., 3] (and weights w [..., 6]) give s_next [..., 6], A = ds_next/ds
        [..., 6, 6], B = ds_next/da [..., 6, 3] and, with weights, H = sum_r w_r d2 step_r /
        d(s, a)^2 [..., 9, 9] (the SQP's Lagrangian curvature; None without).  No validation,
        no autograd: the SQP's inner loop, a compiled kernel over the rows
        (:mod:`torchship.vessel._kernels`); the derivative of |z| at z = 0 is taken as 0, as
        autograd does, and the second derivatives there (Dirac terms) are dropped.
        """
        batch = np.broadcast_shapes(np.shape(state)[:-1], np.shape(thrust)[:-1])
        s2, tau2 = self._rows(state, thrust)
        want = weights is not None
        w2 = _NO_WEIGHTS
        if want:
            w2 = np.ascontiguousarray(np.broadcast_to(np.asarray(weights, dtype=float), (*batch, 6)).reshape(-1, 6))
        nxt, A, B, H = _kernels.rk4_derivative_rows(s2, tau2, float(dt), self._kernel_constants, w2, want)
        return (nxt.reshape(*batch, 6), A.reshape(*batch, 6, 6), B.reshape(*batch, 6, 3),
                H.reshape(*batch, 9, 9) if want else None)

    def step_np(self, state: np.ndarray, thrust: np.ndarray, dt: float) -> np.ndarray:
        """One RK4 step of the no-current, no-wind model on numpy arrays [..., 6], [..., 3].

        Unvalidated; a compiled kernel over the rows, equal to :meth:`step` to rounding (tested).
        """
        s2, tau2 = self._rows(state, thrust)
        batch = np.broadcast_shapes(np.shape(state)[:-1], np.shape(thrust)[:-1])
        return _kernels.rk4_step_rows(s2, tau2, float(dt), self._kernel_constants).reshape(*batch, 6)

    def plant_step_np(self, state: np.ndarray, thrust: np.ndarray, dt: float, *,
                      current_rbf: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                      tau_wind: np.ndarray | None = None, substeps: int = 1) -> np.ndarray:
        """:meth:`step` of one state [6] on numpy arrays, compiled (unvalidated): the plant's
        integrator, 40 evaluations of the dynamics per 0.5 s step at the default 10 substeps.

        ``current_rbf`` = (q [N], b [N, 2], rho [N]) is the current field
        v_c = grad sum_l q_l exp(-|p - b_l|^2 / 2 rho_l^2), evaluated at every RK4 stage (the
        environment's ``CurrentField.rbf_arrays()``); None: no current.  Equal to :meth:`step`
        with that field to rounding (tested)."""
        tau = np.asarray(thrust, dtype=float) @ self._np_allocation_T
        if tau_wind is not None:
            tau = tau + np.asarray(tau_wind, dtype=float)
        q, b, rho = _NO_CURRENT if current_rbf is None else current_rbf
        return _kernels.plant_step(np.asarray(state, dtype=float), tau, float(dt), int(substeps),
                                   self._kernel_constants, q, b, rho)

    def _rows(self, state: np.ndarray, thrust: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Broadcast (state, thrust) to C-contiguous float64 rows [n, 6] and tau = T a [n, 3]."""
        if _are_rows(state, thrust):
            return state, thrust @ self._np_allocation_T
        state, thrust = np.asarray(state, dtype=float), np.asarray(thrust, dtype=float)
        batch = np.broadcast_shapes(state.shape[:-1], thrust.shape[:-1])
        s2 = np.ascontiguousarray(np.broadcast_to(state, (*batch, 6)).reshape(-1, 6))
        tau2 = np.ascontiguousarray(np.broadcast_to(thrust, (*batch, 3)).reshape(-1, 3) @ self._np_allocation_T)
        return s2, tau2

    def kinetic_energy(self, state: Tensor) -> Tensor:
        """0.5 nu^T (M_RB + M_A) nu  [...]: with no current, d/dt = nu^T (tau - D(nu) nu)."""
        nu = _as_tensor(state, "state", 6)[..., 3:]
        return 0.5 * ((nu @ self.mass_matrix) * nu).sum(-1)


_NO_WEIGHTS = np.zeros((1, 6))  # the kernel's weights argument when no Hessian is wanted (one type)


def _are_rows(state: object, thrust: object) -> bool:
    """state [n, 6] and thrust [n, 3], both C-contiguous float64 arrays: the kernels take them
    as they are (the SQP's per-iteration calls, where broadcasting was most of the time)."""
    return (isinstance(state, np.ndarray) and isinstance(thrust, np.ndarray) and state.ndim == 2
            and thrust.ndim == 2 and state.shape[0] == thrust.shape[0] and state.shape[1] == 6
            and thrust.shape[1] == 3 and state.dtype == np.float64 and thrust.dtype == np.float64
            and state.flags.c_contiguous and thrust.flags.c_contiguous)


def _broadcast(state: Tensor, thrust: Tensor) -> tuple[Tensor, Tensor]:
    batch = torch.broadcast_shapes(state.shape[:-1], thrust.shape[:-1])
    return state.expand(*batch, 6), thrust.expand(*batch, 3)


def _check_dt(dt: float, substeps: int) -> tuple[float, int]:
    if isinstance(dt, bool) or not (isinstance(dt, (int, float)) and 0 < float(dt) < float("inf")):
        raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")
    if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
        raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
    return float(dt), substeps
