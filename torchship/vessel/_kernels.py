r"""Compiled (numba) row kernels of the no-current Cybership II model: RK4 step, its tangent and
the multiplier-weighted second-order pass.

The SQP linearises one RK4 step at every (scenario, stage) row -- 60 rows of 6 states -- once
or twice per iteration.  On arrays that small vectorised array code spends its time in ~150
operations of a few microseconds each, not in arithmetic, so these kernels are scalar loops
over the rows.  They are the one numeric path of ``CyberShip2.step_np``,
``step_derivatives_np`` and ``plant_step_np``; the tests hold them equal to ``torch.func``
derivatives of the torch model (``CyberShip2.step``).

Per row, with :math:`f` the continuous dynamics (no current, nu_r = nu) and :math:`A = df/ds`:

.. math::

    s_j = s + c_j h k_{j-1},\quad k_j = f(s_j, \tau),\quad
    K_j = A(s_j) T_j + [0, B],\quad T_j = T_0 + c_j h K_{j-1},\quad
    s_+ = s + \sum_j b_j k_j,\quad T_+ = T_0 + \sum_j b_j K_j

(c = (0, 1/2, 1/2, 1), b = h (1, 2, 2, 1)/6, T_0 = [I, 0]) and, given weights w, the Hessian of
w^T s_+ from the stage adjoints :math:`\bar k_3 = b_3 w`,
:math:`\bar k_j = b_j w + c_{j+1} h A(s_{j+1})^\top \bar k_{j+1}`:

.. math::

    \nabla^2 (w^\top s_+) = \sum_j T_j^\top \Big(\sum_r \bar k_{j,r} \nabla^2 f_r(s_j)\Big) T_j ,

where only the (psi, u, v, r) rows of T_j meet the curvature of f (f is linear in thrust and
in the position).

Model constants travel as one float64 vector (see :func:`pack_constants`), so one compiled
kernel serves every parameter set; ``cache=True`` keeps the compilation on disk.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["pack_constants", "rk4_step_rows", "rk4_derivative_rows", "plant_step"]

# layout of the constants vector
_NAMES = (
    "m", "x_g", "X_udot", "Y_vdot", "Y_rdot", "N_vdot",
    "X_u", "X_uu", "X_uuu", "Y_v", "Y_vv", "Y_rv", "Y_r", "Y_vr", "Y_rr",
    "N_v", "N_vv", "N_rv", "N_r", "N_vr", "N_rr",
)
_EPS = len(_NAMES)  # abs smoothing eps
_MINV = _EPS + 1  # M^-1, 9 entries, row-major
_BMAT = _MINV + 9  # M^-1 T (accelerations per thrust), 9 entries, row-major
_MADD = _BMAT + 9  # M_A (added mass), 9 entries, row-major: the plant's current term
_SIZE = _MADD + 9


def pack_constants(params, abs_smoothing: float, mass_inv: np.ndarray, accel_per_thrust: np.ndarray,
                   added_mass: np.ndarray) -> np.ndarray:
    """The kernels' constants vector from a :class:`CyberShip2Params` and the model's matrices."""
    c = np.empty(_SIZE)
    for i, name in enumerate(_NAMES):
        c[i] = float(getattr(params, name))
    c[_EPS] = float(abs_smoothing)
    c[_MINV : _MINV + 9] = np.asarray(mass_inv, dtype=float).reshape(9)
    c[_BMAT : _BMAT + 9] = np.asarray(accel_per_thrust, dtype=float).reshape(9)
    c[_MADD : _MADD + 9] = np.asarray(added_mass, dtype=float).reshape(9)
    return c


@njit(cache=True, inline="always")
def _abs3(z, eps):
    """|z| (or sqrt(z^2 + eps^2) - eps) with its first and second derivative."""
    if eps == 0.0:
        s = 0.0
        if z > 0.0:
            s = 1.0
        elif z < 0.0:
            s = -1.0
        return abs(z), s, 0.0
    root = np.sqrt(z * z + eps * eps)
    return root - eps, z / root, (eps * eps) / (root * root * root)


@njit(cache=True, inline="always")
def _hydrodynamics(c, u, v, r, ur, vr, aur, avr, ar):
    """``model.hydrodynamic_forces`` on the constants vector: (n1, n2, n3) = C_RB(nu) nu +
    C_A(nu_r) nu_r + D(nu_r) nu_r and the damping coefficients (d11, d22, d23, d32, d33);
    aur, avr, ar are |u_r|, |v_r|, |r| (or their smoothing)."""
    m, x_g, X_udot, Y_vdot, Y_rdot, N_vdot = c[0], c[1], c[2], c[3], c[4], c[5]
    X_u, X_uu, X_uuu = c[6], c[7], c[8]
    Y_v, Y_vv, Y_rv, Y_r, Y_vr, Y_rr = c[9], c[10], c[11], c[12], c[13], c[14]
    N_v, N_vv, N_rv, N_r, N_vr, N_rr = c[15], c[16], c[17], c[18], c[19], c[20]
    c13 = Y_vdot * vr + 0.5 * (N_vdot + Y_rdot) * r
    c23 = -X_udot * ur
    d11 = X_u + X_uu * aur + X_uuu * ur * ur
    d22 = Y_v + Y_vv * avr + Y_rv * ar
    d23 = Y_r + Y_vr * avr + Y_rr * ar
    d32 = N_v + N_vv * avr + N_rv * ar
    d33 = N_r + N_vr * avr + N_rr * ar
    n1 = -m * (x_g * r + v) * r + c13 * r - d11 * ur
    n2 = m * u * r + c23 * r - (d22 * vr + d23 * r)
    n3 = m * (x_g * r + v) * u - m * u * v - c13 * ur - c23 * vr - (d32 * vr + d33 * r)
    return n1, n2, n3, d11, d22, d23, d32, d33


@njit(cache=True)
def _f_and_A(x, tau, c, f, A, want_A):
    """f(x, tau) into f [6] and (``want_A``) df/dx into A [6, 6] (fully overwritten)."""
    m, x_g, X_udot, Y_vdot, Y_rdot, N_vdot = c[0], c[1], c[2], c[3], c[4], c[5]
    X_uu, X_uuu = c[7], c[8]
    Y_vv, Y_rv, Y_vr, Y_rr = c[10], c[11], c[13], c[14]
    N_vv, N_rv, N_vr, N_rr = c[16], c[17], c[19], c[20]
    eps = c[_EPS]
    psi, u, v, r = x[2], x[3], x[4], x[5]
    cs, sn = np.cos(psi), np.sin(psi)
    au, su, _ = _abs3(u, eps)
    av, sv, _ = _abs3(v, eps)
    ar, sr, _ = _abs3(r, eps)
    a = 0.5 * (N_vdot + Y_rdot)
    n1, n2, n3, d11, d22, d23, d32, d33 = _hydrodynamics(c, u, v, r, u, v, au, av, ar)  # nu_r = nu
    e1, e2, e3 = tau[0] - n1, tau[1] - n2, tau[2] - n3
    f[0] = cs * u - sn * v
    f[1] = sn * u + cs * v
    f[2] = r
    for i in range(3):
        f[3 + i] = c[_MINV + 3 * i] * e1 + c[_MINV + 3 * i + 1] * e2 + c[_MINV + 3 * i + 2] * e3
    if not want_A:
        return
    mu = m - X_udot
    dT2v = d22 + (Y_vv * v + Y_vr * r) * sv
    dT2r = d23 + (Y_rv * v + Y_rr * r) * sr
    dT3v = d32 + (N_vv * v + N_vr * r) * sv
    dT3r = d33 + (N_rv * v + N_rr * r) * sr
    dn00 = -(d11 + X_uu * u * su + 2 * X_uuu * u * u)
    dn01 = (Y_vdot - m) * r
    dn02 = (2 * a - 2 * m * x_g) * r + (Y_vdot - m) * v
    dn10 = mu * r
    dn11 = -dT2v
    dn12 = mu * u - dT2r
    dn20 = (m * x_g - a) * r + (X_udot - Y_vdot) * v
    dn21 = (X_udot - Y_vdot) * u - dT3v
    dn22 = (m * x_g - a) * u - dT3r
    for i in range(6):
        for j in range(6):
            A[i, j] = 0.0
    A[0, 2] = -sn * u - cs * v
    A[0, 3] = cs
    A[0, 4] = -sn
    A[1, 2] = cs * u - sn * v
    A[1, 3] = sn
    A[1, 4] = cs
    A[2, 5] = 1.0
    for i in range(3):
        k0, k1, k2 = c[_MINV + 3 * i], c[_MINV + 3 * i + 1], c[_MINV + 3 * i + 2]
        A[3 + i, 3] = -(k0 * dn00 + k1 * dn10 + k2 * dn20)
        A[3 + i, 4] = -(k0 * dn01 + k1 * dn11 + k2 * dn21)
        A[3 + i, 5] = -(k0 * dn02 + k1 * dn12 + k2 * dn22)


@njit(cache=True)
def _hessian4(x, lam, c, H4):
    """sum_r lam_r d2 f_r / d(psi, u, v, r)^2 into H4 [4, 4] (the only non-zero block)."""
    m, x_g, X_udot, Y_vdot, Y_rdot, N_vdot = c[0], c[1], c[2], c[3], c[4], c[5]
    X_uu, X_uuu = c[7], c[8]
    Y_vv, Y_rv, Y_vr, Y_rr = c[10], c[11], c[13], c[14]
    N_vv, N_rv, N_vr, N_rr = c[16], c[17], c[19], c[20]
    eps = c[_EPS]
    psi, u, v, r = x[2], x[3], x[4], x[5]
    cs, sn = np.cos(psi), np.sin(psi)
    l1, l2 = lam[0], lam[1]
    # mu = M^-T lam_nu
    m1 = lam[3] * c[_MINV + 0] + lam[4] * c[_MINV + 3] + lam[5] * c[_MINV + 6]
    m2 = lam[3] * c[_MINV + 1] + lam[4] * c[_MINV + 4] + lam[5] * c[_MINV + 7]
    m3 = lam[3] * c[_MINV + 2] + lam[4] * c[_MINV + 5] + lam[5] * c[_MINV + 8]
    _, su, ssu = _abs3(u, eps)
    _, sv, ssv = _abs3(v, eps)
    _, sr, ssr = _abs3(r, eps)
    a = 0.5 * (N_vdot + Y_rdot)
    # second derivatives of n1, n2, n3 (uu, uv, ur, vv, vr, rr)
    n1uu = -(X_uu * (2 * su + u * ssu) + 6 * X_uuu * u)
    n1vr, n1rr = Y_vdot - m, 2 * a - 2 * m * x_g
    n2ur = m - X_udot
    n2vv = -(Y_vv * (2 * sv + v * ssv) + Y_vr * ssv * r)
    n2vr = -(Y_rv * sr + Y_vr * sv)
    n2rr = -(Y_rr * (2 * sr + r * ssr) + Y_rv * ssr * v)
    n3uv, n3ur = X_udot - Y_vdot, m * x_g - a
    n3vv = -(N_vv * (2 * sv + v * ssv) + N_vr * ssv * r)
    n3vr = -(N_rv * sr + N_vr * sv)
    n3rr = -(N_rr * (2 * sr + r * ssr) + N_rv * ssr * v)
    huu = -(m1 * n1uu)
    huv = -(m3 * n3uv)
    hur = -(m2 * n2ur + m3 * n3ur)
    hvv = -(m2 * n2vv + m3 * n3vv)
    hvr = -(m1 * n1vr + m2 * n2vr + m3 * n3vr)
    hrr = -(m1 * n1rr + m2 * n2rr + m3 * n3rr)
    hpp = l1 * (-cs * u + sn * v) + l2 * (-sn * u - cs * v)
    hpu = -l1 * sn + l2 * cs
    hpv = -l1 * cs - l2 * sn
    H4[0, 0], H4[0, 1], H4[0, 2], H4[0, 3] = hpp, hpu, hpv, 0.0
    H4[1, 0], H4[1, 1], H4[1, 2], H4[1, 3] = hpu, huu, huv, hur
    H4[2, 0], H4[2, 1], H4[2, 2], H4[2, 3] = hpv, huv, hvv, hvr
    H4[3, 0], H4[3, 1], H4[3, 2], H4[3, 3] = 0.0, hur, hvr, hrr


@njit(cache=True)
def rk4_step_rows(state, tau, h, c):
    """One RK4 step of every row: state [n, 6], tau [n, 3] -> next state [n, 6]."""
    n = state.shape[0]
    out = np.empty((n, 6))
    k = np.empty(6)
    x = np.empty(6)
    acc = np.empty(6)
    A = np.empty((6, 6))
    coef = (0.0, 0.5 * h, 0.5 * h, h)
    b = (h / 6.0, h / 3.0, h / 3.0, h / 6.0)
    for row in range(n):
        s = state[row]
        for i in range(6):
            acc[i] = 0.0
            k[i] = 0.0
        for j in range(4):
            for i in range(6):
                x[i] = s[i] + coef[j] * k[i]
            _f_and_A(x, tau[row], c, k, A, False)
            for i in range(6):
                acc[i] += b[j] * k[i]
        for i in range(6):
            out[row, i] = s[i] + acc[i]
    return out


@njit(cache=True)
def rk4_derivative_rows(state, tau, h, c, weights, want_hessian):
    """One RK4 step of every row with its Jacobians and (``want_hessian``) the Hessian of
    weights^T step.  state [n, 6], tau [n, 3], weights [n, 6] (ignored unless
    ``want_hessian``) -> (next [n, 6], A [n, 6, 6], B [n, 6, 3], H [n, 9, 9] or [0, 9, 9])."""
    n = state.shape[0]
    nxt = np.empty((n, 6))
    Aout = np.empty((n, 6, 6))
    Bout = np.empty((n, 6, 3))
    H = np.zeros((n if want_hessian else 0, 9, 9))
    coef = (0.0, 0.5 * h, 0.5 * h, h)
    b = (h / 6.0, h / 3.0, h / 3.0, h / 6.0)
    xs = np.empty((4, 6))  # stage points s_j
    Ts = np.empty((4, 6, 9))  # stage tangents T_j
    As = np.empty((4, 6, 6))  # A(s_j)
    k = np.zeros(6)
    K = np.zeros((6, 9))
    Tn = np.empty((6, 9))
    kbar = np.empty(6)
    xbar = np.empty(6)
    H4 = np.empty((4, 4))
    Y = np.empty((4, 9))
    for row in range(n):
        s = state[row]
        for i in range(6):
            nxt[row, i] = s[i]
            for q in range(9):
                Tn[i, q] = 1.0 if q == i else 0.0
        for j in range(4):
            for i in range(6):
                xs[j, i] = s[i] + coef[j] * k[i] if j else s[i]
                for q in range(9):
                    t0 = 1.0 if q == i else 0.0
                    Ts[j, i, q] = t0 + coef[j] * K[i, q] if j else t0
            _f_and_A(xs[j], tau[row], c, k, As[j], True)
            # K = A T_j + [0, B], with A's structure: f does not depend on (x, y) (columns 0, 1
            # are zero), the kinematic rows 0, 1 use (psi, u, v), row 2 is r, the dynamics rows
            # 3..5 use (u, v, r) only -- skipped terms are exact zeros, the rest keeps its order
            Aj, Tj = As[j], Ts[j]
            for q in range(9):
                t2, t3, t4, t5 = Tj[2, q], Tj[3, q], Tj[4, q], Tj[5, q]
                K[0, q] = Aj[0, 2] * t2 + Aj[0, 3] * t3 + Aj[0, 4] * t4
                K[1, q] = Aj[1, 2] * t2 + Aj[1, 3] * t3 + Aj[1, 4] * t4
                K[2, q] = t5
                for i in range(3, 6):
                    K[i, q] = Aj[i, 3] * t3 + Aj[i, 4] * t4 + Aj[i, 5] * t5
            for i in range(3):
                for q in range(3):
                    K[3 + i, 6 + q] += c[_BMAT + 3 * i + q]
            for i in range(6):
                nxt[row, i] += b[j] * k[i]
                for q in range(9):
                    Tn[i, q] += b[j] * K[i, q]
        for i in range(6):
            for q in range(6):
                Aout[row, i, q] = Tn[i, q]
            for q in range(3):
                Bout[row, i, q] = Tn[i, 6 + q]
        if not want_hessian:
            continue
        w = weights[row]
        for i in range(6):
            kbar[i] = b[3] * w[i]
        for j in range(3, -1, -1):
            if j < 3:
                # kbar_j = b_j w + c_{j+1} A_{j+1}^T kbar_{j+1}
                for i in range(6):
                    acc = 0.0
                    for l in range(6):
                        acc += As[j + 1, l, i] * kbar[l]
                    xbar[i] = acc
                for i in range(6):
                    kbar[i] = b[j] * w[i] + coef[j + 1] * xbar[i]
            _hessian4(xs[j], kbar, c, H4)
            # H += St^T H4 St with St = T_j[2:6, :] (upper triangle; mirrored below)
            for i in range(4):
                for q in range(9):
                    acc = 0.0
                    for l in range(4):
                        acc += H4[i, l] * Ts[j, 2 + l, q]
                    Y[i, q] = acc
            for p in range(9):
                for q in range(p, 9):
                    acc = 0.0
                    for l in range(4):
                        acc += Ts[j, 2 + l, p] * Y[l, q]
                    H[row, p, q] += acc
        for p in range(9):
            for q in range(p):
                H[row, p, q] = H[row, q, p]
    return nxt, Aout, Bout, H


# ---------------------------------------------------------------------------- the plant
@njit(cache=True, inline="always")
def _rbf_current(px, py, q, b, rho, vj):
    """v_c(p) and dv_c/dp of the Gaussian RBF potential field into vj = [vx, vy, J00, J01, J10,
    J11] (the formulas of ``torchship.environment.CurrentField.velocity_and_jacobian``)."""
    for i in range(6):
        vj[i] = 0.0
    for l in range(q.shape[0]):
        dx, dy = px - b[l, 0], py - b[l, 1]
        r2 = rho[l] * rho[l]
        coef = q[l] * np.exp(-(dx * dx + dy * dy) / (2.0 * r2)) / r2
        vj[0] -= coef * dx
        vj[1] -= coef * dy
        vj[2] += coef * (dx * dx / r2 - 1.0)
        vj[3] += coef * (dx * dy / r2)
        vj[4] += coef * (dy * dx / r2)
        vj[5] += coef * (dy * dy / r2 - 1.0)


@njit(cache=True)
def _f_current(x, tau, c, q, b, rho, vj, f):
    """The continuous dynamics with the current (``CyberShip2._dynamics``) into f [6]:
    nu_r = nu - J(psi)^T v_c(p) in the damping and C_A, and M_A d/dt(J^T v_c)."""
    eps = c[_EPS]
    psi, u, v, r = x[2], x[3], x[4], x[5]
    cs, sn = np.cos(psi), np.sin(psi)
    pdx, pdy = cs * u - sn * v, sn * u + cs * v
    _rbf_current(x[0], x[1], q, b, rho, vj)
    vcx, vcy = vj[0], vj[1]
    ur = u - (cs * vcx + sn * vcy)
    vr = v - (-sn * vcx + cs * vcy)
    vdx = vj[2] * pdx + vj[3] * pdy  # dv_c/dp p_dot
    vdy = vj[4] * pdx + vj[5] * pdy
    dnu1 = (-sn * vcx + cs * vcy) * r + cs * vdx + sn * vdy
    dnu2 = (-cs * vcx - sn * vcy) * r - sn * vdx + cs * vdy
    aur, _, _ = _abs3(ur, eps)
    avr, _, _ = _abs3(vr, eps)
    ar, _, _ = _abs3(r, eps)
    n1, n2, n3, _, _, _, _, _ = _hydrodynamics(c, u, v, r, ur, vr, aur, avr, ar)
    e1 = tau[0] - n1 + (c[_MADD] * dnu1 + c[_MADD + 1] * dnu2)
    e2 = tau[1] - n2 + (c[_MADD + 3] * dnu1 + c[_MADD + 4] * dnu2)
    e3 = tau[2] - n3 + (c[_MADD + 6] * dnu1 + c[_MADD + 7] * dnu2)
    f[0], f[1], f[2] = pdx, pdy, r
    for i in range(3):
        f[3 + i] = c[_MINV + 3 * i] * e1 + c[_MINV + 3 * i + 1] * e2 + c[_MINV + 3 * i + 2] * e3


@njit(cache=True)
def plant_step(state, tau, dt, substeps, c, q, b, rho):
    """``substeps`` RK4 steps of length dt / substeps of one state [6] with tau [3] (thrust and
    wind) held and the RBF current (q [N], b [N, 2], rho [N]; N = 0: none) at every stage."""
    h = dt / substeps
    coef = (0.0, 0.5 * h, 0.5 * h, h)
    w = (h / 6.0, h / 3.0, h / 3.0, h / 6.0)
    s = state.copy()
    k = np.zeros(6)
    x = np.empty(6)
    acc = np.empty(6)
    vj = np.empty(6)
    for _ in range(substeps):
        for i in range(6):
            acc[i] = 0.0
        for j in range(4):
            for i in range(6):
                x[i] = s[i] + coef[j] * k[i]
            _f_current(x, tau, c, q, b, rho, vj, k)
            for i in range(6):
                acc[i] += w[j] * k[i]
        for i in range(6):
            s[i] = s[i] + acc[i]
    return s
