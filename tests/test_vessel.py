r"""Tests of the Cybership II vessel model (paper Section "Vessel Model", eq. con-dyn, eq. tau).

Everything is float64.  The physics tests use hand-derived facts, not the implementation:

* the paper's matrices M_RB, M_A, C_RB, C_A, D written out again here (``_paper_*``);
* work-energy: C_RB and C_A are skew, so with no current
  d/dt (0.5 nu^T M nu) = nu^T (tau - D(nu) nu);
* Cybership II's D(nu) is *not* positive definite near rest (D23 = -Y_r = 7.25 against
  D32 = -N_v = -0.0313: the symmetric part of the sway-yaw block is indefinite), so kinetic
  energy can rise with zero thrust; monotone decay is only asserted where nu^T D nu > 0 is
  checked along the path, and the indefinite case has its own test;
* steady surge at f2 = f3 = 8 N solves 16 = -(X_u + X_|u|u |u| + X_uuu u^2) u;
* the straight line is stable at rest and unstable above a critical surge speed (the sway-yaw
  linearisation with the Munk moment, written out by hand);
* mirror symmetry (y, psi, v, r, f1 -> -, f2 <-> f3, v_c,y -> -v_c,y);
* Galilean invariance in a uniform current: nu_r obeys the no-current dynamics;
* RK4 has global order 4.

Derivative tests compare autograd / torch.func / the analytic Jacobians (and the analytic
dynamics Hessian) with central finite differences at points where |u_r|, |v_r|, |r| are away
from 0 (the |.| kinks) -- or, for the smoothed model (abs_smoothing > 0), at rest too.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchship.vessel import CyberShip2, CyberShip2Params, VelocityField

DT = torch.float64
FD_H = 1e-6
FD_TOL = 1e-7
EXACT_TOL = 1e-12

# torch.func.jacfwd loads torch's JVP decompositions, which call the deprecated torch.jit.script
pytestmark = pytest.mark.filterwarnings("ignore:`torch.jit.script` is deprecated:DeprecationWarning")


# --------------------------------------------------------------------------- helpers
@pytest.fixture(scope="module")
def ship() -> CyberShip2:
    return CyberShip2()


def t64(*values) -> torch.Tensor:
    return torch.tensor(values, dtype=DT)


def rel_err(got: torch.Tensor, ref: torch.Tensor) -> float:
    """max |got - ref| / max |ref| (norm-wise, so tiny entries do not dominate)."""
    assert got.shape == ref.shape, (got.shape, ref.shape)
    return float((got - ref).abs().max() / ref.abs().max().clamp_min(1e-300))


def fd_jacobian(f, x: torch.Tensor, h: float = FD_H) -> torch.Tensor:
    """Central differences of a batch-elementwise f: x [..., n] -> [..., m, n]."""
    cols = []
    for i in range(x.shape[-1]):
        e = torch.zeros_like(x)
        e[..., i] = h
        cols.append((f(x + e) - f(x - e)) / (2 * h))
    return torch.stack(cols, dim=-1)


def random_states(n: int, seed: int, vmin: float = 0.3, vmax: float = 0.8) -> torch.Tensor:
    """States with |u|, |v|, |r| in [vmin, vmax] (random signs): away from the |.| kinks."""
    g = torch.Generator().manual_seed(seed)
    pos = torch.rand(n, 2, generator=g, dtype=DT) * 6.0 - 3.0
    psi = torch.rand(n, 1, generator=g, dtype=DT) * 2 * math.pi - math.pi
    mag = vmin + (vmax - vmin) * torch.rand(n, 3, generator=g, dtype=DT)
    sign = torch.where(torch.rand(n, 3, generator=g, dtype=DT) < 0.5, -1.0, 1.0).to(DT)
    return torch.cat((pos, psi, mag * sign), dim=-1)


def random_thrust(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    lo, hi = t64(-2.0, 0.0, 0.0), t64(2.0, 8.0, 8.0)
    return lo + (hi - lo) * torch.rand(n, 3, generator=g, dtype=DT)


def rot(psi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.cos(psi), torch.sin(psi)


def relative_velocity(state: torch.Tensor, vc: torch.Tensor) -> torch.Tensor:
    """nu_r = nu - J(psi)^T [v_c, 0]."""
    c, s = rot(state[..., 2])
    uc = c * vc[..., 0] + s * vc[..., 1]
    vcb = -s * vc[..., 0] + c * vc[..., 1]
    return state[..., 3:] - torch.stack((uc, vcb, torch.zeros_like(uc)), dim=-1)


def earth_velocity(state: torch.Tensor) -> torch.Tensor:
    c, s = rot(state[..., 2])
    u, v = state[..., 3], state[..., 4]
    return torch.stack((c * u - s * v, s * u + c * v), dim=-1)


# ---- the paper's matrices, written out independently of the implementation (numpy)
P = CyberShip2Params()


def _paper_M() -> tuple[np.ndarray, np.ndarray]:
    m, xg = P.m, P.x_g
    M_RB = np.array([[m, 0, 0], [0, m, m * xg], [0, m * xg, P.I_z]])
    M_A = -np.array([[P.X_udot, 0, 0], [0, P.Y_vdot, P.Y_rdot], [0, P.N_vdot, P.N_rdot]])
    return M_RB, M_A


def _paper_C_RB(nu: np.ndarray) -> np.ndarray:
    u, v, r = nu
    m, xg = P.m, P.x_g
    return np.array([[0, 0, -m * (xg * r + v)], [0, 0, m * u], [m * (xg * r + v), -m * u, 0]])


def _paper_C_A(nu_r: np.ndarray) -> np.ndarray:
    ur, vr, r = nu_r
    c13 = P.Y_vdot * vr + 0.5 * (P.N_vdot + P.Y_rdot) * r
    c23 = -P.X_udot * ur
    return np.array([[0, 0, c13], [0, 0, c23], [-c13, -c23, 0]])


def _paper_D(nu_r: np.ndarray, eps: float = 0.0) -> np.ndarray:
    """D(nu_r); eps > 0 replaces every |z| by sqrt(z^2 + eps^2) - eps (the MPC's smoothing)."""
    ur, vr, r = nu_r
    A = abs if eps == 0 else (lambda z: math.sqrt(z * z + eps * eps) - eps)  # noqa: E731
    d11 = P.X_u + P.X_uu * A(ur) + P.X_uuu * ur**2
    d22 = P.Y_v + P.Y_vv * A(vr) + P.Y_rv * A(r)
    d23 = P.Y_r + P.Y_vr * A(vr) + P.Y_rr * A(r)
    d32 = P.N_v + P.N_vv * A(vr) + P.N_rv * A(r)
    d33 = P.N_r + P.N_vr * A(vr) + P.N_rr * A(r)
    return -np.array([[d11, 0, 0], [0, d22, d23], [0, d32, d33]])


def _paper_tau(a: np.ndarray) -> np.ndarray:
    f1, f2, f3 = a
    return np.array([f2 + f3, f1, P.l_x * f1 - P.l_y * f2 + P.l_y * f3])


def _paper_dynamics(s: np.ndarray, a: np.ndarray, vc=None, dvc_dp=None, eps=0.0) -> np.ndarray:
    """eq. con-dyn by hand: (M_RB + M_A) nu_dot = tau - C_RB nu - C_A nu_r - D nu_r + M_A nu_c_dot."""
    psi, nu = s[2], s[3:]
    c, sn = math.cos(psi), math.sin(psi)
    J = np.array([[c, -sn, 0], [sn, c, 0], [0, 0, 1]])
    eta_dot = J @ nu
    vc3 = np.zeros(3) if vc is None else np.array([vc[0], vc[1], 0.0])
    nu_c = J.T @ vc3
    dJT = np.array([[-sn, c, 0], [-c, -sn, 0], [0, 0, 0]])  # d J^T / d psi
    vc_dot = np.zeros(3)
    if dvc_dp is not None:
        vc_dot[:2] = dvc_dp @ eta_dot[:2]
    nu_c_dot = dJT @ vc3 * nu[2] + J.T @ vc_dot
    nu_r = nu - nu_c
    M_RB, M_A = _paper_M()
    rhs = _paper_tau(a) - _paper_C_RB(nu) @ nu - _paper_C_A(nu_r) @ nu_r - _paper_D(nu_r, eps) @ nu_r
    nu_dot = np.linalg.solve(M_RB + M_A, rhs + M_A @ nu_c_dot)
    return np.concatenate((eta_dot, nu_dot))


def nu_D_nu(nu: torch.Tensor) -> torch.Tensor:
    """nu^T D(nu) nu, batched, from the hand-written D."""
    flat = nu.reshape(-1, 3).numpy()
    q = [float(x @ _paper_D(x) @ x) for x in flat]
    return torch.tensor(q, dtype=DT).reshape(nu.shape[:-1])


def rollout(ship, s0, a, dt, n, **kw) -> torch.Tensor:
    """[n + 1, ..., 6] trajectory of ``step``."""
    out = [s0]
    for _ in range(n):
        out.append(ship.step(out[-1], a, dt, **kw))
    return torch.stack(out)


class GaussianGradientField:
    r"""Test-local current v_c = grad phi, phi(p) = sum_i w_i exp(-|p - c_i|^2 / (2 s_i^2)).

    v_c = sum_i -w_i g_i (p - c_i) / s_i^2,
    dv_c/dp = sum_i w_i g_i ((p - c_i)(p - c_i)^T / s_i^4 - I / s_i^2)   (symmetric: irrotational).
    """

    def __init__(self) -> None:
        self.centres = t64(1.0, -1.5, -2.0, 2.5).reshape(2, 2)
        self.weights = t64(0.9, -0.7)
        self.sigmas = t64(2.5, 3.0)

    def velocity(self, p: torch.Tensor) -> torch.Tensor:
        return self.velocity_and_jacobian(p)[0]

    def velocity_and_jacobian(self, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        eye = torch.eye(2, dtype=p.dtype)
        vel, jac = 0.0, 0.0
        for c, w, sg in zip(self.centres, self.weights, self.sigmas):
            d = p - c
            g = w * torch.exp(-(d * d).sum(-1) / (2 * sg**2))
            vel = vel - (g / sg**2).unsqueeze(-1) * d
            outer = d.unsqueeze(-1) * d.unsqueeze(-2)
            jac = jac + g[..., None, None] * (outer / sg**4 - eye / sg**2)
        return vel, jac


FIELD = GaussianGradientField()
UNIFORM = t64(0.12, -0.08)
CURRENTS = {"none": None, "uniform": UNIFORM, "field": FIELD}


# =========================================================================== physics
def test_field_is_a_velocity_field_and_its_jacobian_is_exact():
    assert isinstance(FIELD, VelocityField)
    p = random_states(5, seed=11)[:, :2]
    vel, jac = FIELD.velocity_and_jacobian(p)
    assert vel.shape == (5, 2) and jac.shape == (5, 2, 2)
    assert 0.01 < float(vel.norm(dim=-1).max()) < 0.5  # a current of realistic size
    jac_vmap = torch.func.vmap(torch.func.jacrev(FIELD.velocity))(p)
    assert rel_err(jac, jac_vmap) <= EXACT_TOL
    for i in range(5):
        jac_ad = torch.autograd.functional.jacobian(FIELD.velocity, p[i])
        assert rel_err(jac[i], jac_ad) <= EXACT_TOL
    assert rel_err(jac, fd_jacobian(FIELD.velocity, p)) <= FD_TOL


def test_allocation_is_eq_tau(ship):
    a = random_thrust(7, seed=1)
    expected = torch.tensor(np.stack([_paper_tau(x) for x in a.numpy()]), dtype=DT)
    assert torch.allclose(ship.allocate(a), expected, rtol=0, atol=1e-14)


@pytest.mark.parametrize("eps", [0.0, 0.01])
@pytest.mark.parametrize("current", ["none", "uniform", "field"])
def test_dynamics_matches_hand_written_paper_equations(current, eps):
    ship = CyberShip2(abs_smoothing=eps)
    s = random_states(8, seed=2, vmin=0.0, vmax=1.0)
    s[0, 3:] = 0.0  # at rest, where the smoothing matters most
    s[1, 4] = 0.003
    a = random_thrust(8, seed=3)
    got = ship.dynamics(s, a, current=CURRENTS[current])
    for i in range(8):
        if current == "none":
            vc = dvc = None
        elif current == "uniform":
            vc, dvc = UNIFORM.numpy(), None
        else:
            v, j = FIELD.velocity_and_jacobian(s[i, :2])
            vc, dvc = v.numpy(), j.numpy()
        ref = _paper_dynamics(s[i].numpy(), a[i].numpy(), vc, dvc, eps)
        np.testing.assert_allclose(got[i].numpy(), ref, rtol=0, atol=1e-12)
    if eps > 0:  # a small, but real, model change
        diff = (got - CyberShip2().dynamics(s, a, current=CURRENTS[current])).abs().max()
        assert 1e-6 < float(diff) < 0.1


def test_work_energy_identity_pointwise(ship):
    """d/dt KE = grad KE . s_dot = nu^T (tau - D nu): C_RB, C_A skew (random states, thrust)."""
    s = random_states(16, seed=4, vmin=0.0, vmax=1.5)
    a = random_thrust(16, seed=5)
    grad_ke = torch.func.vmap(torch.func.grad(ship.kinetic_energy))(s)
    power = (grad_ke * ship.dynamics(s, a)).sum(-1)
    nu = s[:, 3:].numpy()
    expected = [x @ (_paper_tau(f) - _paper_D(x) @ x) for x, f in zip(nu, a.numpy())]
    np.testing.assert_allclose(power.numpy(), expected, rtol=1e-12, atol=1e-12)
    # and the kinetic energy itself is 0.5 nu^T (M_RB + M_A) nu
    M = sum(_paper_M())
    np.testing.assert_allclose(
        ship.kinetic_energy(s).numpy(), [0.5 * x @ M @ x for x in nu], rtol=1e-14
    )


@pytest.mark.parametrize("thrust", [(0.0, 0.0, 0.0), (1.0, 3.0, 5.0)])
def test_work_energy_identity_along_rk4_trajectory(ship, thrust):
    """Central FD of kinetic_energy along an RK4 trajectory equals nu^T (tau - D nu)."""
    h = 0.01
    s0 = t64(0.0, 0.0, 0.2, 0.9, -0.3, 0.4)
    a = t64(*thrust)
    traj = rollout(ship, s0, a, h, 300)
    ke = ship.kinetic_energy(traj)
    dke = (ke[2:] - ke[:-2]) / (2 * h)
    nu = traj[1:-1, 3:].numpy()
    power = torch.tensor([x @ (_paper_tau(a.numpy()) - _paper_D(x) @ x) for x in nu], dtype=DT)
    assert rel_err(dke, power) < 1e-4


def test_damping_is_indefinite_near_rest_and_energy_can_rise(ship):
    """Documents a property of the identified model, not a bug: D(0) is not positive definite.

    Sym part of the sway-yaw block of D(0): [[-Y_v, -(Y_r + N_v)/2], [., -N_r]] =
    [[0.88965, 3.609], [3.609, 1.9]], determinant 1.69 - 13.03 < 0.  At nu = (0, 0.05, -0.05)
    nu^T D nu < 0, so with zero thrust the kinetic energy *increases* for a while.
    """
    D0 = _paper_D(np.zeros(3))
    assert D0[1, 2] == pytest.approx(7.25) and D0[2, 1] == pytest.approx(-0.0313)
    eig = np.linalg.eigvalsh(0.5 * (D0 + D0.T))
    assert eig.min() < -2.0 and eig.max() > 5.0  # indefinite, by a wide margin
    nu = np.array([0.0, 0.05, -0.05])
    assert nu @ _paper_D(nu) @ nu < 0
    s = t64(0.0, 0.0, 0.0, *nu)
    zero = torch.zeros(3, dtype=DT)
    grad_ke = torch.func.grad(ship.kinetic_energy)(s)
    assert float(grad_ke @ ship.dynamics(s, zero)) > 0  # dKE/dt > 0 with no thrust
    traj = rollout(ship, s, zero, 0.05, 10)
    ke = ship.kinetic_energy(traj)
    assert bool((ke[1:] > ke[:-1]).all())  # it really rises along the RK4 trajectory
    # at cruising speed the quadratic terms dominate and D is positive again
    for fast in ([0.0, 0.3, -0.3], [1.0, 0.3, -0.3], [0.0, 0.5, 0.5]):
        Df = _paper_D(np.array(fast))
        assert np.linalg.eigvalsh(0.5 * (Df + Df.T)).min() > 0


ZERO_THRUST_STARTS = [
    (1.0, 0.0, 0.0),
    (0.5, 0.3, 0.2),
    (0.0, 0.4, -0.3),
    (-0.6, -0.2, 0.5),
    (0.0, 0.05, -0.05),  # the indefinite case: energy first rises, still decays in the end
    (0.0, 0.1, -0.2),
]


def test_zero_thrust_speed_decays_over_a_long_run(ship):
    s0 = torch.zeros(len(ZERO_THRUST_STARTS), 6, dtype=DT)
    s0[:, 2] = torch.linspace(-2.0, 2.0, len(ZERO_THRUST_STARTS))
    s0[:, 3:] = torch.tensor(ZERO_THRUST_STARTS, dtype=DT)
    traj = rollout(ship, s0, torch.zeros(3, dtype=DT), 0.25, 400)  # 100 s
    speed = traj[..., 3:].norm(dim=-1)  # [401, B]
    every_10s = speed[::40]
    assert bool((every_10s[1:] < every_10s[:-1]).all())
    assert bool((speed[-1] < 0.03 * speed[0]).all()), speed[-1] / speed[0]


@pytest.mark.parametrize("nu0", [(1.0, 0.0, 0.0), (-0.8, 0.0, 0.0), (0.5, 0.3, 0.2), (0.0, 0.4, -0.3)])
def test_kinetic_energy_falls_monotonically_where_damping_dissipates(ship, nu0):
    s0 = t64(0.0, 0.0, 0.5, *nu0)
    traj = rollout(ship, s0, torch.zeros(3, dtype=DT), 0.1, 200)
    # precondition, checked rather than assumed: nu^T D nu > 0 along the whole path
    assert bool((nu_D_nu(traj[:, 3:]) > 0).all())
    ke = ship.kinetic_energy(traj)
    assert bool((ke[1:] < ke[:-1]).all())
    if nu0[1] == nu0[2] == 0.0:  # pure surge stays pure surge, exactly
        assert bool((traj[:, 4:] == 0).all()) and bool((traj[:, 2] == 0.5).all())


def _steady_surge_speed() -> float:
    """Positive real root of X_uuu u^3 + X_|u|u u^2 + X_u u + 16 = 0 (u > 0), cross-checked."""
    roots = np.roots([P.X_uuu, P.X_uu, P.X_u, 16.0])
    pos = [z.real for z in roots if abs(z.imag) < 1e-12 and z.real > 0]
    assert len(pos) == 1
    lo, hi = 0.0, 5.0  # bisection of g(u) = 16 + (X_u + X_uu u + X_uuu u^2) u, decreasing
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if 16 + (P.X_u + P.X_uu * mid + P.X_uuu * mid**2) * mid > 0 else (lo, mid)
    assert abs(pos[0] - lo) < 1e-12
    return pos[0]


@pytest.mark.parametrize("u0", [0.0, 2.0])
def test_steady_surge_with_both_mains_at_full_thrust(ship, u0):
    u_star = _steady_surge_speed()
    assert 1.29 < u_star < 1.31  # DESIGN.md sanity number
    s0 = t64(0.0, 0.0, 0.0, u0, 0.0, 0.0)
    traj = rollout(ship, s0, t64(0.0, 8.0, 8.0), 0.1, 300)  # 30 s >> time constant ~0.8 s
    assert abs(float(traj[-1, 3]) - u_star) < 1e-10
    assert bool((traj[:, [1, 2, 4, 5]] == 0).all())  # y, psi, v, r exactly 0
    assert float(traj[-1, 0]) > 25.0


def _sway_yaw_linearisation(P: CyberShip2Params, u0: float) -> np.ndarray:
    """d(v_dot, r_dot)/d(v, r) at (u0, v = 0, r = 0) with no current, written out by hand.

    At v = r = 0 every |v|, |r| damping term and its derivative vanish, so
    M22 [v_dot, r_dot] = K(u0) [v, r] with the Munk moment (Y_vdot - X_udot) u0 v in yaw:
    """
    M22 = np.array([[P.m - P.Y_vdot, P.m * P.x_g - P.Y_rdot], [P.m * P.x_g - P.N_vdot, P.I_z - P.N_rdot]])
    K = np.array([
        [P.Y_v, (P.X_udot - P.m) * u0 + P.Y_r],
        [P.N_v + (P.Y_vdot - P.X_udot) * u0, P.N_r + (0.5 * (P.N_vdot + P.Y_rdot) - P.m * P.x_g) * u0],
    ])
    return np.linalg.solve(M22, K)


def test_straight_line_is_stable_at_rest_and_unstable_at_speed(ship):
    """Cybership II with Skjetne et al.'s coefficients is directionally unstable: the sway-yaw
    block's determinant changes sign at a surge speed u_c ~ 0.031 m/s (root of det K(u) = 0, a
    quadratic),
    and at 1 m/s one eigenvalue is ~ +1.4 /s (a 0.7 s time constant, close to the MPC's
    dt = 0.5 s).  This is why the MPC must steer all the time and why its SQP sees strongly
    nonconvex plans; the test pins it so that a changed coefficient cannot hide."""
    P = CyberShip2Params()
    for u0 in (0.0, 0.3, 1.0, 1.3):
        jac = torch.func.jacrev(ship.dynamics)(t64(0.0, 0.0, 0.0, u0, 0.0, 0.0), t64(0.0, 0.0, 0.0))
        np.testing.assert_allclose(jac[4:, 4:].numpy(), _sway_yaw_linearisation(P, u0), rtol=1e-12, atol=1e-12)
    # det K(u) = a u^2 + b u + c: the critical surge speed from the hand-written coefficients
    k12 = (P.X_udot - P.m, P.Y_r)
    k21 = (P.Y_vdot - P.X_udot, P.N_v)
    k22 = (0.5 * (P.N_vdot + P.Y_rdot) - P.m * P.x_g, P.N_r)
    a, b = -k12[0] * k21[0], P.Y_v * k22[0] - k12[0] * k21[1] - k12[1] * k21[0]
    c = P.Y_v * k22[1] - k12[1] * k21[1]
    u_c = max(np.roots([a, b, c]).real)
    assert 0.025 < u_c < 0.035  # 0.031 m/s
    eig = lambda u: np.linalg.eigvals(_sway_yaw_linearisation(P, u)).real.max()  # noqa: E731
    assert eig(0.0) < 0 and eig(0.9 * u_c) < 0 < eig(1.1 * u_c)
    assert 1.35 < eig(1.0) < 1.45  # 1.393
    # the nonlinear consequence: at full ahead a 0.01 rad/s yaw-rate disturbance grows into a
    # turn (the |v|v and |r|r damping bound it), with no rudder action at all
    u_star = _steady_surge_speed()
    traj = rollout(ship, t64(0.0, 0.0, 0.0, u_star, 0.0, 0.01), t64(0.0, 8.0, 8.0), 0.1, 200)
    assert float(traj[-1, 5]) > 30 * 0.01 and float(traj[-1, 3]) < 0.7 * u_star  # measured: 0.60 rad/s, 0.69 m/s


MIRROR = t64(1.0, -1.0, -1.0, 1.0, -1.0, -1.0)


def mirror_thrust(a: torch.Tensor) -> torch.Tensor:
    return torch.stack((-a[..., 0], a[..., 2], a[..., 1]), dim=-1)


@pytest.mark.parametrize("failed", [None, 2])
@pytest.mark.parametrize("with_current", [False, True])
def test_mirror_symmetry(ship, with_current, failed):
    """(y, psi, v, r, f1) -> -, f2 <-> f3 (and failure 2 <-> 3, v_c,y -> -v_c,y, wind Y, N -> -)."""
    s = random_states(20, seed=6, vmin=0.0, vmax=1.2)
    a = random_thrust(20, seed=7)
    wind = t64(0.3, -0.2, 0.05)
    cur = t64(0.15, 0.1) if with_current else None
    m_cur = cur * t64(1.0, -1.0) if with_current else None
    m_failed = {None: None, 2: 3}[failed]
    m_wind = wind * t64(1.0, -1.0, -1.0)
    f = ship.dynamics(s, a, current=cur, tau_wind=wind, failed=failed)
    f_m = ship.dynamics(s * MIRROR, mirror_thrust(a), current=m_cur, tau_wind=m_wind, failed=m_failed)
    assert not torch.allclose(f, f_m)  # the map is not trivial...
    assert torch.allclose(f_m, f * MIRROR, rtol=0, atol=1e-12)  # ...but a symmetry
    kw = dict(dt=0.5, substeps=2)
    nxt = ship.step(s, a, current=cur, tau_wind=wind, failed=failed, **kw)
    nxt_m = ship.step(s * MIRROR, mirror_thrust(a), current=m_cur, tau_wind=m_wind, failed=m_failed, **kw)
    assert torch.allclose(nxt_m, nxt * MIRROR, rtol=0, atol=1e-12)


@pytest.mark.parametrize("k", [1, 2, 3])
def test_failed_thruster_gives_no_force(ship, k):
    a = random_thrust(10, seed=8) + t64(0.5, 0.5, 0.5)  # every thruster nonzero
    zeroed = a.clone()
    zeroed[:, k - 1] = 0.0
    tau_failed = ship.allocate(a, failed=k)
    assert torch.equal(tau_failed, ship.allocate(zeroed))
    assert (tau_failed - ship.allocate(a)).abs().max() > 0.1  # a failure is not a no-op
    other = a.clone()
    other[:, k - 1] = torch.linspace(-50.0, 50.0, 10, dtype=DT)
    s = random_states(10, seed=9)
    for cur in (None, UNIFORM, FIELD):
        f = ship.dynamics(s, a, current=cur, failed=k)
        assert torch.equal(f, ship.dynamics(s, other, current=cur, failed=k))
        assert torch.equal(f, ship.dynamics(s, zeroed, current=cur))
    nxt = ship.step(s, a, 0.5, failed=k)
    assert torch.equal(nxt, ship.step(s, other, 0.5, failed=k))
    _, _, B = ship.step_jacobian(s, a, 0.5, failed=k)
    assert bool((B[..., k - 1] == 0).all()) and B.abs().max() > 0


@pytest.mark.parametrize("bad", [0, 4, -1, "a", True, False, 1.0, 2.0])
def test_unknown_failed_raises(ship, bad):
    s, a = random_states(1, 0)[0], random_thrust(1, 0)[0]
    with pytest.raises(ValueError, match="failed"):
        ship.allocate(a, failed=bad)
    with pytest.raises(ValueError, match="failed"):
        ship.dynamics(s, a, failed=bad)
    with pytest.raises(ValueError, match="failed"):
        ship.step(s, a, 0.5, failed=bad)
    with pytest.raises(ValueError, match="failed"):
        ship.step_jacobian(s, a, 0.5, failed=bad)


@pytest.mark.parametrize("current", ["none", "uniform"])
def test_rk4_global_error_is_fourth_order(ship, current):
    """Global error at T = 5 s vs a 640-step reference; |u_r|, |v_r|, |r| >= 0.18 on the path."""
    cur = None if current == "none" else t64(0.2, -0.1)
    s0 = t64(0.0, 0.0, -0.5, 0.6, 0.3, -0.2)
    a = t64(-1.0, 3.0, 6.0)
    T = 5.0
    ref_traj = rollout(ship, s0, a, T / 640, 640, current=cur)
    vc = torch.zeros(2, dtype=DT) if cur is None else cur
    assert float(relative_velocity(ref_traj, vc).abs().min()) > 0.15  # no |.| kink crossed
    ns = np.array([10, 20, 40, 80])
    errs = []
    for n in ns:
        s = s0
        for _ in range(n):
            s = ship.step(s, a, T / n, current=cur)
        errs.append(float((s - ref_traj[-1]).abs().max()))
    slope = np.polyfit(np.log(T / ns), np.log(errs), 1)[0]
    assert 3.7 < slope < 4.3, (slope, errs)
    assert errs[-1] > 1e3 * 1e-15 * float(ref_traj[-1].abs().max())  # above rounding


def test_uniform_current_galilean_invariance(ship):
    """Uniform current: nu_r_dot = f_0(nu_r) and eta_dot = J nu_r + v_c (exact, pointwise)."""
    s = random_states(16, seed=10, vmin=0.0, vmax=1.0)
    a = random_thrust(16, seed=12)
    vc = t64(0.25, -0.15)
    f = ship.dynamics(s, a, current=vc)
    nu_r = relative_velocity(s, vc)
    s_rel = torch.cat((s[:, :3], nu_r), dim=-1)
    f0 = ship.dynamics(s_rel, a)
    # d/dt nu_c = dJ^T/dpsi r v_c
    c, sn = rot(s[:, 2])
    r = s[:, 5]
    nu_c_dot = torch.stack(
        ((-sn * vc[0] + c * vc[1]) * r, (-c * vc[0] - sn * vc[1]) * r, torch.zeros_like(r)), -1
    )
    assert torch.allclose(f[:, 3:] - nu_c_dot, f0[:, 3:], rtol=0, atol=1e-12)
    assert torch.allclose(f[:, :2], f0[:, :2] + vc, rtol=0, atol=1e-12)
    assert torch.equal(f[:, 2], f0[:, 2])


def test_ship_at_rest_drifts_with_uniform_current(ship):
    vc = t64(0.2, -0.1, -0.15, 0.25).reshape(2, 2)
    s = torch.zeros(2, 6, dtype=DT)
    s[1, 2] = 1.0
    traj = rollout(ship, s, torch.zeros(3, dtype=DT), 0.5, 600, current=vc)  # 300 s
    err0 = float((earth_velocity(traj[0]) - vc).norm(dim=-1).min())
    assert err0 > 0.15  # starts at rest: moving relative to the water
    assert float((earth_velocity(traj[-1]) - vc).norm(dim=-1).max()) < 2e-3
    assert float(relative_velocity(traj[-1], vc).abs().max()) < 2e-3
    assert float(traj[-1, :, 5].abs().max()) < 1e-5


# =========================================================================== derivatives
def _fns(ship, kind: str, cur, dt: float = 0.1, substeps: int = 1):
    if kind == "dynamics":
        return lambda s, a: ship.dynamics(s, a, current=cur)
    return lambda s, a: ship.step(s, a, dt, current=cur, substeps=substeps)


def _fd_both(f, s, a):
    return fd_jacobian(lambda x: f(x, a), s), fd_jacobian(lambda x: f(s, x), a)


def _assert_away_from_kinks(s, cur):
    vc = torch.zeros(2, dtype=DT) if cur is None else (
        cur if isinstance(cur, torch.Tensor) else FIELD.velocity(s[..., :2])
    )
    assert float(relative_velocity(s, vc).abs().min()) > 0.1


@pytest.mark.parametrize("current", ["none", "uniform", "field"])
@pytest.mark.parametrize("kind", ["dynamics", "step"])
def test_autograd_and_torch_func_jacobians_match_fd(ship, kind, current):
    cur = CURRENTS[current]
    s, a = random_states(6, seed=13), random_thrust(6, seed=14)
    _assert_away_from_kinks(s, cur)
    f = _fns(ship, kind, cur)
    fd_s, fd_a = _fd_both(f, s, a)
    # torch.func, batched
    for jac in (torch.func.jacrev, torch.func.jacfwd):
        Js, Ja = torch.func.vmap(jac(f, argnums=(0, 1)))(s, a)
        assert rel_err(Js, fd_s) <= FD_TOL and rel_err(Ja, fd_a) <= FD_TOL
    # torch.autograd.functional, one point at a time
    for i in range(len(s)):
        Js, Ja = torch.autograd.functional.jacobian(f, (s[i], a[i]))
        assert rel_err(Js, fd_s[i]) <= FD_TOL and rel_err(Ja, fd_a[i]) <= FD_TOL
    # the current matters (so a solver ignoring it would fail this test)
    if cur is not None:
        fd_s0, _ = _fd_both(_fns(ship, kind, None), s, a)
        assert rel_err(fd_s, fd_s0) > 1e-3


@pytest.mark.parametrize("failed", [None, 1, 2, 3])
@pytest.mark.parametrize("substeps", [1, 3])
def test_step_jacobian_matches_fd(ship, substeps, failed):
    s, a = random_states(8, seed=19), random_thrust(8, seed=20)
    dt = 0.5
    nxt, A, B = ship.step_jacobian(s, a, dt, failed=failed, substeps=substeps)
    g = lambda s_, a_: ship.step(s_, a_, dt, failed=failed, substeps=substeps)  # noqa: E731
    assert torch.allclose(nxt, g(s, a), rtol=0, atol=1e-14)
    fd_s, fd_a = _fd_both(g, s, a)
    assert rel_err(A, fd_s) <= FD_TOL and rel_err(B, fd_a) <= FD_TOL


@pytest.mark.parametrize("failed", [None, 2])
@pytest.mark.parametrize("substeps", [1, 3])
@pytest.mark.parametrize("current", ["uniform", "field"])
def test_step_jacobian_with_current_matches_fd(ship, current, substeps, failed):
    cur = CURRENTS[current]
    s, a = random_states(5, seed=21), random_thrust(5, seed=22)
    _assert_away_from_kinks(s, cur)
    dt = 0.1
    nxt, A, B = ship.step_jacobian(s, a, dt, current=cur, failed=failed, substeps=substeps)
    g = lambda s_, a_: ship.step(s_, a_, dt, current=cur, failed=failed, substeps=substeps)  # noqa: E731
    assert torch.allclose(nxt, g(s, a), rtol=0, atol=1e-14)
    fd_s, fd_a = _fd_both(g, s, a)
    assert rel_err(A, fd_s) <= FD_TOL and rel_err(B, fd_a) <= FD_TOL
    _, A0, _ = ship.step_jacobian(s, a, dt, failed=failed, substeps=substeps)
    assert rel_err(A, A0) > 1e-4  # the current is not ignored


SMOOTH = CyberShip2(abs_smoothing=0.01)  # the MPC's prediction model


def _states_incl_rest(n: int, seed: int) -> torch.Tensor:
    s = random_states(n, seed=seed)
    s[0, 3:] = 0.0  # at rest: |.| kinks of the exact model, smooth here
    s[1, 4:] = 0.0  # surge only (straight course)
    s[2, 3:] = t64(0.0, 1e-3, -2e-3)  # inside the smoothing band
    return s


def _kernel_derivatives(ship, s: torch.Tensor, a: torch.Tensor, w: torch.Tensor | None = None):
    """The compiled kernels' (s_next, A, B, H) as tensors."""
    out = ship.step_derivatives_np(s.numpy(), a.numpy(), 0.5, None if w is None else w.numpy())
    return tuple(None if t is None else torch.from_numpy(t) for t in out)


def _torch_func_derivatives(ship, s: torch.Tensor, a: torch.Tensor, w: torch.Tensor):
    """The oracle: (s_next, A, B, H) of the torch model's step by torch.func."""
    step = lambda s_, a_: ship.step(s_, a_, 0.5)  # noqa: E731

    def weighted(z, wk):
        return (wk * ship.step(z[:6], z[6:], 0.5)).sum()

    A, B = torch.func.vmap(torch.func.jacrev(step, argnums=(0, 1)))(s, a)
    H = torch.func.vmap(torch.func.hessian(weighted))(torch.cat((s, a), dim=1), w)
    return step(s, a), A, B, H


@pytest.mark.parametrize("eps", [0.0, 0.01])
def test_kernel_derivatives_equal_torch_func_even_at_rest(eps):
    """The SQP's compiled RK4 step, Jacobian and multiplier-weighted Hessian equal torch.func's
    derivatives of the torch model: away from the kinks, at rest (u = v = r = 0: d|z|/dz := 0,
    as autograd does), on a straight course, inside the smoothing band, at large multipliers."""
    ship = CyberShip2(abs_smoothing=eps)
    s, a = _states_incl_rest(12, seed=29), random_thrust(12, seed=30)
    s[3, 3:] = 0.0
    w = 1e3 * torch.randn(12, 6, dtype=DT, generator=torch.Generator().manual_seed(43))
    got, ref = _kernel_derivatives(ship, s, a, w), _torch_func_derivatives(ship, s, a, w)
    for name, g, r in zip(("next", "A", "B", "H"), got, ref):
        assert g.shape == r.shape, name
        assert rel_err(g, r) <= EXACT_TOL, name
    # symmetric, and the position (x, y) never meets curvature: the model does not depend on it
    assert torch.equal(got[3], got[3].transpose(-1, -2)) and bool((got[3][:, :2] == 0).all())
    nxt0, A0, B0, H0 = _kernel_derivatives(ship, s, a)  # Jacobian only
    assert H0 is None and torch.equal(A0, got[1]) and torch.equal(B0, got[2]) and torch.equal(nxt0, got[0])
    assert rel_err(torch.from_numpy(ship.step_np(s.numpy(), a.numpy(), 0.5)), ref[0]) <= EXACT_TOL


@pytest.mark.parametrize("eps", [0.0, 0.01])
def test_kernel_derivatives_match_fd(eps):
    """Independent of autograd: A, B against central differences of the kernel's own step, and
    H against central differences of w^T [A, B]."""
    ship = CyberShip2(abs_smoothing=eps)
    s = _states_incl_rest(6, seed=31) if eps > 0 else random_states(6, seed=31)
    a, w = random_thrust(6, seed=32), random_states(6, seed=33)
    _, A, B, H = _kernel_derivatives(ship, s, a, w)
    step = lambda z: torch.from_numpy(ship.step_np(z[..., :6].numpy(), z[..., 6:].numpy(), 0.5))  # noqa: E731
    z = torch.cat((s, a), dim=-1)
    assert rel_err(torch.cat((A, B), dim=-1), fd_jacobian(step, z)) <= FD_TOL

    def weighted_jacobian(z_):
        _, A_, B_, _ = _kernel_derivatives(ship, z_[..., :6].contiguous(), z_[..., 6:].contiguous())
        return (w.unsqueeze(-1) * torch.cat((A_, B_), dim=-1)).sum(-2)

    assert rel_err(H, fd_jacobian(weighted_jacobian, z)) <= FD_TOL


# =========================================================================== bad input
S6, A3 = t64(0.0, 0.0, 0.1, 0.5, 0.2, 0.1), t64(0.5, 3.0, 4.0)
NAN_STATE = t64(0.0, float("nan"), 0.0, 0.5, 0.0, 0.0)
INF_STATE = t64(0.0, 0.0, 0.0, float("inf"), 0.0, 0.0)

BAD_INPUTS = {
    "state[5]": (lambda sh: sh.dynamics(torch.zeros(5, dtype=DT), A3), "state"),
    "state[5] step": (lambda sh: sh.step(torch.zeros(5, dtype=DT), A3, 0.5), "state"),
    "state[5] step_jacobian": (lambda sh: sh.step_jacobian(torch.zeros(5, dtype=DT), A3, 0.5), "state"),
    "state[]": (lambda sh: sh.dynamics(torch.tensor(1.0, dtype=DT), A3), "state"),
    "thrust[2]": (lambda sh: sh.dynamics(S6, torch.zeros(2, dtype=DT)), "thrust"),
    "thrust[2] step": (lambda sh: sh.step(S6, torch.zeros(2, dtype=DT), 0.5), "thrust"),
    "thrust[2] allocate": (lambda sh: sh.allocate(torch.zeros(2, dtype=DT)), "thrust"),
    "thrust[2] step_jacobian": (lambda sh: sh.step_jacobian(S6, torch.zeros(2, dtype=DT), 0.5), "thrust"),
    "current[3]": (lambda sh: sh.dynamics(S6, A3, current=torch.zeros(3, dtype=DT)), "current"),
    "current[3] step": (lambda sh: sh.step(S6, A3, 0.5, current=torch.zeros(3, dtype=DT)), "current"),
    "tau_wind[2]": (lambda sh: sh.dynamics(S6, A3, tau_wind=torch.zeros(2, dtype=DT)), "tau_wind"),
    "nan state": (lambda sh: sh.dynamics(NAN_STATE, A3), "state"),
    "inf state": (lambda sh: sh.dynamics(INF_STATE, A3), "state"),
    "nan state step": (lambda sh: sh.step(NAN_STATE, A3, 0.5), "state"),
    "inf state step_jacobian": (lambda sh: sh.step_jacobian(INF_STATE, A3, 0.5), "state"),
    "nan state step_jacobian current": (
        lambda sh: sh.step_jacobian(NAN_STATE, A3, 0.5, current=UNIFORM), "state"),
    "nan state kinetic_energy": (lambda sh: sh.kinetic_energy(NAN_STATE), "state"),
    "inf thrust": (lambda sh: sh.dynamics(S6, t64(float("inf"), 0.0, 0.0)), "thrust"),
    "nan current step": (lambda sh: sh.step(S6, A3, 0.5, current=t64(float("nan"), 0.0)), "current"),
    "dt=0": (lambda sh: sh.step(S6, A3, 0.0), "dt"),
    "dt<0": (lambda sh: sh.step(S6, A3, -0.1), "dt"),
    "dt=inf": (lambda sh: sh.step(S6, A3, float("inf")), "dt"),
    "dt=nan": (lambda sh: sh.step(S6, A3, float("nan")), "dt"),
    "dt=0 step_jacobian": (lambda sh: sh.step_jacobian(S6, A3, 0.0), "dt"),
    "dt<0 step_jacobian current": (lambda sh: sh.step_jacobian(S6, A3, -1.0, current=UNIFORM), "dt"),
    "substeps=0": (lambda sh: sh.step(S6, A3, 0.5, substeps=0), "substeps"),
    "substeps=1.5": (lambda sh: sh.step(S6, A3, 0.5, substeps=1.5), "substeps"),
    "substeps=True": (lambda sh: sh.step(S6, A3, 0.5, substeps=True), "substeps"),
    "substeps=0 step_jacobian": (lambda sh: sh.step_jacobian(S6, A3, 0.5, substeps=0), "substeps"),
    "substeps=0 step_jacobian current": (
        lambda sh: sh.step_jacobian(S6, A3, 0.5, current=UNIFORM, substeps=0), "substeps"),
    # step_jacobian's torch.func fallback (with a current) validates like step does
    "nan current step_jacobian": (
        lambda sh: sh.step_jacobian(S6, A3, 0.5, current=t64(float("nan"), 0.0)), "current"),
    "current[3] step_jacobian": (
        lambda sh: sh.step_jacobian(S6, A3, 0.5, current=torch.zeros(3, dtype=DT)), "current"),
    "nan tau_wind step_jacobian current": (
        lambda sh: sh.step_jacobian(S6, A3, 0.5, current=UNIFORM, tau_wind=t64(float("nan"), 0, 0)),
        "tau_wind"),
    "tau_wind[2] step_jacobian current": (
        lambda sh: sh.step_jacobian(S6, A3, 0.5, current=UNIFORM, tau_wind=torch.zeros(2, dtype=DT)),
        "tau_wind"),
    "abs_smoothing<0": (lambda sh: CyberShip2(abs_smoothing=-0.01), "abs_smoothing"),
    "abs_smoothing nan": (lambda sh: CyberShip2(abs_smoothing=float("nan")), "abs_smoothing"),
}


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_input_raises_valueerror_naming_argument(ship, case):
    call, name = BAD_INPUTS[case]
    with pytest.raises(ValueError, match=name):
        call(ship)


# =========================================================================== batching
@pytest.mark.parametrize("batch", [(7,), (3, 4)])
def test_batched_shapes_broadcast_with_single_thrust(ship, batch):
    n = math.prod(batch)
    s = random_states(n, seed=23).reshape(*batch, 6)
    a = A3
    f = ship.dynamics(s, a)
    nxt = ship.step(s, a, 0.5, substeps=2)
    nj, As, Bs = ship.step_jacobian(s, a, 0.5, substeps=2)
    nc, Ac, Bc = ship.step_jacobian(s, a, 0.5, current=UNIFORM)
    assert f.shape == nxt.shape == nj.shape == nc.shape == (*batch, 6)
    assert As.shape == Ac.shape == (*batch, 6, 6)
    assert Bs.shape == Bc.shape == (*batch, 6, 3)
    assert ship.allocate(a.expand(*batch, 3)).shape == (*batch, 3)
    assert ship.kinetic_energy(s).shape == batch
    assert ship.dynamics(s, a, current=FIELD).shape == (*batch, 6)
    # batched = one at a time
    flat = s.reshape(n, 6)
    for i in (0, n - 1):
        idx = np.unravel_index(i, batch)
        assert torch.allclose(f[idx], ship.dynamics(flat[i], a), rtol=0, atol=1e-15)
        assert torch.allclose(nxt[idx], ship.step(flat[i], a, 0.5, substeps=2), rtol=0, atol=1e-15)
        _, A1, B1 = ship.step_jacobian(flat[i], a, 0.5, substeps=2)
        assert torch.allclose(As[idx], A1, rtol=0, atol=1e-14)
        assert torch.allclose(Bs[idx], B1, rtol=0, atol=1e-14)


def test_batched_thrust_per_state(ship):
    s, a = random_states(6, seed=24).reshape(2, 3, 6), random_thrust(6, seed=25).reshape(2, 3, 3)
    f = ship.dynamics(s, a)
    for i in range(2):
        for j in range(3):
            assert torch.allclose(f[i, j], ship.dynamics(s[i, j], a[i, j]), rtol=0, atol=1e-15)


@pytest.mark.parametrize(
    "fn", ["dynamics", "step", "step_jacobian", "step_jacobian_current"]
)
def test_single_state_broadcasts_with_batched_thrust(ship, fn):
    a = random_thrust(4, seed=26)
    call = {
        "dynamics": lambda a_: ship.dynamics(S6, a_),
        "step": lambda a_: ship.step(S6, a_, 0.5),
        "step_jacobian": lambda a_: torch.cat(ship.step_jacobian(S6, a_, 0.5)[1:], dim=-1),
        "step_jacobian_current": lambda a_: torch.cat(
            ship.step_jacobian(S6, a_, 0.5, current=UNIFORM)[1:], dim=-1
        ),
    }[fn]
    out = call(a)
    assert out.shape[0] == 4
    for i in range(4):
        assert torch.allclose(out[i], call(a[i]), rtol=0, atol=1e-14)


@pytest.mark.parametrize("fn", ["dynamics", "step", "step_jacobian", "step_jacobian_wind"])
def test_single_state_broadcasts_with_batched_current(ship, fn):
    scale = torch.linspace(0.5, 2.0, 4, dtype=DT)[:, None]
    cur, wind = UNIFORM * scale, t64(0.2, -0.3, 0.1) * scale  # [4, 2], [4, 3]
    call = {
        "dynamics": lambda i: ship.dynamics(S6, A3, current=cur[i]),
        "step": lambda i: ship.step(S6, A3, 0.5, current=cur[i]),
        "step_jacobian": lambda i: ship.step_jacobian(S6, A3, 0.5, current=cur[i])[1],
        "step_jacobian_wind": lambda i: ship.step_jacobian(
            S6, A3, 0.5, current=UNIFORM, tau_wind=wind[i])[1],
    }[fn]
    out = call(slice(None))
    assert out.shape[0] == 4
    for i in range(4):
        assert torch.allclose(out[i], call(i), rtol=0, atol=1e-14)


@pytest.mark.parametrize("fn", ["dynamics", "step", "step_jacobian"])
def test_float32_input_is_computed_in_float64(ship, fn):
    """float32 input is cast first (not computed partly in float32, nor a dtype error)."""
    s, a = random_states(3, seed=27), random_thrust(3, seed=28)
    s32, a32 = s.float(), a.float()
    call = {
        "dynamics": lambda s_, a_: ship.dynamics(s_, a_),
        "step": lambda s_, a_: ship.step(s_, a_, 0.5),
        "step_jacobian": lambda s_, a_: ship.step_jacobian(s_, a_, 0.5)[1],
    }[fn]
    got, ref = call(s32, a32), call(s32.double(), a32.double())
    assert got.dtype == DT
    assert torch.allclose(got, ref, rtol=0, atol=1e-14)


# =========================================================================== numpy hot path
@pytest.mark.parametrize("eps", [0.0, 0.01])
def test_kernels_take_strided_broadcast_and_batched_inputs(eps):
    """The kernels' rows from non-contiguous, broadcast, single and 3-d batch inputs equal the
    contiguous rows' (and so torch.func's, above)."""
    ship = CyberShip2(abs_smoothing=eps)
    s, a = random_states(60, seed=51).numpy(), random_thrust(60, seed=52).numpy()
    s[:6, 3:] = 0.0
    w = 1e3 * np.random.default_rng(53).standard_normal((60, 6))
    ref = ship.step_derivatives_np(s, a, 0.5, w)
    sv, a1 = s[::2], a[0]
    assert np.array_equal(ship.step_np(sv, a1, 0.5), ship.step_np(np.ascontiguousarray(sv), np.tile(a1, (30, 1)), 0.5))
    g3 = ship.step_derivatives_np(s.reshape(3, 20, 6), a.reshape(3, 20, 3), 0.5, w.reshape(3, 20, 6))
    assert g3[1].shape == (3, 20, 6, 6) and g3[3].shape == (3, 20, 9, 9)
    for g, r in zip(g3, ref):
        assert np.array_equal(g.reshape(r.shape), r)
    assert ship.step_np(s[0], a[0], 0.5).shape == (6,)
    one = ship.step_derivatives_np(s[7], a[7], 0.5, w[7])
    assert all(np.array_equal(g, r[7]) for g, r in zip(one, ref))


@pytest.mark.parametrize("eps", [0.0, 0.01])
@pytest.mark.parametrize("substeps", [1, 10])
def test_compiled_plant_equals_torch_step_with_the_current_field(eps, substeps):
    """The plant's compiled integrator (the environment's) is :meth:`CyberShip2.step` with the
    RBF current evaluated at every RK4 stage and the wind in tau, to rounding; without a
    current it is the plain model's step; at rest too (the |.| kinks)."""
    ship = CyberShip2(abs_smoothing=eps)
    from torchship.environment import CurrentField as RBFField

    field = RBFField.random(7, n=3)
    s, a = random_states(40, seed=61), random_thrust(40, seed=62)
    s[:5, 3:] = 0.0
    s[:, 0], s[:, 1] = 20.0 + 5.0 * s[:, 0], 5.0 + 4.0 * s[:, 1]  # where the field's centres are
    w = 0.3 * torch.randn(40, 3, generator=torch.Generator().manual_seed(63), dtype=torch.float64)
    for i in range(40):
        ref = ship.step(s[i], a[i], 0.5, current=field, tau_wind=w[i], substeps=substeps).numpy()
        got = ship.plant_step_np(s[i].numpy(), a[i].numpy(), 0.5, current_rbf=field.rbf_arrays(),
                                 tau_wind=w[i].numpy(), substeps=substeps)
        assert np.abs(got - ref).max() <= 1e-13 * max(1.0, float(np.abs(ref).max()))
        bare = ship.plant_step_np(s[i].numpy(), a[i].numpy(), 0.5, substeps=substeps)
        assert np.abs(bare - ship.step(s[i], a[i], 0.5, substeps=substeps).numpy()).max() <= 1e-13
    # the field matters: the same step without it differs
    assert np.abs(got - bare).max() > 1e-6
