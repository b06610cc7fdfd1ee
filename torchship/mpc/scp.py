r"""Sequential convex programming for the scenario-tree NLP (paper eq. MPC).

Each iteration, at the guess z̄ = (x̄, ū) of every scenario's trajectory:

1. *linearise* eq. con-e for all M*N (scenario, stage) pairs in one batched call,
   :math:`x_{+} \approx A x + B u + c` with (A, B) from the analytic RK4 Jacobian, and the
   obstacle functions :math:`h_j(p) \approx h_j(\bar p) + \nabla h_j(\bar p)^\top (p - \bar p)`
   (h is concave, so the linear constraint is an inner approximation of eq. con-si1i);
   model a non-quadratic terminal cost by its gradient and PSD-clipped Hessian;
2. check the NLP's KKT conditions at z̄ with the current multipliers (stationarity of the
   Lagrangian of eq. MPC, primal feasibility, complementarity); stop when below tolerance;
3. solve the QP (:class:`~torchship.mpc.subproblem.ConvexSubproblem`) with a proximal
   term rho |z - z̄|^2 (vanishes at a fixed point, so it does not move the optimum); the QP's
   Hessian is the cost's (Gauss-Newton);
4. globalise by a proximal trust region on the exact-penalty merit function
   :math:`\phi = \Phi + \nu_{pen}\|x_{+} - f(x, u)\|_1 + \omega^\top \max(0, h + \theta^h)`
   (slacks eliminated at their optimal value): a step that increases it is rejected and rho
   grows (see :func:`run_scp`).

A fixed point of the iteration with converged QP is a KKT point of the NLP, with the QP's
multipliers as the NLP's: the MPC returns those, and the gradients of
:mod:`torchship.mpc.controller` are evaluated there.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from torchship.mpc.subproblem import ConvexSubproblem, QPResult

__all__ = ["SCPResult", "SCPSettings", "Iterate", "run_scp"]

DTYPE = torch.float64


@dataclass(frozen=True)
class SCPSettings:
    """Options of the SCP loop.

    Args:
        max_iter: SCP iteration limit (status ``"max_iter"`` when reached).
        kkt_tol: tolerance on the NLP's scaled KKT residual.
        prox: smallest proximal weight rho (the trust region's; no effect on the optimum).
        ls_max: QP re-solves with a larger rho per iteration before giving up.
        nonmonotone: accept a step whose merit rises by up to this multiple of the model's
            predicted decrease: the L1 merit rejects good full steps near curved constraints
            (the Maratos effect); a bounded rise keeps plain SCP steps.
        curvature: add the PSD-clipped dynamics curvature -dt sum lam d2f to the QP (SQP).
            Off by default: on the paper problem the blocks are strongly indefinite
            (eigenvalues ~ -0.9 against cost curvature ~ 0.02), the clipping removes most of
            the information and Gauss-Newton converged as fast or faster (measured).
    """

    max_iter: int = 100
    kkt_tol: float = 1e-6
    prox: float = 1e-6
    ls_max: int = 8
    curvature: bool = False
    nonmonotone: float = 0.0

    def __post_init__(self) -> None:
        if self.max_iter < 1:
            raise ValueError(f"max_iter must be >= 1, got {self.max_iter}")
        if not 0 < self.kkt_tol < 1:
            raise ValueError(f"kkt_tol must be in (0, 1), got {self.kkt_tol}")
        if not self.prox >= 0:
            raise ValueError(f"prox must be >= 0, got {self.prox}")


@dataclass
class Iterate:
    """Primal-dual SCP iterate, in the subproblem's row layout (torch, float64)."""

    X: Tensor  # [M*(N+1), 6]
    U: Tensor  # [num_nodes, 3]
    duals: QPResult | None = None


@dataclass
class SCPResult:
    X: Tensor
    U: Tensor
    S: Tensor
    duals: QPResult
    status: str
    iterations: int
    kkt_residual: float
    timings: dict[str, float] = field(default_factory=dict)


@dataclass
class _Linearisation:
    F: Tensor  # f(x̄, ū) [nd, 6]
    A: Tensor  # [nd, 6, 6]
    B: Tensor  # [nd, 6, 3]
    h: Tensor  # [nx, No]
    dh: Tensor  # [nx, No, 2]
    Vf: Tensor  # [M]
    dVf: Tensor  # [M, 6]
    d2Vf: Tensor  # [M, 6, 6]


class SCPProblem:
    """The NLP data the SCP needs: model, costs, obstacles, tree layout (no torch autograd).

    Built by :class:`~torchship.mpc.controller.ScenarioTreeMPC` from theta (detached).
    """

    def __init__(self, mpc, sub: ConvexSubproblem, theta: dict[str, Tensor]) -> None:
        self.mpc, self.sub, self.theta = mpc, sub, theta
        tree = mpc.tree
        M, N = tree.num_scenarios, tree.horizon
        self.M, self.N = M, N
        gamma = float(theta["gamma"])
        disc = gamma ** torch.arange(N + 1, dtype=DTYPE)  # gamma^i
        self.scen_of_row = torch.arange(M).repeat_interleave(N + 1)  # X rows
        self.stage_of_row = torch.arange(N + 1).repeat(M)
        self.disc_row = disc[self.stage_of_row]
        self.gamma_N = float(disc[N])
        # stage weights on the X rows (stage 0 constant, terminal by V^f)
        Wx = theta["state_weights"][self.scen_of_row] * self.disc_row[:, None]
        Wx[self.stage_of_row == N] = 0.0
        self.Wx = Wx
        # input weights per dynamics row, then summed onto the nodes that share them
        rows_k = torch.arange(M).repeat_interleave(N)
        rows_i = torch.arange(N).repeat(M)
        self.Wu_row = theta["input_weights"][rows_k] * disc[rows_i][:, None]
        self.node_of_row = torch.as_tensor(sub.node_of_row)
        self.Wu_node = torch.zeros(tree.num_nodes, 3, dtype=DTYPE).index_add_(0, self.node_of_row, self.Wu_row)
        self.mask_row = mpc.health[torch.as_tensor(tree.branch_index.reshape(-1))]  # [nd, 3]
        No = sub.No
        self.omega_row = torch.where(
            (self.stage_of_row == N)[:, None], theta["omega_f"][None, :], theta["omega"][None, :]
        ).expand(M * (N + 1), No)
        self.theta_h_row = theta["theta_h"][self.scen_of_row]  # [nx, No]
        self.x_ref = mpc.x_ref

    # ---------------------------------------------------------------- model pieces
    def rollout_rows(self, X: Tensor, U: Tensor) -> Tensor:
        """f(x_{k,i}, u_{k,i}) for every dynamics row."""
        sub = self.sub
        Up = U[self.node_of_row] * self.mask_row
        return self.mpc.vessel.step(X[sub.prev], Up, self.mpc.dt)

    def linearise(self, X: Tensor, U: Tensor) -> _Linearisation:
        sub = self.sub
        Up = U[self.node_of_row] * self.mask_row
        F, A, B = self.mpc.vessel.step_jacobian(X[sub.prev], Up, self.mpc.dt)
        B = B * self.mask_row[:, None, :]
        h, dh = self.mpc.obstacle_h_and_grad(X[:, :2])
        Vf, dVf, d2Vf = self.mpc.theta.terminal_cost.quadratic_model(X[sub.terminal])
        return _Linearisation(F, A, B, h, dh, Vf, dVf, d2Vf)

    def stage_cost(self, X: Tensor, U: Tensor) -> Tensor:
        """sum_k sum_{i<N} gamma^i l_k (stage 0 included), without terminal and slacks."""
        e = X - self.x_ref
        Up = U[self.node_of_row]
        return (self.Wx * e * e).sum() + (self.Wu_row * Up * Up).sum()

    def model_cost(self, X: Tensor, U: Tensor, S: Tensor, Xbar: Tensor, lin: _Linearisation) -> Tensor:
        """Cost of the convex model at a QP point (terminal cost by its quadratic model)."""
        dx = X[self.sub.terminal] - Xbar[self.sub.terminal]
        evals, evecs = torch.linalg.eigh(0.5 * (lin.d2Vf + lin.d2Vf.transpose(-1, -2)))
        Hpsd = (evecs * evals.clamp(min=0.0)[..., None, :]) @ evecs.transpose(-1, -2)
        Vm = lin.Vf + (lin.dVf * dx).sum(-1) + 0.5 * (dx * (Hpsd @ dx.unsqueeze(-1)).squeeze(-1)).sum(-1)
        return self.stage_cost(X, U) + self.gamma_N * Vm.sum() + (self.omega_row * S).sum()

    def merit(self, X: Tensor, U: Tensor, nu_pen: float) -> tuple[float, Tensor]:
        """Exact-penalty merit phi and the dynamics defects."""
        F = self.rollout_rows(X, U)
        defect = X[self.sub.next] - F
        h, _ = self.mpc.obstacle_h_and_grad(X[:, :2])
        slack = torch.clamp(h + self.theta_h_row, min=0.0)
        with torch.no_grad():
            Vf = self.mpc.theta.terminal_cost(X[self.sub.terminal])
        phi = self.stage_cost(X, U) + self.gamma_N * Vf.sum() + (self.omega_row * slack).sum()
        return float(phi + nu_pen * defect.abs().sum()), defect

    # ---------------------------------------------------------------- QP data
    def curvature(self, X: Tensor, duals: QPResult | None) -> Tensor | None:
        """PSD-clipped Lagrangian Hessian blocks of the dynamics, -dt sum_r lam_r d2f_r [nd, 9, 9].

        Exact Gauss-Newton ignores these and converges slowly here: tracking a target tens of
        metres away gives multipliers of order 10-100 on curved (rotating) kinematics.
        """
        if duals is None:
            return None
        lam = torch.as_tensor(duals.lam_dyn)
        H = -self.mpc.dt * self.mpc.vessel.dynamics_hessian(X[self.sub.prev], lam)
        evals, evecs = torch.linalg.eigh(H)
        return (evecs * evals.clamp(min=0.0)[..., None, :]) @ evecs.transpose(-1, -2)

    def qp_values(
        self, X: Tensor, U: Tensor, lin: _Linearisation, x0: Tensor, a: Tensor | None, prox: float,
        hess: Tensor | None = None,
    ):
        sub, M = self.sub, self.M
        Xp = X[sub.prev]
        Up = U[self.node_of_row]
        c = lin.F - (lin.A @ Xp.unsqueeze(-1)).squeeze(-1) - (lin.B @ Up.unsqueeze(-1)).squeeze(-1)
        rho_x = torch.full_like(X, prox)
        rho_x[sub.first] = 0.0
        W = self.Wx + rho_x
        qx = -2.0 * self.Wx * self.x_ref - 2.0 * rho_x * X
        # terminal model gamma^N [V + g^T dx + 0.5 dx^T H dx], H clipped to PSD
        evals, evecs = torch.linalg.eigh(0.5 * (lin.d2Vf + lin.d2Vf.transpose(-1, -2)))
        evals = evals.clamp(min=0.0)
        Lt = torch.sqrt(0.5 * self.gamma_N * evals)[..., :, None] * evecs.transpose(-1, -2)
        Hpsd = (evecs * evals[..., None, :]) @ evecs.transpose(-1, -2)
        XN = X[sub.terminal]
        qx[sub.terminal] += self.gamma_N * (lin.dVf - (Hpsd @ XN.unsqueeze(-1)).squeeze(-1))
        Wu = self.Wu_node + prox
        qu = -2.0 * prox * U
        if hess is not None:  # centre 0.5 (z - z̄)^T H (z - z̄) at the guess
            Hz = (hess @ torch.cat((Xp, Up), dim=1).unsqueeze(-1)).squeeze(-1)
            qx.index_add_(0, torch.as_tensor(sub.prev), -Hz[:, :6])
            qu = qu.index_add(0, self.node_of_row, -Hz[:, 6:])
        values = {
            "A": lin.A.reshape(-1, 36),
            "B": lin.B.reshape(-1, 18),
            "c": c,
            "W": W,
            "qx": qx,
            "Wu": Wu,
            "qu": qu,
            "Lt": Lt.reshape(M * 6, 6),
            "x0": x0,
        }
        if sub.No:
            P = X[:, :2]
            g = lin.h - (lin.dh * P[:, None, :]).sum(-1) + self.theta_h_row
            values["G"] = lin.dh.permute(1, 0, 2).reshape(-1, 2)
            values["g"] = g
            values["omega"] = self.omega_row
        if a is not None:
            values["a"] = a
        return {k: v.detach().numpy() for k, v in values.items()}

    # ---------------------------------------------------------------- KKT of the NLP
    def kkt_residual(self, X: Tensor, U: Tensor, S: Tensor, d: QPResult, lin: _Linearisation) -> float:
        """Scaled max-norm of the NLP's KKT residual at (X, U, S) with multipliers d."""
        sub = self.sub
        lam = torch.as_tensor(d.lam_dyn)
        mu = torch.as_tensor(d.mu_obs)
        gX = 2.0 * self.Wx * (X - self.x_ref)
        gX[sub.terminal] += self.gamma_N * lin.dVf
        gX.index_add_(0, torch.as_tensor(sub.next), lam)
        gX.index_add_(0, torch.as_tensor(sub.prev), -(lin.A.transpose(-1, -2) @ lam.unsqueeze(-1)).squeeze(-1))
        gX[:, :2] += (mu[..., None] * lin.dh).sum(1)
        gX[sub.first] = 0.0  # x_0 = s: its multiplier absorbs these rows
        Up = U[self.node_of_row]
        gU = torch.zeros_like(U).index_add_(0, self.node_of_row, 2.0 * self.Wu_row * Up)
        gU.index_add_(0, self.node_of_row, -(lin.B.transpose(-1, -2) @ lam.unsqueeze(-1)).squeeze(-1))
        gU += torch.as_tensor(d.z_hi) - torch.as_tensor(d.z_lo)
        if d.lam_a is not None:
            gU[0] += torch.as_tensor(d.lam_a)
        gS = self.omega_row - mu - torch.as_tensor(d.zeta)
        stat = max(float(gX.abs().max()), float(gU.abs().max()), float(gS.abs().max()) if S.numel() else 0.0)
        defect = float((X[sub.next] - lin.F).abs().max())
        viol = lin.h + self.theta_h_row - S
        prim = max(defect, float(viol.clamp(min=0).max()) if S.numel() else 0.0)
        comp = float((mu * viol).abs().max()) if S.numel() else 0.0
        scale = 1.0 + float(self.Wx.abs().max() * (X - self.x_ref).abs().max())
        return max(stat / scale, prim, comp / scale)


def run_scp(
    problem: SCPProblem,
    init: Iterate,
    x0: Tensor,
    a: Tensor | None,
    settings: SCPSettings,
) -> SCPResult:
    """Run SCP from ``init`` until the NLP's KKT residual is below ``settings.kkt_tol``.

    Globalisation is a proximal trust region (Levenberg-Marquardt): a QP step is accepted when
    the exact-penalty merit does not rise by more than ``nonmonotone`` times the predicted
    decrease; otherwise rho grows tenfold and the QP is solved
    again.  Good steps shrink rho, so near the solution
    the iteration is plain SCP.
    """
    sub = problem.sub
    X, U, duals = init.X.clone(), init.U.clone(), init.duals
    S = _exact_slack(problem, X)
    timings = {"linearise": 0.0, "qp": 0.0, "globalise": 0.0}
    status, residual, it, qp_solves = "max_iter", float("inf"), 0, 0
    rho = settings.prox
    for it in range(settings.max_iter + 1):
        t0 = time.perf_counter()
        lin = problem.linearise(X, U)
        timings["linearise"] += time.perf_counter() - t0
        if duals is not None:
            residual = problem.kkt_residual(X, U, S, duals, lin)
            if residual <= settings.kkt_tol:
                status = "converged"
                break
        if it == settings.max_iter:
            break
        hess = problem.curvature(X, duals) if settings.curvature else None
        hess_np = None if hess is None else hess.numpy()
        for _ in range(settings.ls_max):
            t0 = time.perf_counter()
            qp = sub.solve(problem.qp_values(X, U, lin, x0, a, rho, hess), hess_np)
            timings["qp"] += time.perf_counter() - t0
            qp_solves += 1
            if qp.status != "solved":
                break
            t0 = time.perf_counter()
            ratio, Xq, Uq = _step_quality(problem, X, U, S, lin, qp)
            timings["globalise"] += time.perf_counter() - t0
            if ratio >= -settings.nonmonotone:
                rho = max(rho / 10.0, settings.prox) if ratio > 0.25 else rho
                break
            rho = max(10.0 * rho, 1e-2)
        else:
            status = "no_progress"
            break
        if qp.status != "solved":
            status = f"qp_failed:{qp.status}"
            break
        X, U, S, duals = Xq, Uq, torch.as_tensor(qp.S), qp
    if duals is None:  # the QP failed on the first iteration: no multipliers at all
        duals = qp
    timings["qp_solves"] = qp_solves
    return SCPResult(X, U, S, duals, status, it, residual, timings)


def _exact_slack(problem: SCPProblem, X: Tensor) -> Tensor:
    h, _ = problem.mpc.obstacle_h_and_grad(X[:, :2])
    return torch.clamp(h + problem.theta_h_row, min=0.0)


def _step_quality(problem: SCPProblem, X, U, S, lin, qp: QPResult) -> tuple[float, Tensor, Tensor]:
    """Ratio of the actual to the predicted decrease of the merit function for a QP step."""
    Xq, Uq, Sq = torch.as_tensor(qp.X), torch.as_tensor(qp.U), torch.as_tensor(qp.S)
    nu_pen = 10.0 + 2.0 * float(np.abs(qp.lam_dyn).max())
    phi0, _ = problem.merit(X, U, nu_pen)
    phi1, _ = problem.merit(Xq, Uq, nu_pen)
    model1 = float(problem.model_cost(Xq, Uq, Sq, X, lin))
    predicted = phi0 - model1
    if predicted <= 1e-14 * max(1.0, abs(phi0)):
        # nothing left to gain by the model: a converged step (accept, KKT check decides)
        return 1.0, Xq, Uq
    return (phi0 - phi1) / predicted, Xq, Uq
