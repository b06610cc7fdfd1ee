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

The MPC linearises :func:`CyberShip2.step` at 60 points per SQP iteration, so
:meth:`CyberShip2.step_jacobian` chains an analytic Jacobian of the continuous dynamics through
RK4 (exact to rounding; ~4x faster than ``vmap(jacrev(step))`` at batch 60, scripts/bench_sim.py).  With a current it falls back
to ``torch.func`` (still exact), since only the plant, never the MPC model, sees the current.
"""

from __future__ import annotations

import numbers
from typing import Protocol, Union, runtime_checkable

import numpy as np
import torch
from torch import Tensor

from torchship.vessel import _kernels
from torchship.vessel.parameters import CyberShip2Params

__all__ = ["CyberShip2", "CurrentField", "Current"]

DTYPE = torch.float64
_NO_CURRENT = (np.zeros(0), np.zeros((0, 2)), np.ones(0))  # an RBF field of no terms


@runtime_checkable
class CurrentField(Protocol):
    """An earth-frame current velocity field v_c(p) with its exact spatial Jacobian."""

    def velocity_and_jacobian(self, position: Tensor) -> tuple[Tensor, Tensor]:
        """position [..., 2] -> (v_c [..., 2], dv_c/dp [..., 2, 2])."""
        ...


Current = Union[None, Tensor, CurrentField]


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
        # numpy twins of the constants: the SQP's derivative passes run the same code on numpy
        # arrays of 60 rows, where an elementwise op costs ~0.7 us against torch's ~3.5 us
        self._np = {"mass_inv": self.mass_inv.numpy(), "accel_per_thrust": self._accel_per_thrust.numpy()}
        self._np_allocation_T = self.allocation.numpy().T
        # the same constants for the compiled row kernels of step_np / step_derivatives_np
        self._kernel_constants = _kernels.pack_constants(
            p, self.abs_smoothing, self._np["mass_inv"], self._np["accel_per_thrust"], self.added_mass.numpy()
        )

    def __repr__(self) -> str:
        return f"CyberShip2({self.params!r}, abs_smoothing={self.abs_smoothing})"

    def _xp(self, x):
        """(array namespace, constants) for a torch tensor or a numpy array."""
        if isinstance(x, np.ndarray):
            return np, self._np
        return torch, {"mass_inv": self.mass_inv, "accel_per_thrust": self._accel_per_thrust}

    def _abs(self, z: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """|z| (or its smoothing) with its first and second derivatives (torch or numpy)."""
        xp = np if isinstance(z, np.ndarray) else torch
        eps = self.abs_smoothing
        if eps == 0.0:
            return xp.abs(z), xp.sign(z), xp.zeros_like(z)
        root = xp.sqrt(z * z + eps * eps)
        return root - eps, z / root, (eps * eps) / (root * root * root)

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
                or a :class:`CurrentField` evaluated at the ship's position.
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
        if current is not None and not isinstance(current, CurrentField):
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
            if isinstance(current, CurrentField):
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
        aur, avr, ar = self._abs(ur)[0], self._abs(vr)[0], self._abs(r)[0]
        (n1, n2, n3), _ = hydrodynamic_forces(self.params, u, v, r, ur, vr, aur, avr, ar)
        return torch.stack((n1, n2, n3), dim=-1)

    def dynamics_jacobian(
        self, state: Tensor, thrust: Tensor, tau_wind: Tensor | None = None, failed: int | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Analytic (f, df/ds [..., 6, 6], df/da [..., 6, 3]) without current.

        The derivative of |z| at z = 0 is taken as 0, as autograd does.
        """
        state, tau, _ = self._prepare(state, thrust, None, tau_wind, failed)
        mask = self.health(failed)
        f, A = self._f_and_A(state, tau)
        B = (self._accel_per_thrust * mask).expand(*state.shape[:-1], 3, 3)
        B = torch.cat((torch.zeros_like(B), B), dim=-2)
        return f, A, B

    def _f_and_A(self, state: Tensor, tau: Tensor, jac: bool = True) -> tuple[Tensor, Tensor | None]:
        """f(s, tau) and (if ``jac``) df/ds for the no-current model, sharing every
        intermediate; the same code runs on torch tensors and on numpy arrays."""
        xp, const = self._xp(state)
        p = self.params
        psi = state[..., 2]
        u, v, r = state[..., 3], state[..., 4], state[..., 5]
        c, s = xp.cos(psi), xp.sin(psi)
        (au, su, _), (av, sv, _), (ar, sr, _) = self._abs(u), self._abs(v), self._abs(r)
        m, a = p.m, 0.5 * (p.N_vdot + p.Y_rdot)
        ns, (d11, d22, d23, d32, d33) = hydrodynamic_forces(p, u, v, r, u, v, au, av, ar)  # nu_r = nu
        n = xp.stack(ns, axis=-1)
        nu_dot = (tau - n) @ const["mass_inv"].T
        f = xp.concatenate((xp.stack((c * u - s * v, s * u + c * v, r), axis=-1), nu_dot), axis=-1)
        if not jac:
            return f, None
        mu = m - p.X_udot
        # d(d22 v + d23 r)/dv etc.: the |.| terms differentiate to A'(z) (sign(z) when exact)
        dT2v = d22 + (p.Y_vv * v + p.Y_vr * r) * sv
        dT2r = d23 + (p.Y_rv * v + p.Y_rr * r) * sr
        dT3v = d32 + (p.N_vv * v + p.N_vr * r) * sv
        dT3r = d33 + (p.N_rv * v + p.N_rr * r) * sr
        # dn/dnu, row by row (d/du, d/dv, d/dr)
        dn = xp.stack(
            (
                -(d11 + p.X_uu * u * su + 2 * p.X_uuu * u * u),
                (p.Y_vdot - m) * r,
                (2 * a - 2 * m * p.x_g) * r + (p.Y_vdot - m) * v,
                mu * r,
                -dT2v,
                mu * u - dT2r,
                (m * p.x_g - a) * r + (p.X_udot - p.Y_vdot) * v,
                (p.X_udot - p.Y_vdot) * u - dT3v,
                (m * p.x_g - a) * u - dT3r,
            ),
            axis=-1,
        ).reshape(*u.shape, 3, 3)
        zero, one = xp.zeros_like(u), xp.ones_like(u)
        kin = xp.stack(
            (
                zero, zero, -s * u - c * v, c, -s, zero,
                zero, zero, c * u - s * v, s, c, zero,
                zero, zero, zero, zero, zero, one,
            ),
            axis=-1,
        ).reshape(*u.shape, 3, 6)
        dyn = xp.concatenate((xp.zeros_like(dn), -const["mass_inv"] @ dn), axis=-1)
        return f, xp.concatenate((kin, dyn), axis=-2)

    def dynamics_hessian(self, state: Tensor, weights: Tensor, compact: bool = False) -> Tensor:
        """sum_r weights_r * d2 f_r / d(s, a)^2  [..., 9, 9] without current, analytic
        (``compact``: only its non-zero (psi, u, v, r) block [..., 4, 4]).

        Thrust enters f linearly, so only the (psi, u, v, r) block is non-zero.  The SQP uses
        dt times this as the curvature of the RK4 step in its Lagrangian Hessian.  Second
        derivatives of |z| at 0 (Dirac terms) are dropped.
        """
        if not isinstance(state, np.ndarray):
            state = _as_tensor(state, "state", 6)
            weights = _as_tensor(weights, "weights", 6)
        return self._hessian_block(state, weights, compact)

    def _hessian_block(self, state, lam, compact: bool):
        """dynamics_hessian's body, on torch tensors or numpy arrays alike."""
        xp, const = self._xp(state)
        p = self.params
        psi, u, v, r = state[..., 2], state[..., 3], state[..., 4], state[..., 5]
        c, s = xp.cos(psi), xp.sin(psi)
        l1, l2 = lam[..., 0], lam[..., 1]
        # d2/dnu2 of mu^T(tau - n), mu = M^-T lam_nu
        mu = lam[..., 3:] @ const["mass_inv"]
        m1, m2, m3 = mu[..., 0], mu[..., 1], mu[..., 2]
        (_, su, ssu), (_, sv, ssv), (_, sr, ssr) = self._abs(u), self._abs(v), self._abs(r)
        m, a = p.m, 0.5 * (p.N_vdot + p.Y_rdot)
        # Hessians of n1, n2, n3 (entries uu, uv, ur, vv, vr, rr); T = d_22 v + d_23 r etc.
        n1 = (-(p.X_uu * (2 * su + u * ssu) + 6 * p.X_uuu * u), 0.0, 0.0, 0.0, p.Y_vdot - m, 2 * a - 2 * m * p.x_g)
        n2 = (
            0.0, 0.0, m - p.X_udot,
            -(p.Y_vv * (2 * sv + v * ssv) + p.Y_vr * ssv * r),
            -(p.Y_rv * sr + p.Y_vr * sv),
            -(p.Y_rr * (2 * sr + r * ssr) + p.Y_rv * ssr * v),
        )
        n3 = (
            0.0, p.X_udot - p.Y_vdot, m * p.x_g - a,
            -(p.N_vv * (2 * sv + v * ssv) + p.N_vr * ssv * r),
            -(p.N_rv * sr + p.N_vr * sv),
            -(p.N_rr * (2 * sr + r * ssr) + p.N_rv * ssr * v),
        )
        huu, huv, hur, hvv, hvr, hrr = (-(m1 * e1 + m2 * e2 + m3 * e3) for e1, e2, e3 in zip(n1, n2, n3))
        hpp = l1 * (-c * u + s * v) + l2 * (-s * u - c * v)
        hpu = -l1 * s + l2 * c
        hpv = -l1 * c - l2 * s
        zero = xp.zeros_like(psi)
        huu, huv, hur, hvv, hvr, hrr = (t + zero for t in (huu, huv, hur, hvv, hvr, hrr))
        # the (psi, u, v, r) block, the only non-zero one; one stack keeps this to a few kernels
        H4 = xp.stack(
            (hpp, hpu, hpv, zero, hpu, huu, huv, hur, hpv, huv, hvv, hvr, zero, hur, hvr, hrr), axis=-1
        ).reshape(*psi.shape, 4, 4)
        if compact:
            return H4
        H = np.zeros((*psi.shape, 9, 9)) if xp is np else torch.zeros(*psi.shape, 9, 9, dtype=DTYPE)
        H[..., 2:6, 2:6] = H4
        return H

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

        Without a current the analytic Jacobian of the dynamics is chained through the RK4
        stages: with k_j = f(s_j) and s_j = s + c_j h k_{j-1}, dk_j/dz = A_j ds_j/dz + [0, B].
        With a current, ``torch.func.jacrev`` under ``vmap`` differentiates :meth:`step`.
        """
        if current is not None:
            return self._step_jacobian_autograd(state, thrust, dt, current, tau_wind, failed, substeps)
        dt, substeps = _check_dt(dt, substeps)
        state, tau, _ = self._prepare(state, thrust, None, tau_wind, failed)
        mask = self.health(failed)
        T = None
        for _ in range(substeps):
            state, T, _ = self._rk4_derivatives(state, tau, mask, dt / substeps, T)
        return state, T[..., :6], T[..., 6:]

    def step_derivatives(
        self, state: Tensor, thrust: Tensor, dt: float, weights: Tensor, tau_wind: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(s_next, A, B, sum_r weights_r d2 step_r/d(s, a)^2) of one RK4 step in one pass.

        The SQP needs the Jacobian and the Lagrangian's curvature at the same points every
        iteration: sharing the four stage evaluations halves the cost of computing both.
        """
        dt, _ = _check_dt(dt, 1)
        state, tau, _ = self._prepare(state, thrust, None, tau_wind, None)
        w = _as_tensor(weights, "weights", 6).expand(*state.shape)
        nxt, T, H = self._rk4_derivatives(state, tau, torch.ones(3, dtype=DTYPE), dt, None, w)
        return nxt, T[..., :6], T[..., 6:], H

    def step_derivatives_np(
        self, state: np.ndarray, thrust: np.ndarray, dt: float, weights: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """:meth:`step_derivatives` (and :meth:`step_jacobian` when ``weights`` is None) on
        numpy float64 arrays [n, 6], [n, 3] (and weights [n, 6]): no validation, no autograd --
        the SQP's inner loop.  A compiled kernel over the rows
        (:mod:`torchship.vessel._kernels`) runs the formulas of :meth:`_rk4_derivatives`,
        which stays the reference; A [n, 6, 6] and B [n, 6, 3] are contiguous arrays."""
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
        """One RK4 step of the no-current, no-wind model on numpy arrays [..., 6], [..., 3]
        (unvalidated; a compiled kernel over the rows, equal to :meth:`_step_np_reference`)."""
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

    def _step_np_reference(self, state: np.ndarray, thrust: np.ndarray, dt: float) -> np.ndarray:
        """:meth:`step_np` in vectorised numpy (the reference of the compiled kernel)."""
        tau = thrust @ self._np_allocation_T
        k1, _ = self._f_and_A(state, tau, jac=False)
        k2, _ = self._f_and_A(state + 0.5 * dt * k1, tau, jac=False)
        k3, _ = self._f_and_A(state + 0.5 * dt * k2, tau, jac=False)
        k4, _ = self._f_and_A(state + dt * k3, tau, jac=False)
        return state + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    def _step_derivatives_np_reference(
        self, state: np.ndarray, thrust: np.ndarray, dt: float, weights: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """:meth:`step_derivatives_np` in vectorised numpy (the reference of the compiled kernel)."""
        tau = thrust @ self._np_allocation_T
        nxt, T, H = self._rk4_derivatives(state, tau, np.ones(3), dt, None, weights)
        return nxt, T[..., :6], T[..., 6:], H

    def _rk4_derivatives(
        self, state: Tensor, tau: Tensor, mask: Tensor, h: float, T: Tensor | None, weights: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor | None]:
        """One RK4 step with its tangent T = d state/d(s0, a) [..., 6, 9] and, given weights w,
        the Hessian of w^T step (only for T = None, i.e. one step from (s0, a)).

        Forward: k_j = f(s_j), s_j = s + c_j h k_{j-1}, dk_j/dz = A_j ds_j/dz + [0, B].
        Hessian: RK4's only nonlinear nodes are the k_j, so d2(w^T step) =
        sum_j (ds_j/dz)^T (sum_r kbar_{j,r} d2f_r) (ds_j/dz) with the adjoints kbar_j.
        """
        xp, const = self._xp(state)
        batch = state.shape[:-1]
        zeros = (lambda *shape: np.zeros(shape)) if xp is np else (lambda *shape: torch.zeros(*shape, dtype=DTYPE))
        B = zeros(*batch, 6, 3)
        B[..., 3:, :] = const["accel_per_thrust"] * mask
        if T is None:
            T = zeros(*batch, 6, 9)
            T[..., :, :6] = xp.eye(6)
        coef = (0.0, 0.5 * h, 0.5 * h, h)
        b = (h / 6.0, h / 3.0, h / 3.0, h / 6.0)
        stages, tangents, jacs = [], [], []
        nxt, Tn = state, T
        k = K = None
        for j in range(4):
            x = state if j == 0 else state + coef[j] * k
            Tx = T if j == 0 else T + coef[j] * K
            k, A = self._f_and_A(x, tau)
            K = A @ Tx
            K[..., 6:] += B
            nxt = nxt + b[j] * k
            Tn = Tn + b[j] * K
            stages.append(x)
            tangents.append(Tx)
            jacs.append(A)
        if weights is None:
            return nxt, Tn, None
        kbar = [b[3] * weights]
        for j in (2, 1, 0):
            xbar = (jacs[j + 1].swapaxes(-1, -2) @ kbar[0][..., None])[..., 0]
            kbar.insert(0, b[j] * weights + coef[j + 1] * xbar)
        # f is linear in thrust and in (x, y): only rows psi..r of the tangents meet d2f
        St = xp.stack([t[..., 2:6, :] for t in tangents])  # [4, ..., 4, 9]
        Hf = self._hessian_block(xp.stack(stages), xp.stack(kbar), compact=True)  # [4, ..., 4, 4]
        H = (St.swapaxes(-1, -2) @ Hf @ St).sum(0)
        return nxt, Tn, H

    def step_hessian(
        self, state: Tensor, thrust: Tensor, dt: float, weights: Tensor, tau_wind: Tensor | None = None
    ) -> Tensor:
        """sum_r weights_r d2 step_r / d(s, a)^2  [..., 9, 9] of one RK4 step, exact, no current
        (the SQP's Lagrangian curvature; 10-40x faster than ``vmap(hessian(step))``)."""
        return self.step_derivatives(state, thrust, dt, weights, tau_wind)[3]

    def _step_jacobian_autograd(self, state, thrust, dt, current, tau_wind, failed, substeps):
        _check_dt(dt, substeps)
        s_b, tau_b, _ = self._prepare(state, thrust, current, tau_wind, failed)  # validates all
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
        field = current if isinstance(current, CurrentField) else None

        def one(s1, a1, kw):
            cur = kw.get("current", field)
            return self.step(s1, a1, dt, cur, kw.get("tau_wind"), failed, substeps)

        nxt = torch.func.vmap(one)(s, a, extra)
        A, B = torch.func.vmap(torch.func.jacrev(one, argnums=(0, 1)))(s, a, extra)
        return nxt.reshape(*batch, 6), A.reshape(*batch, 6, 6), B.reshape(*batch, 6, 3)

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
