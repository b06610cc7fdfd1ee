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
   Hessian is the exact Hessian of the Lagrangian (SQP; the dynamics' curvature from
   :meth:`~torchship.vessel.CyberShip2.step_hessian` with the current multipliers);
4. globalise by a proximal trust region on the augmented-Lagrangian merit function
   :math:`\phi = \Phi + \lambda^\top c + \tfrac{\mu}{2}\|c\|^2`, :math:`c = x_{+} - f(x, u)`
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
        hessian: ``"exact"`` (SQP with the exact Lagrangian Hessian of the dynamics, the
            default: quadratic convergence, measured) or ``"gauss-newton"`` (cost Hessian
            only; linear convergence at a rate ~0.5 on the paper problem).
    """

    max_iter: int = 100
    kkt_tol: float = 1e-6
    prox: float = 1e-3
    ls_max: int = 8
    hessian: str = "exact"

    def __post_init__(self) -> None:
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

    def merit(self, X: Tensor, U: Tensor, lam: Tensor, penalty: float) -> float:
        """Augmented-Lagrangian merit Phi + lam^T c + penalty/2 |c|^2 of the dynamics defects c.

        The exact L1 penalty rejected full SQP steps near the solution here (the Maratos
        effect: defects grow as O(step^2) on the curved kinematics); the smooth augmented
        Lagrangian with the QP's multipliers accepts them.  Slacks enter at their optimum.
        """
        F = self.rollout_rows(X, U)
        defect = X[self.sub.next] - F
        h, _ = self.mpc.obstacle_h_and_grad(X[:, :2])
        slack = torch.clamp(h + self.theta_h_row, min=0.0)
        with torch.no_grad():
            Vf = self.mpc.theta.terminal_cost(X[self.sub.terminal])
        phi = self.stage_cost(X, U) + self.gamma_N * Vf.sum() + (self.omega_row * slack).sum()
        return float(phi + (lam * defect).sum() + 0.5 * penalty * (defect * defect).sum())

    # ---------------------------------------------------------------- QP data
    def curvature(self, X: Tensor, U: Tensor, duals: QPResult | None) -> Tensor | None:
        """Lagrangian Hessian of the dynamics terms, -d2(lam^T F)/d(x, u)^2  [nd, 9, 9] (exact).

        Not convexified: near a solution satisfying the second-order sufficient conditions the
        reduced Hessian is positive definite and the interior-point QP solver handles the
        indefinite blocks; far from it the trust region's rho makes the QP convex.  Gauss-Newton
        (dropping this term) converges only linearly here: tracking a target tens of metres
        away gives multipliers of 10-100 on the rotating kinematics.
        """
        if duals is None:
            return None
        lam = torch.as_tensor(duals.lam_dyn)
        mask = self.mask_row
        H = -self.mpc.vessel.step_hessian(X[self.sub.prev], U[self.node_of_row] * mask, self.mpc.dt, lam)
        scale = torch.cat((torch.ones_like(X[self.sub.prev]), mask), dim=1)  # d(u*mask)/du
        return H * scale[:, :, None] * scale[:, None, :]

    def obstacle_curvature(self, duals: QPResult | None) -> Tensor | None:
        """sum_j mu_j d2h_j/dp2 on every state row [nx, 2] (h_j is a quadratic: a diagonal)."""
        if duals is None or not self.sub.No:
            return None
        a = torch.stack([ob.inflated_radii for ob in self.mpc.obstacles])  # [No, 2]
        return (torch.as_tensor(duals.mu_obs)[..., None] * (-2.0 / (a * a))).sum(1)

    def qp_values(
        self, X: Tensor, U: Tensor, lin: _Linearisation, x0: Tensor, a: Tensor | None, prox: float,
        hess: Tensor | None = None, pos_diag: Tensor | None = None,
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
        if pos_diag is not None:
            qx[:, :2] -= pos_diag * X[:, :2]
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
        comp = 0.0
        if S.numel():  # mu (h + theta - S) = 0 and zeta S = 0, with the multipliers >= 0
            zeta = torch.as_tensor(d.zeta)
            comp = max(float((mu * viol).abs().max()), float((zeta * S).abs().max()))
            prim = max(prim, float((-S).clamp(min=0).max()))
            stat = max(stat, float((-mu).clamp(min=0).max()), float((-zeta).clamp(min=0).max()))
        lo, hi = self.mpc.vessel.a_min, self.mpc.vessel.a_max
        z_lo, z_hi = torch.as_tensor(d.z_lo), torch.as_tensor(d.z_hi)
        free = slice(1, None) if d.lam_a is not None else slice(None)  # u_0 = a makes its bounds redundant
        comp = max(
            comp,
            float((z_lo * (U - lo))[free].abs().max()),
            float((z_hi * (hi - U))[free].abs().max()),
        )
        prim = max(prim, float((lo - U).clamp(min=0).max()), float((U - hi).clamp(min=0).max()))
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
    the augmented-Lagrangian merit falls by at least 1e-4 of the model's predicted decrease;
    otherwise (or when the QP solver fails) rho grows tenfold and the QP is solved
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
        exact = settings.hessian == "exact"
        hess = problem.curvature(X, U, duals) if exact else None
        pos_diag = problem.obstacle_curvature(duals) if exact else None
        hess_np = None if hess is None else hess.numpy()
        diag_np = None if pos_diag is None else pos_diag.numpy()
        for _ in range(settings.ls_max):
            t0 = time.perf_counter()
            qp = sub.solve(problem.qp_values(X, U, lin, x0, a, rho, hess, pos_diag), hess_np, diag_np)
            timings["qp"] += time.perf_counter() - t0
            qp_solves += 1
            if qp.status == "solved":
                t0 = time.perf_counter()
                ratio, Xq, Uq = _step_quality(problem, X, U, S, lin, qp, hess, pos_diag)
                timings["globalise"] += time.perf_counter() - t0
                if ratio >= 1e-4:
                    rho = max(rho / 3.0, settings.prox) if ratio > 0.75 else rho
                    break
            # a rejected step, or a QP the indefinite curvature made too hard: shrink the region
            rho = max(10.0 * rho, 1e-2)
        else:
            status = "no_progress" if qp.status == "solved" else f"qp_failed:{qp.status}"
            break
        # Hold what is exactly known exactly, not to the interior-point solver's tolerance
        # (a slack of 1e-11 against its multiplier omega = 1e3 alone is a 1e-8 residual):
        # x_{k,0} = s, u_0 = a, the bounds, and the slacks at their optimum max(0, h + theta).
        Xq[sub.first] = x0
        Uq = torch.minimum(torch.maximum(Uq, problem.mpc.vessel.a_min), problem.mpc.vessel.a_max)
        if a is not None:
            Uq[0] = a
        X, U, S, duals = Xq, Uq, _exact_slack(problem, Xq), qp
    if duals is None:  # the QP failed on the first iteration: no multipliers at all
        duals = qp
    timings["qp_solves"] = qp_solves
    return SCPResult(X, U, S, duals, status, it, residual, timings)


def _exact_slack(problem: SCPProblem, X: Tensor) -> Tensor:
    h, _ = problem.mpc.obstacle_h_and_grad(X[:, :2])
    return torch.clamp(h + problem.theta_h_row, min=0.0)


def _step_quality(
    problem: SCPProblem, X, U, S, lin, qp: QPResult, hess: Tensor | None, pos_diag: Tensor | None = None
) -> tuple[float, Tensor, Tensor]:
    """Ratio of the actual to the predicted decrease of the merit function for a QP step."""
    Xq, Uq, Sq = torch.as_tensor(qp.X), torch.as_tensor(qp.U), torch.as_tensor(qp.S)
    if not (torch.isfinite(Xq).all() and torch.isfinite(Uq).all()):
        return -1.0, Xq, Uq
    lam = torch.as_tensor(qp.lam_dyn)
    penalty = 10.0 + float(lam.abs().max())
    phi0 = problem.merit(X, U, lam, penalty)
    phi1 = problem.merit(Xq, Uq, lam, penalty)
    model1 = float(problem.model_cost(Xq, Uq, Sq, X, lin))
    if hess is not None:
        dz = torch.cat((Xq[problem.sub.prev] - X[problem.sub.prev], (Uq - U)[problem.node_of_row]), dim=1)
        model1 += 0.5 * float((dz * (hess @ dz.unsqueeze(-1)).squeeze(-1)).sum())
    if pos_diag is not None:
        dp = Xq[:, :2] - X[:, :2]
        model1 += 0.5 * float((pos_diag * dp * dp).sum())
    predicted = phi0 - model1
    noise = 1e-9 * max(1.0, abs(phi0))
    if abs(predicted) <= noise and abs(phi0 - phi1) <= noise:
        return 1.0, Xq, Uq  # both changes are rounding: the KKT check decides
    if predicted <= noise:
        # The model predicts no decrease: at a fixed point (tiny step) accept and let the KKT
        # check decide; otherwise the (nonconvex) QP found a useless point: reject it.
        tiny = float((Xq - X).abs().max()) <= 1e-9 and float((Uq - U).abs().max()) <= 1e-9
        return (1.0 if tiny else -1.0), Xq, Uq
    return (phi0 - phi1) / predicted, Xq, Uq
