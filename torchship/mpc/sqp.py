r"""Sequential quadratic programming for the scenario-tree NLP (paper eq. MPC).

Each iteration, at the guess z̄ = (x̄, ū) of every scenario's trajectory:

1. *linearise* eq. con-e for all M*N (scenario, stage) pairs in one batched call,
   :math:`x_{+} \approx A x + B u + c` with (A, B) from the analytic RK4 Jacobian, and the
   obstacle functions :math:`h_j(p) \approx h_j(\bar p) + \nabla h_j(\bar p)^\top (p - \bar p)`
   (h is concave, so the linear constraint is an inner approximation of eq. con-si1i);
   model a non-quadratic terminal cost by its gradient and PSD-clipped Hessian;
2. check the NLP's KKT conditions at z̄ with the current multipliers (stationarity of the
   Lagrangian of eq. MPC, primal feasibility, complementarity); stop when below tolerance;
3. solve the QP (:class:`~torchship.mpc.subproblem.QPSubproblem`) with a proximal
   term rho |z - z̄|^2 (vanishes at a fixed point, so it does not move the optimum); the QP's
   Hessian is the exact Hessian of the Lagrangian (SQP; the dynamics' curvature from
   :meth:`~torchship.vessel.CyberShip2.step_derivatives_np` with the current multipliers);
4. globalise by a proximal trust region on the augmented-Lagrangian merit function
   :math:`\phi = \Phi + \lambda^\top c + \tfrac{\mu}{2}\|c\|^2`, :math:`c = x_{+} - f(x, u)`
   (slacks eliminated at their optimal value): a step that increases it is rejected and rho
   grows, and the iteration retries with the curvature's negative part removed (a convex QP;
   see :func:`run_sqp`).  The trial point's linearisation (with the QP's multipliers)
   gives the merit's f(x, u) and, once accepted, is the next iteration's model: one RK4
   derivative pass per iteration;
5. stop as ``"stalled"`` when the residual has not fallen tenfold in ``stall_iter``
   iterations (the MPC's fallback solver takes over, :mod:`torchship.mpc.ipopt`).

Everything here is numpy float64 on the SQP's row layout: the iteration works on ~60-row
arrays, where torch's per-operation overhead was most of an iteration's glue (measured:
2.9 -> ~1 ms per iteration).  Torch and autograd enter only after convergence
(:mod:`torchship.mpc.controller`, :mod:`torchship.mpc.sensitivity`).

A fixed point of the iteration with converged QP is a KKT point of the NLP, with the QP's
multipliers as the NLP's: the MPC returns those, and the gradients of
:mod:`torchship.mpc.controller` are evaluated there.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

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
from torchship.mpc.solution import SolveStats
from torchship.mpc.subproblem import Multipliers, QPResult, QPSubproblem

__all__ = ["SQPResult", "SQPSettings", "Iterate", "run_sqp"]

DTYPE = torch.float64
Array = np.ndarray


@dataclass(frozen=True)
class SQPSettings:
    """Options of the SQP loop.

    Args:
        max_iter: SQP iteration limit (status ``"max_iter"`` when reached).
        kkt_tol: tolerance on the NLP's scaled KKT residual.
        prox: smallest proximal weight rho (the trust region's; no effect on the optimum).
        ls_max: QP re-solves with a larger rho per iteration before giving up.
        hessian: ``"exact"`` (SQP with the exact Lagrangian Hessian of the dynamics, the
            default: quadratic convergence, measured) or ``"gauss-newton"`` (cost Hessian
            only; linear convergence at a rate ~0.5 on the paper problem).
        min_iter: SQP iterations to take before the convergence check may stop (polishing a
            warm start, e.g. for finite differences of a slightly perturbed theta).
        stall_iter: stop with status ``"stalled"`` when the KKT residual is not below a tenth
            of its value ``stall_iter`` iterations earlier (None: never).  Near obstacles with
            active slacks the trust region can crawl for a hundred iterations; the MPC's
            fallback solver then takes over at a fraction of that time.
        diverge_factor: stop with status ``"diverged"`` when the KKT residual exceeds this
            multiple of the starting point's (None: never).  Measured on the closed loops of
            the experiment's MPC: a solve whose residual rose 100-fold (an accepted step into
            a region of the unstable model where the merit still fell) never came back within
            150 iterations, while the fallback solves it in 24-45 IPOPT iterations cold.
        inexact_qp: solve each QP to min(1e-6, 1e-2 residual^2) (the merit decrease a step
            can show is of order residual^2; a looser QP drowns it), never
            tighter than the MPC's ``qp_tol``: early iterates need no 1e-9 QP.
    """

    max_iter: int = 100
    kkt_tol: float = 1e-6
    prox: float = 1e-5
    ls_max: int = 8
    hessian: str = "exact"
    inexact_qp: bool = True
    min_iter: int = 0
    stall_iter: int | None = 30
    diverge_factor: float | None = 100.0

    def __post_init__(self) -> None:
        if self.stall_iter is not None and (isinstance(self.stall_iter, bool) or self.stall_iter < 1):
            raise ValueError(f"stall_iter must be None or an integer >= 1, got {self.stall_iter!r}")
        if self.diverge_factor is not None and not self.diverge_factor > 1:
            raise ValueError(f"diverge_factor must be None or > 1, got {self.diverge_factor!r}")
        if self.max_iter < 1:
            raise ValueError(f"max_iter must be >= 1, got {self.max_iter}")
        if not 0 < self.kkt_tol < 1:
            raise ValueError(f"kkt_tol must be in (0, 1), got {self.kkt_tol}")
        if not self.prox >= 0:
            raise ValueError(f"prox must be >= 0, got {self.prox}")
        if self.hessian not in ("exact", "gauss-newton"):
            raise ValueError(f"hessian must be 'exact' or 'gauss-newton', got {self.hessian!r}")


@dataclass
class Iterate:
    """Primal-dual SQP iterate, in the subproblem's row layout (numpy float64)."""

    X: Array  # [M*(N+1), 6]
    U: Array  # [num_nodes, 3]
    duals: Multipliers | None = None


@dataclass
class SQPResult:
    """What an SQP run (or the MPC's solve policy) ends with: the point, its multipliers, how."""

    X: Array
    U: Array
    S: Array
    duals: Multipliers
    status: str
    iterations: int
    kkt_residual: float
    stats: SolveStats = field(default_factory=SolveStats)
    solver: str = "sqp"  # who found the point: "sqp", or "ipopt" (the MPC's fallback)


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


def run_sqp(
    problem: SQPProblem,
    init: Iterate,
    x0: Array,
    a: Array | None,
    settings: SQPSettings,
) -> SQPResult:
    """Run SQP from ``init`` until the NLP's KKT residual is below ``settings.kkt_tol``.

    Globalisation is a proximal trust region (Levenberg-Marquardt): a QP step is accepted when
    the augmented-Lagrangian merit falls by at least 1e-4 of the model's predicted decrease
    (the model the QP minimised); otherwise (or when the QP solver fails) rho grows (Nielsen:
    by a factor doubling with each rejection) and the QP is solved again -- after a rejected
    exact-Hessian step with each 9x9 curvature block projected onto the PSD cone, first at
    the rho that failed, and after three rejections with partly relaxed defects.  Good exact
    steps shrink rho, so near the solution the iteration is plain SQP.

    Measured (with the default Riccati QP solver): warm closed-loop V solves take a median 5
    iterations and 5 QPs (``scripts/bench_mpc.py``), and the iteration alone converges at 375
    of 376 cold and warm hard states near obstacles (``scripts/hard_states.py``).
    """
    sub = problem.sub
    exact = settings.hessian == "exact"
    X, U, duals = init.X.copy(), init.U.copy(), init.duals
    stats = SolveStats()
    status, residual, it = "max_iter", float("inf"), 0
    rho, grow = settings.prox, 10.0
    t0 = time.perf_counter()
    lin = problem.linearise(X, U, duals, exact=exact)
    stats.linearise_time += time.perf_counter() - t0
    S = problem.slack(lin.h)
    history: list[float] = []  # the KKT residual of every iteration, for the stall test
    for it in range(settings.max_iter + 1):
        if duals is not None:
            residual = problem.kkt_residual(X, U, S, duals, lin)
            if residual <= settings.kkt_tol and it >= settings.min_iter:
                status = "converged"
                break
            history.append(residual)
            window = settings.stall_iter
            if window is not None and len(history) > window and residual > 0.1 * history[-1 - window]:
                status = "stalled"
                break
            if settings.diverge_factor is not None and residual > settings.diverge_factor * history[0]:
                status = "diverged"
                break
        if it == settings.max_iter:
            break
        relax, convex, rho_c = 0.0, False, rho
        for attempt in range(settings.ls_max):
            if attempt >= 3:
                # Three rejected steps.  With x_0 fixed, the linearised dynamics of this
                # unstable ship can leave no short step that closes large defects: a growing
                # rho alone did not shorten it (measured: 73 m state steps at rho = 1e5, then
                # 'no_progress').  Later retries close only part of the defects (tau -> 1 lets
                # the step shrink to 0).  Relaxing from the first rejection on was measured
                # worse in closed loop (40 instead of 12 failed solves on a training mission):
                # most rejections are cured by rho, and full defect closing converges faster.
                relax = 1.0 - 0.5 ** (attempt - 2)
            t0 = time.perf_counter()
            # inexact SQP: the QP tolerance follows the NLP's residual down to qp_tol
            qp_tol = min(1e-6, 1e-2 * residual**2) if settings.inexact_qp and np.isfinite(residual) else None
            hess, pos_diag = _convexified(lin) if convex else (lin.H, lin.pos_diag)
            stats.convex_qps += int(convex)
            values = problem.qp_values(X, U, lin, x0, a, rho_c if convex else rho, hess, pos_diag, relax)
            # a backend that can start from the linearisation point and its multipliers gets them
            # (with the NLP's residual there: near a solution the QP's start is near its end)
            guess = (X, U, duals, residual if duals is not None else None) if sub.accepts_guess else None
            qp = sub.solve(values, hess, pos_diag, qp_tol, guess=guess)
            stats.qp_time += time.perf_counter() - t0
            stats.qp_solves += 1
            if qp.status == "solved":
                t0 = time.perf_counter()
                ratio, trial = _step_quality(problem, X, U, lin, qp, x0, a, exact, relax, hess, pos_diag)
                stats.globalise_time += time.perf_counter() - t0
                if ratio >= 1e-4:
                    # Nielsen's update: after a good step the region grows gently, so rho
                    # does not fall back below a value that just failed (which made it
                    # cycle between a rejected long step and a short one on saddles)
                    shrink = max(1.0 / 3.0, 1.0 - (2.0 * min(ratio, 1.0) - 1.0) ** 3)
                    if not convex:  # a convexified step leaves the exact steps' region as it is
                        rho, grow = max(rho * shrink, settings.prox), 2.0
                    break
            # a rejected step, or a QP the indefinite curvature made too hard: shrink the region
            # (Nielsen: rho times a factor doubling with each rejection; from a negligible rho
            # straight to 1e-3.  A floor of 1e-2 made the iteration cycle between a rejected
            # step at ~4e-3 and a short accepted one at 1e-2 near flat optima: 7 % more failed
            # solves on 4 replayed training segments, 1188 solves)
            if convex:
                rho_c = rho = max(grow * rho, 1e-3)
                grow *= 2.0
                continue
            rho_c = rho  # the convexified retry at the rho of the rejected exact step
            rho, grow = max(grow * rho, 1e-3), 2.0 * grow
            # A rejected exact-Hessian step.  Its QP is not convex, and where the multipliers
            # are large (slacks active, omega of 1e2-1e3) it jumps to a far KKT point of the
            # QP (an input flipping bound to bound); a larger rho alone shortens every other
            # direction too and the iteration crawls.  The rest of this iteration retries
            # with each curvature block's negative part removed (a convex QP, in its own
            # trust region); the next iteration tries the exact Hessian again at the grown
            # rho (Newton near the solution).
            convex = lin.H is not None
        else:
            status = "no_progress" if qp.status == "solved" else f"qp_failed:{qp.status}"
            break
        X, U, lin = trial
        S, duals = problem.slack(lin.h), qp
    if duals is None:  # the QP failed on the first iteration: no multipliers at all
        duals = qp
    return SQPResult(X, U, S, duals, status, it, residual, stats)


def _convexified(lin: _Linearisation) -> tuple[Array | None, Array | None]:
    """The Lagrangian's curvature with its negative part removed, per block: the dynamics'
    9x9 blocks projected onto the PSD cone (eigenvalues clipped at 0) and the concave
    obstacles' curvature dropped.  The QP is then convex (its other terms are PSD)."""
    if lin.H_convex is None and lin.H is not None:
        w, V = np.linalg.eigh(lin.H)
        lin.H_convex = (V * np.maximum(w, 0.0)[:, None, :]) @ V.transpose(0, 2, 1)
    pos = None if lin.pos_diag is None else np.maximum(lin.pos_diag, 0.0)
    return lin.H_convex, pos


def _clean(problem: SQPProblem, qp: QPResult, x0: Array, a: Array | None) -> tuple[Array, Array]:
    """The QP's primal point with what is exactly known held exactly, not to the interior-point
    solver's tolerance (a slack of 1e-11 against its multiplier omega = 1e3 alone is a 1e-8
    residual): x_{k,0} = s, u_0 = a, the bounds (the slacks follow from X at their optimum)."""
    Xq = qp.X.copy()
    Xq[problem.rows.first] = x0
    Uq = np.clip(qp.U, problem.a_min, problem.a_max)
    if a is not None:
        Uq[0] = a
    return Xq, Uq


def _step_quality(
    problem: SQPProblem, X, U, lin: _Linearisation, qp: QPResult, x0: Array, a: Array | None, exact: bool,
    relax: float = 0.0, hess: Array | None = None, pos_diag: Array | None = None,
) -> tuple[float, tuple[Array, Array, _Linearisation] | None]:
    """Ratio of the actual to the predicted decrease of the merit function for a QP step, and
    the trial point (X, U, its linearisation with the QP's multipliers)."""
    Xq, Uq = _clean(problem, qp, x0, a)
    if not (np.isfinite(Xq).all() and np.isfinite(Uq).all()):
        return -1.0, None
    # a wild trial step of the unstable model can overflow: its merit is then inf, a rejection
    with np.errstate(over="ignore", invalid="ignore"):
        lin_q = problem.linearise(Xq, Uq, qp, exact=exact)
        return _ratio(problem, X, U, lin, qp, Xq, Uq, lin_q, relax, hess, pos_diag)


def _ratio(problem: SQPProblem, X, U, lin: _Linearisation, qp: QPResult, Xq, Uq, lin_q: _Linearisation,
           relax: float, hess: Array | None = None, pos_diag: Array | None = None):
    """Actual over predicted merit decrease of the trial point (Xq, Uq), see _step_quality.
    The model is the one the QP minimised (curvature ``hess``, ``pos_diag``); it counts the
    defects the QP leaves (tau d, linearly)."""
    trial = (Xq, Uq, lin_q)
    lam = qp.lam_dyn
    penalty = 10.0 + float(np.abs(lam).max(initial=0.0))
    phi0 = problem.merit(X, U, lam, penalty, lin, qp.mu_obs)
    phi1 = problem.merit(Xq, Uq, lam, penalty, lin_q, qp.mu_obs)
    model1 = problem.model_cost(Xq, Uq, qp.S, X, lin)
    if hess is not None:
        dz = np.concatenate((Xq[problem.rows.prev] - X[problem.rows.prev], (Uq - U)[problem.rows.node_of_step]), axis=1)
        model1 += 0.5 * float((dz * _rowwise(hess, dz)).sum())
    if pos_diag is not None:
        dp = Xq[:, :2] - X[:, :2]
        model1 += 0.5 * float((pos_diag * dp * dp).sum())
    if relax:
        kept = relax * (X[problem.rows.next] - lin.F)
        model1 += float((lam * kept).sum() + 0.5 * penalty * (kept * kept).sum())
    predicted = phi0 - model1
    noise = 1e-9 * max(1.0, abs(phi0))
    step = max(float(np.abs(Xq - X).max()), float(np.abs(Uq - U).max()))
    if step <= 1e-9 or (abs(predicted) <= noise and abs(phi0 - phi1) <= noise):
        # A (near) fixed point of the primal: the step only moves the multipliers, and merit
        # changes are rounding.  Accept; the KKT check decides.
        return 1.0, trial
    if predicted <= noise:
        # The model sees nothing to gain: a step driven by the multipliers (a changed theta
        # at the old optimum).  Small ones are accepted for the KKT check to judge; large
        # ones mean the nonconvex QP found a saddle: reject and enlarge rho.
        return (1.0 if step <= 1e-2 else -1.0), trial
    ratio = (phi0 - phi1) / predicted
    return (ratio if np.isfinite(ratio) else -1.0), trial
