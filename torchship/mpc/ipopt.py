r"""The scenario-tree NLP (paper eq. MPC) in CasADi, solved by IPOPT: the MPC's fallback solver
and the benchmarks' peer.

.. math::

    \min \sum_k \Big[\sum_{i<N} \gamma^i \big(\|x_{k,i} - x_{ref}\|^2_{W_k} + \|u_{k,i}\|^2_{R_k}\big)
        + \gamma^N \big(\|x_{k,N} - x_{ref}\|^2_{P_k} + c_k (\sqrt{\|p_{k,N} - p_{ref}\|^2 + \epsilon^2} - \epsilon)\big)\Big]
        + \sum_{k, i<N, j} \omega_j \sigma_{k,i,j} + \sum_{k,j} \omega_{f,j} \sigma_{k,N,j}

s.t. :math:`x_{k,0} = s`, :math:`x_{k,i+1} = \mathrm{RK4}(x_{k,i}, u_{n(k,i)} \odot m_{k,i}) + d` (the
smoothed-|z| model, multiple shooting, d the optional additive disturbance),
:math:`h_j(p_{k,i}) + \theta^h_{k,j} \le \sigma_{k,i,j}`, :math:`\sigma \ge 0`,
:math:`a_{min} \le u \le a_{max}` and, for Q(s, a), :math:`u_0 = a` (fixed variable bounds).
Non-anticipativity by shared input nodes, as the MPC.  Exact Hessian, IPOPT with MUMPS.
(s, theta, d) are NLP parameters; the gradient of the optimal value w.r.t. theta is
:math:`\partial_\theta (f + \lambda_g^\top g)` at the solution (envelope theorem; the bounds do
not depend on theta).  The graph is either SX with every stage's RK4 step written out
(``graph="sx"``: the fastest iterations, the benchmarks' peer) or MX calling the one SX step
function per stage (``graph="mx"``: the MPC's fallback, which runs rarely; its solvers then hold
a quarter of the memory, ``scripts/bench_ipopt_graph.py``).

The objective and the obstacle constraints are the NLP's one definition
(:meth:`ScenarioTreeNLP.objective <torchship.mpc.nlp.ScenarioTreeNLP.objective>`,
``obstacle_h``, :func:`~torchship.mpc.parameters.quadratic_terminal`) evaluated on CasADi
symbols, the vessel's forces the model's own code (``hydrodynamic_forces``, generic over torch and SX);
:func:`verify_model` checks the CasADi RK4 step against ``CyberShip2.step``.
:meth:`IpoptNLP.to_result` turns IPOPT's primal-dual point into the SQP's layout and sign
convention, so the MPC's envelope gradient and KKT sensitivities work on it unchanged.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
import scipy.linalg
import torch

from torchship.mpc._quiet import captured
from torchship.mpc.guess import heading_rollout
from torchship.mpc.nlp import ScenarioTreeNLP
from torchship.mpc.parameters import QuadraticTerminalCost, quadratic_terminal
from torchship.vessel.model import hydrodynamic_forces

__all__ = [
    "IpoptNLP", "IpoptSolution", "casadi_dynamics", "verify_model", "theta_vector", "torch_grad_vector", "THETA_PARTS",
]

# order of theta in the NLP parameter vector (after the state s); names as MPCParameters'
THETA_PARTS = ("theta_h", "state_weights", "input_weights", "terminal_cost.weights", "omega", "omega_f", "gamma",
               "terminal_cost.distance_weights")


# ---------------------------------------------------------------------------- model
def casadi_dynamics(vessel) -> ca.Function:
    """f(x [6], tau [3]) -> x_dot [6]: CyberShip2._dynamics without current, in SX."""
    p = vessel.params
    eps = vessel.abs_smoothing
    x, tau = ca.SX.sym("x", 6), ca.SX.sym("tau", 3)
    psi, u, v, r = x[2], x[3], x[4], x[5]
    c, s = ca.cos(psi), ca.sin(psi)

    def sabs(z):
        return ca.fabs(z) if eps == 0.0 else ca.sqrt(z * z + eps * eps) - eps

    au, av, ar = sabs(u), sabs(v), sabs(r)
    (n1, n2, n3), _ = hydrodynamic_forces(p, u, v, r, u, v, au, av, ar)  # the model's own lines, in SX
    minv = ca.DM(vessel.mass_inv.numpy())
    nu_dot = minv @ (tau - ca.vertcat(n1, n2, n3))
    xdot = ca.vertcat(c * u - s * v, s * u + c * v, r, nu_dot)
    return ca.Function("f", [x, tau], [xdot])


def casadi_step(vessel, dt: float) -> ca.Function:
    """F(x [6], a [3], mask [3]) -> one RK4 step of length dt with thrust a * mask held."""
    f = casadi_dynamics(vessel)
    x, a, mask = ca.SX.sym("x", 6), ca.SX.sym("a", 3), ca.SX.sym("mask", 3)
    tau = ca.DM(vessel.allocation.numpy()) @ (a * mask)
    k1 = f(x, tau)
    k2 = f(x + 0.5 * dt * k1, tau)
    k3 = f(x + 0.5 * dt * k2, tau)
    k4 = f(x + dt * k3, tau)
    return ca.Function("F", [x, a, mask], [x + (dt / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)])


def verify_model(vessel, dt: float, n: int = 500, tol: float = 1e-12, seed: int = 0) -> dict[str, float]:
    """Max abs difference of the CasADi dynamics / RK4 step against CyberShip2 at random points
    (including |z| near 0, where the smoothing matters); raises AssertionError above ``tol``."""
    rng = np.random.default_rng(seed)
    lo = np.array([-50.0, -50.0, -7.0, -0.5, -0.5, -0.6])
    hi = np.array([50.0, 50.0, 7.0, 1.5, 0.5, 0.6])
    X = lo + (hi - lo) * rng.random((n, 6))
    X[: n // 5, 3:] *= 1e-2  # near the smoothing's kink
    lo_a, hi_a = vessel.a_min.numpy(), vessel.a_max.numpy()
    A = lo_a + (hi_a - lo_a) * rng.random((n, 3))
    masks = np.stack([vessel.health(None).numpy(), vessel.health(2).numpy(), vessel.health(3).numpy()])
    Mk = masks[rng.integers(0, 3, n)]
    f, F = casadi_dynamics(vessel).map(n), casadi_step(vessel, dt).map(n)
    tau = A * Mk @ vessel.allocation.numpy().T
    ref_f = vessel.dynamics(torch.as_tensor(X), torch.as_tensor(A * Mk)).numpy()
    ref_F = vessel.step(torch.as_tensor(X), torch.as_tensor(A * Mk), dt).numpy()
    err_f = float(np.abs(np.asarray(f(X.T, tau.T)).T - ref_f).max())
    err_F = float(np.abs(np.asarray(F(X.T, A.T, Mk.T)).T - ref_F).max())
    if not (err_f <= tol and err_F <= tol):
        raise AssertionError(
            f"CasADi model differs from CyberShip2: dynamics {err_f:.3g}, RK4 step {err_F:.3g} (tol {tol:g})"
        )
    return {"dynamics_max_abs_diff": err_f, "step_max_abs_diff": err_F}


# ---------------------------------------------------------------------------- theta
def theta_vector(theta) -> np.ndarray:
    """theta flattened in THETA_PARTS order (row-major), float64."""
    if type(theta.terminal_cost) is not QuadraticTerminalCost:
        raise TypeError("the IPOPT peer models QuadraticTerminalCost only (quadratic + distance term)")
    named = dict(theta.named_parameters())
    return np.concatenate([named[k].detach().numpy().ravel() for k in THETA_PARTS])


def torch_grad_vector(theta, grads: dict[str, torch.Tensor]) -> np.ndarray:
    """Gradients {name: tensor} in THETA_PARTS order; missing entries are zeros."""
    named = dict(theta.named_parameters())
    return np.concatenate([
        (grads[k].detach() if k in grads else torch.zeros_like(named[k])).numpy().ravel() for k in THETA_PARTS
    ])


# ---------------------------------------------------------------------------- NLP
GRAPHS = ("sx", "mx")  # IpoptNLP's two CasADi graphs of the same NLP
_SHARED: dict[tuple, "IpoptNLP"] = {}  # IpoptNLP.shared's instances, by structure

@dataclass
class IpoptSolution:
    value: float
    w: np.ndarray
    lam_g: np.ndarray
    lam_x: np.ndarray
    status: str
    success: bool
    iterations: int
    seconds: float  # wall time of the solve, initial guess (rollout or shift) included
    cpu_seconds: float
    state: np.ndarray
    action: np.ndarray | None  # the fixed u_0 (Q) or None (V)
    p: np.ndarray  # the NLP parameter [s, theta, d]


class IpoptNLP:
    """The MPC's NLP in CasADi, solved by IPOPT; see the module docstring.

    Args:
        nlp: the NLP's model and data (:class:`~torchship.mpc.nlp.ScenarioTreeNLP`: tree,
            obstacles, vessel, dt, x_ref); theta is passed per solve, so the solver follows a
            theta that training changes.
        terminal_cost: the MPC's :class:`~torchship.mpc.parameters.QuadraticTerminalCost`
            (its reference and smoothing are fixed; its weights are part of theta).
        tol: IPOPT tol.  max_iter: IPOPT iteration limit.
        warm_mu: mu_init of the warm-started solver (primal-dual warm start).
        graph: ``"sx"`` (each stage's RK4 step expanded into one SX expression) or ``"mx"`` (an
            MX graph calling the SX step function per stage).  The same NLP, the same
            iterates up to rounding; SX iterates faster, MX builds faster and its solver's
            derivative functions take a fraction of the memory.
    """

    def __init__(self, nlp: ScenarioTreeNLP, terminal_cost: Any, tol: float = 1e-10, max_iter: int = 1000,
                 warm_mu: float = 1e-6, graph: str = "sx") -> None:
        if graph not in GRAPHS:
            raise ValueError(f"graph must be one of {GRAPHS}, got {graph!r}")
        self._sym = ca.SX.sym if graph == "sx" else ca.MX.sym
        if type(terminal_cost) is not QuadraticTerminalCost:
            raise TypeError("the IPOPT NLP models QuadraticTerminalCost only (quadratic + distance term), "
                            f"got {type(terminal_cost).__name__}")
        tree = nlp.tree
        self.M, self.N, self.No = M, N, No = tree.num_scenarios, tree.horizon, nlp.num_obstacles
        self.nn = nn = tree.num_nodes
        self.node_index, self.branch_index = tree.node_index, tree.branch_index
        self.health = nlp.health
        self.a_min, self.a_max = nlp.a_min, nlp.a_max
        self.x_ref = nlp.x_ref
        self.dt = nlp.dt
        self.F = casadi_step(nlp.vessel, nlp.dt)
        self.nlp, self.tree, self.centres, self.radii = nlp, tree, nlp.centres, nlp.radii
        # variable layout: X [M, N+1, 6], U [nn, 3], S [M, N+1, No] (row-major)
        nX, nU, nS = M * (N + 1) * 6, nn * 3, M * (N + 1) * No
        self.iX = np.arange(nX).reshape(M, N + 1, 6)
        self.iU = nX + np.arange(nU).reshape(nn, 3)
        self.iS = nX + nU + np.arange(nS).reshape(M, N + 1, No)
        # constraint layout: eq [M, N+1, 6] (row 0: x_0 = s, row i+1: dynamics of stage i), obs [M, N+1, No]
        nE = M * (N + 1) * 6
        self.gE = np.arange(nE).reshape(M, N + 1, 6)
        self.gO = nE + np.arange(M * (N + 1) * No).reshape(M, N + 1, No)
        self.n_w, self.n_g = nX + nU + nS, nE + M * (N + 1) * No
        self.n_theta = M * No + M * 6 + M * 3 + M * 6 + No + No + 1 + M
        self.smoothing = terminal_cost.smoothing
        self._build(terminal_cost.x_ref.numpy())
        base = {"ipopt.tol": tol, "ipopt.max_iter": max_iter, "ipopt.linear_solver": "mumps",
                "ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                # IPOPT relaxes bounds by 1e-8 by default: 126 slacks at -1e-8 times omega = 1e3
                # would lower the optimal value by 1.3e-3 (1e-5 relative) -- hold them exactly
                "ipopt.bound_relax_factor": 0.0}
        warm = dict(base, **{
            "ipopt.warm_start_init_point": "yes", "ipopt.mu_init": warm_mu,
            "ipopt.warm_start_bound_push": 1e-9, "ipopt.warm_start_bound_frac": 1e-9,
            "ipopt.warm_start_slack_bound_push": 1e-9, "ipopt.warm_start_slack_bound_frac": 1e-9,
            "ipopt.warm_start_mult_bound_push": 1e-9,
        })
        # each nlpsol generates its own derivative functions: built on first use
        self._options = {"mpc_cold": base, "mpc_warm": warm}
        self._solvers: dict[str, Any] = {}
        self.lbg = np.concatenate((np.zeros(self.gE.size), np.full(self.gO.size, -np.inf)))
        self.ubg = np.zeros(self.n_g)

    # ------------------------------------------------------------------ construction
    def _build(self, x_ref_terminal: np.ndarray) -> None:
        M, N, No = self.M, self.N, self.No
        sym = self._sym
        w = sym("w", self.n_w)
        s = sym("s", 6)
        th = sym("theta", self.n_theta)
        d_sym = sym("d", 6)
        o = 0
        parts = {}
        for name, size in (("theta_h", M * No), ("W", M * 6), ("R", M * 3), ("P", M * 6),
                           ("omega", No), ("omega_f", No), ("gamma", 1), ("C", M)):
            parts[name] = th[o:o + size]
            o += size
        # theta's parts as the NLP's definition takes them (row-major matrices, columns)
        theta = {"theta_h": ca.reshape(parts["theta_h"], No, M).T, "state_weights": ca.reshape(parts["W"], 6, M).T,
                 "input_weights": ca.reshape(parts["R"], 3, M).T, "omega": parts["omega"],
                 "omega_f": parts["omega_f"], "gamma": parts["gamma"]}
        P = ca.reshape(parts["P"], 6, M).T
        nx, nX, nU = M * (N + 1), self.iX.size, self.iU.size
        # w's blocks as the row layout's matrices (w is row-major, ca.reshape column-major)
        X = ca.reshape(w[:nX], 6, nx).T
        U = ca.reshape(w[nX:nX + nU], 3, self.nn).T
        S = ca.reshape(w[nX + nU:], No, nx).T
        f = self.nlp.objective(
            X, U, S, theta, lambda XN: quadratic_terminal(XN, x_ref_terminal, P, parts["C"], self.smoothing))
        geq = []
        for k in range(M):
            geq.append(X[k * (N + 1), :].T - s)
            for i in range(N):
                r = k * (N + 1) + i
                mask = ca.DM(self.health[self.branch_index[k, i]])
                x_next = self.F(X[r, :].T, U[int(self.node_index[k, i]), :].T, mask)
                geq.append(X[r + 1, :].T - x_next - d_sym)
        gobs = []
        if No:  # h + theta^h - sigma <= 0, row-major [M, N+1, No] as gO
            tight = self.nlp.obstacle_h(X[:, 0:2]) + self.nlp.row_weights(theta).tightening - S
            gobs.append(ca.reshape(tight.T, -1, 1))
        g = ca.vertcat(*geq, *gobs)
        p = ca.vertcat(s, th, d_sym)
        self._nlp = {"x": w, "p": p, "f": f, "g": g}
        self._theta_sym = th

    # ------------------------------------------------------------------ guesses
    def bounds(self, a: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        lbx, ubx = np.full(self.n_w, -np.inf), np.full(self.n_w, np.inf)
        lbx[self.iU], ubx[self.iU] = self.a_min, self.a_max
        lbx[self.iS], ubx[self.iS] = 0.0, np.inf
        if a is not None:
            lbx[self.iU[0]] = ubx[self.iU[0]] = a
        return lbx, ubx

    def _step(self, x: np.ndarray, u: np.ndarray, mask: np.ndarray, d: np.ndarray | None = None) -> np.ndarray:
        nxt = np.asarray(self.F(x, u, mask)).ravel()
        return nxt if d is None else nxt + d

    def _slacks(self, X: np.ndarray, theta_h: np.ndarray) -> np.ndarray:
        """max(0, h + theta_h) for X [M, N+1, 6] -> [M, N+1, No]."""
        h = self.nlp.obstacle_h(X.reshape(-1, 6)[:, :2]).reshape(*X.shape[:2], self.No)
        return np.maximum(0.0, h + theta_h[:, None, :])

    def _theta_h(self, theta: np.ndarray) -> np.ndarray:
        return theta[: self.M * self.No].reshape(self.M, self.No)

    def cold_guess(self, s: np.ndarray, a: np.ndarray | None, theta: np.ndarray, d: np.ndarray | None = None) -> np.ndarray:
        """The MPC's cold start (:func:`torchship.mpc.guess.heading_rollout`) on this NLP's model."""
        ones = np.ones(3)

        def step(x: np.ndarray, thrust: np.ndarray) -> np.ndarray:
            return np.stack([self._step(x[k], thrust[k], ones, d) for k in range(self.M)])

        X, Usc = heading_rollout(step, s, self.N, self.health[self.branch_index], self.a_min, self.a_max,
                                 self.x_ref[:2], self.centres, self.radii, self._theta_h(theta)[0], a)
        return self._pack(X, self.tree.to_nodes(Usc), self._slacks(X, self._theta_h(theta)))

    def _pack(self, X: np.ndarray, U: np.ndarray, S: np.ndarray) -> np.ndarray:
        w = np.empty(self.n_w)
        w[self.iX], w[self.iU], w[self.iS] = X, U, S
        return w

    def shifted(self, sol: IpoptSolution, s: np.ndarray, a: np.ndarray | None, theta: np.ndarray):
        """Primal-dual guess from a previous solution, shifted one stage when the state changed
        (last stage extrapolated with the model and the last input), as the MPC's warm start."""
        w, lam_g, lam_x = sol.w.copy(), sol.lam_g.copy(), sol.lam_x.copy()
        if not np.array_equal(sol.state, s):
            X, Usc = w[self.iX], w[self.iU][self.node_index]
            last = np.stack([self._step(X[k, -1], Usc[k, -1], self.health[self.branch_index[k, -1]])
                             for k in range(self.M)])
            Xn = np.concatenate((X[:, 1:], last[:, None]), axis=1)
            Un = np.concatenate((Usc[:, 1:], Usc[:, -1:]), axis=1)
            w = self._pack(Xn, self.tree.to_nodes(Un), self._slacks(Xn, self._theta_h(theta)))
            lx = lam_x[self.iU][self.node_index]
            lam_x = np.zeros(self.n_w)
            lam_x[self.iU] = self.tree.to_nodes(np.concatenate((lx[:, 1:], lx[:, -1:]), axis=1))
            lS = sol.lam_x[self.iS]
            lam_x[self.iS] = np.concatenate((lS[:, 1:], lS[:, -1:]), axis=1)
            lE, lO = lam_g[self.gE], lam_g[self.gO]
            lE = np.concatenate((lE[:, :1], lE[:, 2:], lE[:, -1:]), axis=1)  # keep the x_0 row
            lO = np.concatenate((lO[:, 1:], lO[:, -1:]), axis=1)
            lam_g = np.concatenate((lE.ravel(), lO.ravel()))
        X = w[self.iX]
        X[:, 0] = s
        w[self.iX] = X
        w[self.iS] = self._slacks(X, self._theta_h(theta))
        if a is not None:
            w[self.iU[0]] = a
        elif sol.action is not None:
            lam_x[self.iU[0]] = 0.0  # the fixed u_0's multiplier is no bound multiplier of V
        return w, lam_g, lam_x

    # ------------------------------------------------------------------ solve
    def solve(
        self, s, theta: np.ndarray, a=None, warm: IpoptSolution | None = None, disturbance=None,
        guess: tuple[np.ndarray, np.ndarray | None, np.ndarray | None] | None = None,
    ) -> IpoptSolution:
        """V(s) (a None) or Q(s, a) with the additive disturbance d (None: 0).

        The start: ``guess`` = (w, lam_g, lam_x) in this NLP's layout (warm when it has
        multipliers), else ``warm`` (a previous solution, shifted one stage), else the cold
        rollout guess.
        """
        s = np.asarray(s, dtype=float)
        a = None if a is None else np.asarray(a, dtype=float)
        d = np.zeros(6) if disturbance is None else np.asarray(disturbance, dtype=float)
        p = np.concatenate((s, theta, d))
        lbx, ubx = self.bounds(a)
        t0, c0 = time.perf_counter(), time.process_time()  # the guess (rollout or shift) included, as in the MPC
        common = dict(p=p, lbx=lbx, ubx=ubx, lbg=self.lbg, ubg=self.ubg)
        if guess is not None and guess[1] is not None:
            solver, start = self.solver_warm, dict(x0=guess[0], lam_g0=guess[1], lam_x0=guess[2])
        elif guess is not None:
            solver, start = self.solver_cold, dict(x0=guess[0])
        elif warm is None:
            solver, start = self.solver_cold, dict(x0=self.cold_guess(s, a, theta, d))
        else:
            x0, lam_g0, lam_x0 = self.shifted(warm, s, a, theta)
            solver, start = self.solver_warm, dict(x0=x0, lam_g0=lam_g0, lam_x0=lam_x0)
        with captured("ipopt"):  # CasADi's NaN warnings: the return status says it
            out = solver(**start, **common)
        stats = solver.stats()
        seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
        return IpoptSolution(
            value=float(out["f"]), w=np.asarray(out["x"]).ravel(), lam_g=np.asarray(out["lam_g"]).ravel(),
            lam_x=np.asarray(out["lam_x"]).ravel(), status=stats["return_status"], success=bool(stats["success"]),
            iterations=int(stats["iter_count"]), seconds=seconds, cpu_seconds=cpu, state=s, action=a, p=p,
        )

    # ------------------------------------------------------------------ the SQP's layout
    def guess_from(self, X: np.ndarray, U: np.ndarray, S: np.ndarray, duals: Any | None, a=None):
        """(w, lam_g, lam_x) from an SQP iterate (X [M*(N+1), 6], nodes U, slacks S and the
        QP multipliers, or None): the inverse of :meth:`to_result`."""
        M, N, No = self.M, self.N, self.No
        w = self._pack(X.reshape(M, N + 1, 6), U, S.reshape(M, N + 1, No))
        if duals is None:
            return w, None, None
        lam_g = np.zeros(self.n_g)
        lam_g[self.gE[:, 0]] = duals.lam_x0
        lam_g[self.gE[:, 1:]] = duals.lam_dyn.reshape(M, N, 6)
        lam_g[self.gO] = duals.mu_obs.reshape(M, N + 1, No)
        lam_x = np.zeros(self.n_w)
        lam_x[self.iU] = duals.z_hi - duals.z_lo
        if a is not None and duals.lam_a is not None:
            lam_x[self.iU[0]] = duals.lam_a
        lam_x[self.iS] = -duals.zeta.reshape(M, N + 1, No)
        return w, lam_g, lam_x

    def to_result(self, sol: IpoptSolution, dead_inputs: np.ndarray) -> dict[str, np.ndarray]:
        """IPOPT's primal-dual point in the SQP's layout and sign convention (see
        :mod:`torchship.mpc.subproblem`): X, U, S and the QPResult multipliers.

        IPOPT's bound multiplier is lam_x = z_hi - z_lo (and -zeta on the slacks, a fixed u_0's
        the action's multiplier).  Inputs of a dead thruster (``dead_inputs`` [nn, 3]) do not
        enter the model; the SQP holds them at 0 by an equality, so they are set to 0 here.
        """
        M, N, No = self.M, self.N, self.No
        w, lam_g, lam_x = sol.w, sol.lam_g, sol.lam_x
        U = w[self.iU].copy()
        lx = lam_x[self.iU].copy()
        lam_a = None
        if sol.action is not None:
            lam_a = lx[0].copy()
            lx[0] = 0.0
        U[dead_inputs], lx[dead_inputs] = 0.0, 0.0
        return {
            "X": w[self.iX].reshape(M * (N + 1), 6), "U": U, "S": w[self.iS].reshape(M * (N + 1), No),
            "lam_dyn": lam_g[self.gE[:, 1:]].reshape(M * N, 6), "lam_x0": lam_g[self.gE[:, 0]],
            "lam_a": lam_a, "mu_obs": lam_g[self.gO].reshape(M * (N + 1), No),
            "zeta": np.maximum(-lam_x[self.iS], 0.0).reshape(M * (N + 1), No),
            "z_lo": np.maximum(-lx, 0.0), "z_hi": np.maximum(lx, 0.0),
        }

    @classmethod
    def shared(cls, nlp: ScenarioTreeNLP, terminal_cost: Any, **options: Any) -> IpoptNLP:
        """One instance per process for every NLP of the same structure (model, tree,
        obstacles, references, options): an IPOPT solver's derivative functions take tens of
        MB, and a training run has several MPCs of one NLP (learning, terminal, clones)."""
        key = (
            nlp.dt, nlp.tree.num_scenarios, nlp.tree.robust_horizon, nlp.tree.horizon,
            nlp.health.tobytes(), nlp.x_ref.tobytes(), nlp.centres.tobytes(), nlp.radii.tobytes(),
            repr(nlp.vessel.params), nlp.vessel.abs_smoothing,
            terminal_cost.x_ref.detach().numpy().tobytes(), float(terminal_cost.smoothing),
            tuple(sorted(options.items())),
        )
        if key not in _SHARED:
            if len(_SHARED) >= 4:  # a handful of structures per process at most
                _SHARED.pop(next(iter(_SHARED)))
            _SHARED[key] = cls(nlp, terminal_cost, **options)
        return _SHARED[key]

    @property
    def solvers_built(self) -> int:
        """How many of its IPOPT solvers (cold, warm) exist: each holds its derivative functions."""
        return len(self._solvers)

    @property
    def solver_cold(self) -> Any:
        return self._solver("mpc_cold")

    @property
    def solver_warm(self) -> Any:
        return self._solver("mpc_warm")

    def _solver(self, name: str) -> Any:
        if name not in self._solvers:
            self._solvers[name] = ca.nlpsol(name, "ipopt", self._nlp, self._options[name])
        return self._solvers[name]

    def gradient(self, sol: IpoptSolution) -> np.ndarray:
        """d/dtheta [f + lam_g^T g] at the solution, in THETA_PARTS order."""
        if not hasattr(self, "_grad"):
            nlp, lam_g = self._nlp, self._sym("lam_g", self.n_g)
            lagr = nlp["f"] + ca.dot(lam_g, nlp["g"])
            self._grad = ca.Function("dL_dtheta", [nlp["x"], nlp["p"], lam_g], [ca.jacobian(lagr, self._theta_sym)])
        return np.asarray(self._grad(sol.w, sol.p, sol.lam_g)).ravel()

    def first_input(self, sol: IpoptSolution) -> np.ndarray:
        return sol.w[self.iU[0]]

    def action_jacobian_fd(self, sol: IpoptSolution, index, h: float = 1e-5) -> np.ndarray:
        """d u_0 / d theta[index] [3, len(index)] by central differences of warm re-solves."""
        theta = sol.p[6 : 6 + self.n_theta]
        cols = []
        for j in index:
            d = np.zeros_like(theta)
            d[j] = h
            up, dn = (self.solve(sol.state, theta + sg * d, sol.action, warm=sol, disturbance=sol.p[6 + self.n_theta:])
                      for sg in (1.0, -1.0))
            cols.append((self.first_input(up) - self.first_input(dn)) / (2 * h))
        return np.stack(cols, axis=1)

    # ------------------------------------------------------------------ second order
    def from_mpc(self, sol) -> tuple[np.ndarray, np.ndarray]:
        """(w, lam_g) of a torchship ``Solution`` in this NLP's layout (same sign convention)."""
        U = self.tree.to_nodes(sol.inputs.detach().numpy())
        w = self._pack(sol.states.detach().numpy(), U, sol.slacks.detach().numpy())
        lam = np.zeros(self.n_g)
        lam[self.gE[:, 0].ravel()] = sol.duals["initial_state"].numpy().ravel()
        lam[self.gE[:, 1:].ravel()] = sol.duals["dynamics"].numpy().ravel()
        lam[self.gO.ravel()] = sol.duals["obstacles"].numpy().ravel()
        return w, lam

    def reduced_hessian_min_eig(self, w: np.ndarray, p: np.ndarray, lam_g: np.ndarray, a=None,
                                tol: float = 1e-7) -> float:
        """Smallest eigenvalue of the Lagrangian Hessian on the null space of the equality and
        active (within ``tol``) constraints and bounds: < 0 at a saddle point, > 0 at a strict
        local minimum (strict complementarity assumed)."""
        if not hasattr(self, "_second"):
            nlp, lam = self._nlp, self._sym("lam", self.n_g)
            H, _ = ca.hessian(nlp["f"] + ca.dot(lam, nlp["g"]), nlp["x"])
            self._second = ca.Function("H", [nlp["x"], nlp["p"], lam], [H, ca.jacobian(nlp["g"], nlp["x"]), nlp["g"]])
        H, J, g = (np.asarray(v) for v in self._second(w, p, lam_g))
        g = g.ravel()
        rows = np.concatenate((self.gE.ravel(), [i for i in self.gO.ravel() if g[i] > -tol])).astype(int)
        lbx, ubx = self.bounds(a)
        on_bound = np.flatnonzero((w - lbx < tol) | (ubx - w < tol))
        E = np.zeros((on_bound.size, self.n_w))
        E[np.arange(on_bound.size), on_bound] = 1.0
        Z = scipy.linalg.null_space(np.vstack((J[rows], E)))
        return float(np.linalg.eigvalsh(Z.T @ H @ Z)[0]) if Z.shape[1] else float("inf")
