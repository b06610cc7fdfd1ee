r"""One solve's NLP (paper eq. MPC) as the SQP needs it, :class:`SQPProblem`: the model,
obstacles, bounds and costs on numpy float64 arrays in the QP's row layout, and what the
iteration of :mod:`torchship.mpc.sqp` evaluates at its guess z̄ = (x̄, ū).

* the linearisation (:meth:`SQPProblem.linearise`): eq. con-e for all M*N (scenario, stage)
  pairs in one batched call, :math:`x_{+} \approx A x + B u + c` with (A, B) from the analytic
  RK4 Jacobian, and the obstacle functions of eq. obs,
  :math:`h_j(p) \approx h_j(\bar p) + \nabla h_j(\bar p)^\top (p - \bar p)` (h is concave, so
  the linear constraint is an inner approximation of eq. con-si1i); a non-quadratic terminal
  cost by its gradient and PSD-clipped Hessian.  In exact mode the same RK4 pass gives the
  Lagrangian's curvature of the dynamics, :math:`-\sum_i \lambda_i \nabla^2 f_i`, and the obstacles
  add :math:`\sum_j \mu_j \nabla^2 h_j` on (x, y);
* the QP's data (:meth:`SQPProblem.qp_values`): that model around z̄ with the proximal term
  rho |z - z̄|^2 and, for a relaxed step, the fraction tau of the guess's defects
  :math:`d = \bar x_{+} - f(\bar x, \bar u)` kept, :math:`x_{+} = f + A\,dx + B\,du + \tau d`;
* the merit (:meth:`SQPProblem.merit`), the augmented Lagrangian
  :math:`\phi = \Phi + \lambda^\top c + \tfrac{\mu}{2}\|c\|^2 + \mu_h^\top \min(h + \theta^h, 0)`,
  :math:`c = x_{+} - f(x, u)`, slacks at their optimum max(0, h + theta^h), and the cost of the
  model the QP minimised (:meth:`SQPProblem.model_cost`);
* the NLP's KKT residual (:meth:`SQPProblem.kkt_residual`): stationarity of the Lagrangian of
  eq. MPC, primal feasibility, complementarity.

Everything here is numpy on ~60-row arrays, where torch's per-operation overhead was most of
an iteration's glue (measured: 2.9 -> ~1 ms per iteration); the sums over the rows are numba
kernels, each tested against a numpy reference kept in the tests (docs/design.md, "The SQP
iteration runs on numpy and compiled kernels").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from numba import njit

from torchship.mpc.nlp import ScenarioTreeNLP
from torchship.mpc.parameters import (
    QuadraticTerminalCost,
    quadratic_terminal_factor,
    quadratic_terminal_model_np,
    quadratic_terminal_np,
)
from torchship.mpc.subproblem import Multipliers, QPSubproblem

__all__ = ["SQPProblem"]

Array = np.ndarray


@dataclass
class _Linearisation:
    F: Array  # f(x̄, ū) [nd, 6]
    A: Array  # [nd, 6, 6]
    B: Array  # [nd, 6, 3]
    h: Array  # [nx, No]
    dh: Array  # [nx, No, 2]
    Vf: Array  # [M]
    dVf: Array  # [M, 6]
    d2Vf: Array  # [M, 6, 6]
    Hpsd: Array  # d2Vf clipped to PSD [M, 6, 6]
    Lt: Array  # sqrt(gamma^N / 2 * Hpsd) factor [M, 6, 6]: |Lt dx|^2 = gamma^N/2 dx^T Hpsd dx
    H: Array | None = None  # dynamics curvature [nd, 9, 9] (exact Hessian mode with duals)
    pos_diag: Array | None = None  # obstacles' curvature on (x, y) [nx, 2]
    H_convex: Array | None = None  # H projected onto the PSD cone, on demand (_convexified)


def _rowwise(Mat: Array, v: Array) -> Array:
    """[n, a, b] @ [n, b] -> [n, a]."""
    return np.einsum("nij,nj->ni", Mat, v)


# Compiled helpers of the ~60-row arrays: a numpy call on them costs a few microseconds of
# dispatch each, which summed to most of an iteration's non-QP time (measured).
@njit(cache=True)
def _quadratic_cost(X: Array, x_ref: Array, Wx: Array, U: Array, Wu: Array, S: Array, omega: Array) -> float:
    """sum Wx (X - x_ref)^2 + sum Wu U^2 + sum omega S: Phi without the terminal cost."""
    a = 0.0
    for r in range(X.shape[0]):
        for j in range(X.shape[1]):
            e = X[r, j] - x_ref[j]
            a += Wx[r, j] * e * e
    b = 0.0
    for r in range(U.shape[0]):
        for j in range(U.shape[1]):
            b += Wu[r, j] * U[r, j] * U[r, j]
    c = 0.0
    for r in range(S.shape[0]):
        for j in range(S.shape[1]):
            c += omega[r, j] * S[r, j]
    return a + b + c


@njit(cache=True)
def _defect_terms(X: Array, nxt: Array, F: Array, lam: Array) -> tuple[float, float]:
    """(lam^T c, |c|^2) of the dynamics defects c = X[nxt] - F."""
    lin = 0.0
    sq = 0.0
    for r in range(F.shape[0]):
        for j in range(F.shape[1]):
            c = X[nxt[r], j] - F[r, j]
            lin += lam[r, j] * c
            sq += c * c
    return lin, sq


_NO_HESSIAN = np.zeros((0, 9, 9))
_NO_POS_DIAG = np.zeros((0, 2))


@njit(cache=True)
def _qp_arrays(X, U, F, A, B, dVf, Hpsd, Wx, x_ref, gamma_N, Wu_node, node_of_row, prox, relax, hess, has_hess,
               pos_diag, has_pos, prev, nxt, terminal, first):
    """The QP's c, W, qx, Wu, qu of :meth:`SQPProblem.qp_values` at the guess (X, U)."""
    nx, nd, nn = X.shape[0], F.shape[0], U.shape[0]
    c = np.empty((nd, 6))
    for d in range(nd):
        rp, n = prev[d], node_of_row[d]
        for i in range(6):
            acc = F[d, i]
            for j in range(6):
                acc -= A[d, i, j] * X[rp, j]
            for j in range(3):
                acc -= B[d, i, j] * U[n, j]
            if relax != 0.0:
                acc += relax * (X[nxt[d], i] - F[d, i])
            c[d, i] = acc
    rho = np.full(nx, prox)
    for k in range(first.shape[0]):
        rho[first[k]] = 0.0
    W = np.empty((nx, 6))
    qx = np.empty((nx, 6))
    for r in range(nx):
        for j in range(6):
            W[r, j] = Wx[r, j] + rho[r]
            qx[r, j] = -2.0 * Wx[r, j] * x_ref[j] - 2.0 * rho[r] * X[r, j]
    # terminal model gamma^N [V + g^T dx + 0.5 dx^T H dx], H clipped to PSD
    for k in range(terminal.shape[0]):
        rt = terminal[k]
        for i in range(6):
            acc = 0.0
            for j in range(6):
                acc += Hpsd[k, i, j] * X[rt, j]
            qx[rt, i] += gamma_N * (dVf[k, i] - acc)
    Wu = np.empty((nn, 3))
    qu = np.empty((nn, 3))
    for n in range(nn):
        for j in range(3):
            Wu[n, j] = Wu_node[n, j] + prox
            qu[n, j] = -2.0 * prox * U[n, j]
    if has_pos:
        for r in range(nx):
            for j in range(2):
                qx[r, j] -= pos_diag[r, j] * X[r, j]
    if has_hess:  # centre 0.5 (z - z̄)^T H (z - z̄) at the guess
        z = np.empty(9)
        for d in range(nd):
            rp, n = prev[d], node_of_row[d]
            for j in range(6):
                z[j] = X[rp, j]
            for j in range(3):
                z[6 + j] = U[n, j]
            for i in range(9):
                acc = 0.0
                for j in range(9):
                    acc += hess[d, i, j] * z[j]
                if i < 6:
                    qx[rp, i] -= acc  # each state row is the "prev" of one dynamics row
                else:
                    qu[n, i - 6] -= acc
    return c, W, qx, Wu, qu


@njit(cache=True)
def _obstacle_rows(X, h, dh, theta_h):
    """The linearised obstacle constraints G_j p + g <= S: G [No * nx, 2] (obstacle-major) and
    g = h - dh . p + theta^h [nx, No]."""
    nx, No = h.shape
    G = np.empty((No * nx, 2))
    g = np.empty((nx, No))
    for o in range(No):
        for r in range(nx):
            G[o * nx + r, 0] = dh[r, o, 0]
            G[o * nx + r, 1] = dh[r, o, 1]
    for r in range(nx):
        for o in range(No):
            g[r, o] = h[r, o] - (dh[r, o, 0] * X[r, 0] + dh[r, o, 1] * X[r, 1]) + theta_h[r, o]
    return G, g


@njit(cache=True)
def _inactive_part(h: Array, theta_h: Array, mu: Array) -> float:
    """sum mu min(h + theta^h, 0): the obstacle constraints' Lagrangian term at the slacks'
    optimum S = max(h + theta^h, 0)."""
    out = 0.0
    for r in range(h.shape[0]):
        for j in range(h.shape[1]):
            v = h[r, j] + theta_h[r, j]
            if v < 0.0:
                out += mu[r, j] * v
    return out


@njit(cache=True)
def _scale_curvature(H: Array, mask: Array) -> None:
    """H <- -diag(s) H diag(s) in place, s = [1] * 6 + mask per row: the Lagrangian's sign and
    d(u * mask)/du on the thrust rows and columns."""
    n = H.shape[0]
    for r in range(n):
        for i in range(9):
            si = 1.0 if i < 6 else mask[r, i - 6]
            for j in range(9):
                sj = 1.0 if j < 6 else mask[r, j - 6]
                H[r, i, j] = -(H[r, i, j] * si * sj)


class SQPProblem:
    """One solve's NLP as the SQP needs it, numpy arrays in the QP's row layout: the model,
    obstacles and bounds of ``nlp``, the costs of ``theta`` and ``terminal_cost``, the
    disturbance d.

    Args:
        nlp: the NLP's model and data (:class:`~torchship.mpc.nlp.ScenarioTreeNLP`).
        sub: the compiled QP (its row layout).
        theta: theta's tensors by name (detached here).
        terminal_cost: the terminal cost V^f (a closed form for the paper's, torch otherwise).
        disturbance: the additive d [6] of the prediction model (None: 0).
    """

    def __init__(
        self, nlp: ScenarioTreeNLP, sub: QPSubproblem, theta: dict[str, torch.Tensor],
        terminal_cost: torch.nn.Module, disturbance: Array | None = None,
    ) -> None:
        self.nlp, self.sub, self.terminal_cost = nlp, sub, terminal_cost
        #: additive one-step disturbance d of the prediction model x+ = f(x, u) + d (0: none)
        self.disturbance = np.zeros(6) if disturbance is None else np.asarray(disturbance, dtype=float)
        th = {k: v.detach().numpy() for k, v in theta.items()}
        tree = nlp.tree
        M, N = tree.num_scenarios, tree.horizon
        self.M, self.N = M, N
        #: the row layout every array here is on (the subproblem's, the NLP's)
        self.rows = sub.rows
        # theta on the rows (the NLP's one definition, in numpy), taken once per solve
        w = nlp.row_weights(th)
        self.gamma_N = float(w.terminal_discount)
        self.Wx = np.ascontiguousarray(w.state)
        # input weights per dynamics row, then summed onto the nodes that share them
        self.Wu_row = w.input
        self.node_sum = sub.node_sum  # [nn, nd] sparse: sums dynamics rows onto their input nodes
        self.Wu_node = self.node_sum @ self.Wu_row
        self.mask_row = nlp.health[tree.branch_index.reshape(-1)]  # [nd, 3]
        No = sub.No
        self.omega_row = w.slack if No else np.zeros((M * (N + 1), 0))
        self.theta_h_row = w.tightening if No else np.zeros((M * (N + 1), 0))  # [nx, No]
        self.x_ref = nlp.x_ref
        self.a_min, self.a_max = nlp.a_min, nlp.a_max
        terminal = terminal_cost
        # the paper's V^f has a closed form (QuadraticTerminalCost.model_np); any other module
        # (a subclass too: it may override forward) goes through torch.  _vf_weights: the pure
        # quadratic, whose model is exact and whose Hessian is diagonal (a diagonal factor Lt)
        self._vf_closed = terminal if type(terminal) is QuadraticTerminalCost else None
        quadratic = self._vf_closed is not None and terminal.is_quadratic
        self._vf_weights = terminal.weights.detach().numpy() if quadratic else None
        #: the closed form's arrays, taken once: theta is fixed within a solve
        self._vf_arrays = self._vf_closed.numpy_arrays() if self._vf_closed is not None else None
        if quadratic:  # the pure quadratic's factor |Lt dx|^2 = gamma^N/2 dx^T H dx is constant
            self._Lt_quadratic = np.einsum("ki,ij->kij", np.sqrt(self.gamma_N * self._vf_weights), np.eye(6))

    # ---------------------------------------------------------------- model pieces
    def step(self, x: Array, thrust: Array) -> Array:
        """The prediction model f(x, a) + d on rows x [n, 6] with effective thrusts [n, 3]."""
        return self.nlp.step(x, thrust) + self.disturbance

    def obstacles(self, P: Array) -> tuple[Array, Array]:
        """h_j(p) [n, No] and dh_j/dp [n, No, 2] (eq. obs) for positions P [n, 2]."""
        return self.nlp.obstacles(P)

    def slack(self, h: Array) -> Array:
        """The slacks' optimum max(0, h + theta^h) for obstacle values h [nx, No]."""
        return np.maximum(h + self.theta_h_row, 0.0)

    def terminal(self, XN: Array) -> tuple[Array, Array, Array]:
        """(V^f [M], dV^f/dx [M, 6], d2V^f/dx2 [M, 6, 6]) at the terminal states XN [M, 6]."""
        if self._vf_arrays is not None:
            return quadratic_terminal_model_np(XN, *self._vf_arrays)
        V, g, H = self.terminal_cost.quadratic_model(torch.from_numpy(XN))
        return V.numpy(), g.numpy(), H.numpy()

    def terminal_value(self, XN: Array) -> Array:
        if self._vf_arrays is not None:
            return quadratic_terminal_np(XN, *self._vf_arrays)
        with torch.no_grad():
            return self.terminal_cost(torch.from_numpy(XN)).numpy()

    def cost(self, X: Array, U: Array, S: Array) -> float:
        """Phi of eq. MPC (the same sum as :meth:`ScenarioTreeMPC.cost`, in numpy)."""
        phi = _quadratic_cost(X, self.x_ref, self.Wx, U, self.Wu_node, S, self.omega_row)
        return float(phi + self.gamma_N * self.terminal_value(X[self.rows.terminal]).sum())

    def linearise(self, X: Array, U: Array, duals: Multipliers | None = None, exact: bool = False) -> _Linearisation:
        """Dynamics, obstacles and terminal cost to first order at (X, U) -- and, in exact
        mode with multipliers, the Lagrangian's curvature from the same RK4 pass."""
        Xp, Up = X[self.rows.prev], U[self.rows.node_of_step] * self.mask_row
        curvature = exact and duals is not None
        F, A, B, H = self.nlp.step_derivatives(Xp, Up, duals.lam_dyn if curvature else None)
        pos_diag = None
        if curvature:
            # sign: the Lagrangian has +lam^T (x_+ - F); d(u*mask)/du scales the thrust rows
            _scale_curvature(H, self.mask_row)  # in place: the kernel's array is this call's own
            pos_diag = self.obstacle_curvature(duals)
        B = B * self.mask_row[:, None, :]
        F = F + self.disturbance
        h, dh = self.obstacles(X[:, :2])
        Vf, dVf, d2Vf = self.terminal(X[self.rows.terminal])
        if self._vf_weights is not None:  # diagonal and PSD by the weights' sign
            Hpsd, Lt = d2Vf, self._Lt_quadratic
        elif self._vf_arrays is not None:  # the closed form's Hessian is PSD by construction
            Hpsd, Lt = d2Vf, quadratic_terminal_factor(d2Vf, 0.5 * self.gamma_N)
        else:
            evals, evecs = np.linalg.eigh(0.5 * (d2Vf + d2Vf.transpose(0, 2, 1)))
            evals = np.maximum(evals, 0.0)
            Hpsd = (evecs * evals[:, None, :]) @ evecs.transpose(0, 2, 1)
            Lt = np.sqrt(0.5 * self.gamma_N * evals)[:, :, None] * evecs.transpose(0, 2, 1)
        return _Linearisation(F, A, B, h, dh, Vf, dVf, d2Vf, Hpsd, Lt, H, pos_diag)

    def lagrangian(self, X: Array, U: Array, S: Array, mu: Array) -> float:
        """Phi + mu^T (h + theta^h - S): :meth:`ScenarioTreeNLP.lagrangian
        <torchship.mpc.nlp.ScenarioTreeNLP.lagrangian>` from the compiled pieces (tested
        equal to it), the value of a solve that needs no gradient."""
        phi = self.cost(X, U, S)
        if self.sub.No:
            h, _ = self.obstacles(X[:, :2])
            phi += float((mu * (h + self.theta_h_row - S)).sum())
        return phi

    def dynamics_term(self, X: Array, U: Array, lam: Array) -> float:
        """lam^T (x_+ - f(x, u) - d) over the dynamics rows: the Lagrangian's dynamics term,
        zero at a feasible point and independent of theta.  At a point the SQP accepts to
        ``kkt_tol`` it is the value's first-order correction for the defects left (measured:
        at kkt_tol 1e-6 a value 4.3e-8 off the converged limit, 3.8e-11 with the term)."""
        F = self.step(X[self.rows.prev], U[self.rows.node_of_step] * self.mask_row)
        return float(_defect_terms(X, self.rows.next, F, lam)[0])

    def model_cost(self, X: Array, U: Array, S: Array, Xbar: Array, lin: _Linearisation) -> float:
        """Cost of the convex model at a QP point: Phi with the terminal cost replaced by its
        quadratic model around Xbar (quadratic terminal costs: the two are equal)."""
        phi = self.cost(X, U, S)
        if self._vf_weights is not None:
            return phi
        XN = X[self.rows.terminal]
        dx = XN - Xbar[self.rows.terminal]
        Vm = lin.Vf + (lin.dVf * dx).sum(-1) + 0.5 * (dx * _rowwise(lin.Hpsd, dx)).sum(-1)
        return phi + self.gamma_N * float((Vm - self.terminal_value(XN)).sum())

    def merit(self, X: Array, U: Array, lam: Array, penalty: float, lin: _Linearisation,
              mu: Array | None = None) -> float:
        """Augmented-Lagrangian merit Phi + lam^T c + penalty/2 |c|^2 + mu^T min(h + theta^h, 0)
        of the dynamics defects c = x_+ - f(x, u) and the obstacle constraints (eq. con-si1i,
        slacks at their optimum), with f and h from the point's linearisation ``lin``.

        The exact L1 penalty rejected full SQP steps near the solution here (the Maratos
        effect: defects grow as O(step^2) on the curved kinematics); the smooth augmented
        Lagrangian with the QP's multipliers accepts them.  The obstacle term is the same
        Lagrangian term for the inequalities (``mu``: the QP's multipliers; None leaves it
        out): the QP's model carries their curvature mu d2h/dp2 (``pos_diag``), and a merit
        without the term does not, so along an active ellipse the actual decrease is a fixed
        fraction of the predicted one (0.64 at the experiment's start state), rho never
        shrinks and the iteration converges linearly (measured there: 50 iterations to a
        residual of 1.6e-5 without the term, convergence in 20 with it).
        """
        lam_c, c2 = _defect_terms(X, self.rows.next, lin.F, lam)
        phi = self.cost(X, U, self.slack(lin.h)) + lam_c + 0.5 * penalty * c2
        if mu is not None and self.sub.No:
            phi += _inactive_part(lin.h, self.theta_h_row, mu)
        return float(phi)

    # ---------------------------------------------------------------- QP data
    def obstacle_curvature(self, duals: Multipliers) -> Array | None:
        """sum_j mu_j d2h_j/dp2 on every state row [nx, 2] (h_j is a quadratic: a diagonal).

        Like the dynamics' curvature it is not convexified (h is concave, so this is
        negative); the trust region's rho keeps each QP convex enough.  Dropping it (the
        classic inner-convexification SCP) made convergence linear where obstacles are active.
        """
        if not self.sub.No:
            return None
        return duals.mu_obs @ (-2.0 * self.nlp.inv_a2)

    def qp_values(
        self, X: Array, U: Array, lin: _Linearisation, x0: Array, a: Array | None, prox: float,
        hess: Array | None = None, pos_diag: Array | None = None, relax: float = 0.0,
    ) -> dict[str, Array]:
        """The QP's parameter values at the guess (X, U); ``relax`` = tau in [0, 1) keeps the
        fraction tau of the guess's dynamics defects d = x_+ - f(x, u) in the linearised
        constraint, x_+ = f + A dx + B du + tau d (tau = 0: Newton's full defect closing)."""
        sub = self.sub
        has_h, has_p = hess is not None, pos_diag is not None
        c, W, qx, Wu, qu = _qp_arrays(
            X, U, lin.F, lin.A, lin.B, lin.dVf, lin.Hpsd, self.Wx, self.x_ref, self.gamma_N, self.Wu_node,
            self.rows.node_of_step, float(prox), float(relax), hess if has_h else _NO_HESSIAN, has_h,
            pos_diag if has_p else _NO_POS_DIAG, has_p, self.rows.prev, self.rows.next, self.rows.terminal, self.rows.first,
        )
        values = {
            "A": lin.A.reshape(-1, 36), "B": lin.B.reshape(-1, 18), "c": c, "W": W, "qx": qx,
            "Wu": Wu, "qu": qu, "Lt": lin.Lt.reshape(-1, 6), "x0": x0,
        }
        if sub.No:
            G, g = _obstacle_rows(X, lin.h, lin.dh, self.theta_h_row)
            values["G"], values["g"], values["omega"] = G, g, self.omega_row
        if a is not None:
            values["a"] = a
        return values

    # ---------------------------------------------------------------- KKT of the NLP
    def kkt_residual(self, X: Array, U: Array, S: Array, d: Multipliers, lin: _Linearisation) -> float:
        """Scaled max-norm of the NLP's KKT residual at (X, U, S) with multipliers d."""
        parts = self.kkt_components(X, U, S, d, lin)
        return max(parts["stationarity"] / parts["scale"], parts["primal"], parts["complementarity"] / parts["scale"])

    def kkt_components(self, X: Array, U: Array, S: Array, d: Multipliers, lin: _Linearisation) -> dict[str, float]:
        """Max-norms of the NLP's KKT conditions (eq. MPC) and the dual scale.

        Stationarity of the Lagrangian in x, u and sigma; primal feasibility (dynamics
        defects, tightened obstacle constraints, bounds, sigma >= 0); complementarity of the
        obstacle, slack and input-bound multipliers, which must be >= 0.
        """
        has_a = d.lam_a is not None
        # without obstacles the obstacle arrays are [nx, 0]: the kernel's loops over them are empty
        stat, prim, comp, mean = _kkt_kernel(
            X, U, S, d.lam_dyn, d.mu_obs, d.zeta, d.z_lo, d.z_hi, d.lam_a if has_a else _NO_ACTION, has_a,
            lin.A, lin.B, lin.F, lin.h, lin.dh, lin.dVf, self.Wx, self.x_ref, self.gamma_N, self.Wu_node,
            self.rows.node_of_step, self.omega_row, self.theta_h_row, self.a_min, self.a_max,
            self.rows.prev, self.rows.next, self.rows.terminal, self.rows.first,
        )
        return {"stationarity": stat, "primal": prim, "complementarity": comp, "scale": max(100.0, mean) / 100.0}


_NO_ACTION = np.zeros(3)


@njit(cache=True)
def _kkt_kernel(X, U, S, lam, mu, zeta, z_lo, z_hi, lam_a, has_a, A, B, F, h, dh, dVf, Wx, x_ref, gamma_N,
                Wu_node, node_of_row, omega_row, theta_h_row, a_min, a_max, prev, nxt, terminal, first_rows):
    """(stationarity, primal, complementarity, mean |multiplier|) of :meth:`SQPProblem.kkt_components`.

    Stationarity of the Lagrangian in x (the x_{k,0} = s rows excluded: their multiplier
    absorbs them), u and sigma, and mu, zeta >= 0; primal feasibility (dynamics defects,
    tightened obstacle constraints, sigma >= 0, bounds); complementarity with the obstacle and
    slack multipliers as fractions of omega (mu + zeta = omega: a 1e-12 rounding of an active
    slack is not inflated by omega = 1e3), the bounds of a fixed u_0 = a left out (redundant).
    A NaN anywhere makes the part NaN.
    """
    nx, No = S.shape
    nd = F.shape[0]
    nn = U.shape[0]
    gX = np.empty((nx, 6))
    for r in range(nx):
        for j in range(6):
            gX[r, j] = 2.0 * Wx[r, j] * (X[r, j] - x_ref[j])
    for k in range(terminal.shape[0]):
        for j in range(6):
            gX[terminal[k], j] += gamma_N * dVf[k, j]
    for d in range(nd):
        for j in range(6):
            gX[nxt[d], j] += lam[d, j]
    for d in range(nd):
        for j in range(6):
            acc = 0.0
            for i in range(6):
                acc += A[d, i, j] * lam[d, i]
            gX[prev[d], j] -= acc
    for r in range(nx):
        for c in range(2):
            acc = 0.0
            for o in range(No):
                acc += mu[r, o] * dh[r, o, c]
            gX[r, c] += acc
    first = np.zeros(nx, dtype=np.bool_)
    for k in range(first_rows.shape[0]):
        first[first_rows[k]] = True
    gU = np.empty((nn, 3))
    for n in range(nn):
        for j in range(3):
            gU[n, j] = 2.0 * Wu_node[n, j] * U[n, j]
    BtL = np.zeros((nn, 3))
    for d in range(nd):
        for j in range(3):
            acc = 0.0
            for i in range(6):
                acc += B[d, i, j] * lam[d, i]
            BtL[node_of_row[d], j] += acc
    stat = 0.0
    nan = False
    for n in range(nn):
        for j in range(3):
            v = gU[n, j] - BtL[n, j] + (z_hi[n, j] - z_lo[n, j])
            if has_a and n == 0:
                v += lam_a[j]
            nan |= v != v
            stat = max(stat, abs(v))
    for r in range(nx):
        if first[r]:
            continue
        for j in range(6):
            v = gX[r, j]
            nan |= v != v
            stat = max(stat, abs(v))
    prim = 0.0
    comp = 0.0
    for r in range(nx):
        for o in range(No):
            m, z, s_ = mu[r, o], zeta[r, o], S[r, o]
            v = omega_row[r, o] - m - z
            nan |= (v != v) | (m != m) | (z != z)
            stat = max(stat, abs(v), -m, -z)
            viol = h[r, o] + theta_h_row[r, o] - s_
            nan |= viol != viol
            prim = max(prim, viol, -s_)
            w = max(omega_row[r, o], 1e-12)
            comp = max(comp, abs(m / w * viol), abs(z / w * s_))
    for d in range(nd):
        for j in range(6):
            v = X[nxt[d], j] - F[d, j]
            nan |= v != v
            prim = max(prim, abs(v))
    total = 0.0
    count = 0
    for d in range(nd):
        for j in range(6):
            total += abs(lam[d, j])
    count += nd * 6
    for r in range(nx):
        for o in range(No):
            total += abs(mu[r, o]) + abs(zeta[r, o])
    count += 2 * nx * No
    for n in range(nn):
        for j in range(3):
            u = U[n, j]
            nan |= u != u
            prim = max(prim, a_min[j] - u, u - a_max[j])
            total += abs(z_lo[n, j]) + abs(z_hi[n, j])
            if not (has_a and n == 0):
                comp = max(comp, abs(z_lo[n, j] * (u - a_min[j])), abs(z_hi[n, j] * (a_max[j] - u)))
    count += 2 * nn * 3
    if has_a:
        for j in range(3):
            total += abs(lam_a[j])
        count += 3
    if nan:
        return np.nan, np.nan, np.nan, np.nan
    return stat, prim, comp, total / max(1, count)
