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
        min_iter: SQP iterations to take before the convergence check may stop (polishing a
            warm start, e.g. for finite differences of a slightly perturbed theta).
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
    H: Tensor | None = None  # dynamics curvature [nd, 9, 9] (exact Hessian mode with duals)
    pos_diag: Tensor | None = None  # obstacles' curvature on (x, y) [nx, 2]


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
        return torch.from_numpy(self.mpc.vessel.step_np(X[sub.prev].numpy(), Up.numpy(), self.mpc.dt))

    def linearise(self, X: Tensor, U: Tensor, duals: QPResult | None = None, exact: bool = False) -> _Linearisation:
        """Dynamics, obstacles and terminal cost to first order at (X, U) -- and, in exact
        mode with multipliers, the Lagrangian's curvature from the same RK4 pass."""
        sub = self.sub
        Up = (U[self.node_of_row] * self.mask_row).numpy()
        curvature = exact and duals is not None
        # numpy on the hot path: the same vessel code, ~3x cheaper than torch on 60 rows
        F, A, B, H = (
            torch.from_numpy(t) if t is not None else None
            for t in self.mpc.vessel.step_derivatives_np(
                X[sub.prev].numpy(), Up, self.mpc.dt, np.asarray(duals.lam_dyn) if curvature else None
            )
        )
        pos_diag = None
        if curvature:
            # sign: the Lagrangian has +lam^T (x_+ - F); d(u*mask)/du scales the thrust rows
            scale = torch.cat((torch.ones_like(X[sub.prev]), self.mask_row), dim=1)
            H = -H * scale[:, :, None] * scale[:, None, :]
            pos_diag = self.obstacle_curvature(duals)
        B = B * self.mask_row[:, None, :]
        h, dh = self.mpc.obstacle_h_and_grad(X[:, :2])
        Vf, dVf, d2Vf = self.mpc.theta.terminal_cost.quadratic_model(X[sub.terminal])
        return _Linearisation(F, A, B, h, dh, Vf, dVf, d2Vf, H, pos_diag)

    def model_cost(self, X: Tensor, U: Tensor, S: Tensor, Xbar: Tensor, lin: _Linearisation) -> Tensor:
        """Cost of the convex model at a QP point: Phi with the terminal cost replaced by its
        quadratic model around Xbar (quadratic terminal costs: the two are equal)."""
        XN = X[self.sub.terminal]
        dx = XN - Xbar[self.sub.terminal]
        evals, evecs = torch.linalg.eigh(0.5 * (lin.d2Vf + lin.d2Vf.transpose(-1, -2)))
        Hpsd = (evecs * evals.clamp(min=0.0)[..., None, :]) @ evecs.transpose(-1, -2)
        Vm = lin.Vf + (lin.dVf * dx).sum(-1) + 0.5 * (dx * (Hpsd @ dx.unsqueeze(-1)).squeeze(-1)).sum(-1)
        with torch.no_grad():
            Vf = self.mpc.theta.terminal_cost(XN)
            return self.mpc.cost(X, U, S) + self.gamma_N * (Vm - Vf).sum()

    def merit(self, X: Tensor, U: Tensor, lam: Tensor, penalty: float, F: Tensor | None = None) -> float:
        """Augmented-Lagrangian merit Phi + lam^T c + penalty/2 |c|^2 of the dynamics defects c.

        The exact L1 penalty rejected full SQP steps near the solution here (the Maratos
        effect: defects grow as O(step^2) on the curved kinematics); the smooth augmented
        Lagrangian with the QP's multipliers accepts them.  Slacks enter at their optimum.
        """
        F = self.rollout_rows(X, U) if F is None else F
        defect = X[self.sub.next] - F
        with torch.no_grad():
            phi = self.mpc.cost(X, U, _exact_slack(self, X))
        return float(phi + (lam * defect).sum() + 0.5 * penalty * (defect * defect).sum())

    # ---------------------------------------------------------------- QP data
    def obstacle_curvature(self, duals: QPResult) -> Tensor | None:
        """sum_j mu_j d2h_j/dp2 on every state row [nx, 2] (h_j is a quadratic: a diagonal).

        Like the dynamics' curvature it is not convexified (h is concave, so this is
        negative); the trust region's rho keeps each QP convex enough.  Dropping it (the
        classic inner-convexification SCP) made convergence linear where obstacles are active.
        """
        if not self.sub.No:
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
        parts = self.kkt_components(X, U, S, d, lin)
        return max(parts["stationarity"] / parts["scale"], parts["primal"], parts["complementarity"] / parts["scale"])

    def kkt_components(self, X: Tensor, U: Tensor, S: Tensor, d: QPResult, lin: _Linearisation) -> dict[str, float]:
        """Max-norms of the NLP's KKT conditions (eq. MPC) and the dual scale.

        Stationarity of the Lagrangian in x, u and sigma; primal feasibility (dynamics
        defects, tightened obstacle constraints, bounds, sigma >= 0); complementarity of the
        obstacle, slack and input-bound multipliers, which must be >= 0.
        """
        sub = self.sub
        lam = torch.as_tensor(d.lam_dyn)
        mu = torch.as_tensor(d.mu_obs)
        zeta = torch.as_tensor(d.zeta)
        z_lo, z_hi = torch.as_tensor(d.z_lo), torch.as_tensor(d.z_hi)
        gX = 2.0 * self.Wx * (X - self.x_ref)
        gX[sub.terminal] += self.gamma_N * lin.dVf
        gX.index_add_(0, torch.as_tensor(sub.next), lam)
        gX.index_add_(0, torch.as_tensor(sub.prev), -(lin.A.transpose(-1, -2) @ lam.unsqueeze(-1)).squeeze(-1))
        gX[:, :2] += (mu[..., None] * lin.dh).sum(1)
        gX[sub.first] = 0.0  # x_0 = s: its multiplier absorbs these rows
        Up = U[self.node_of_row]
        gU = torch.zeros_like(U).index_add_(0, self.node_of_row, 2.0 * self.Wu_row * Up)
        gU.index_add_(0, self.node_of_row, -(lin.B.transpose(-1, -2) @ lam.unsqueeze(-1)).squeeze(-1))
        gU += z_hi - z_lo
        if d.lam_a is not None:
            gU[0] += torch.as_tensor(d.lam_a)
        lo, hi = self.mpc.vessel.a_min, self.mpc.vessel.a_max
        viol = lin.h + self.theta_h_row - S
        free = slice(1, None) if d.lam_a is not None else slice(None)  # u_0 = a makes its bounds redundant
        stat = [gX, gU, self.omega_row - mu - zeta, (-mu).clamp(min=0), (-zeta).clamp(min=0)]
        prim = [X[sub.next] - lin.F, viol.clamp(min=0), (-S).clamp(min=0), (lo - U).clamp(min=0), (U - hi).clamp(min=0)]
        # mu + zeta = omega: the obstacle and slack multipliers are measured as fractions of
        # omega, so a 1e-12 rounding of an active slack is not inflated by omega = 1e3
        w = self.omega_row.clamp(min=1e-12)
        comp = [mu / w * viol, zeta / w * S, (z_lo * (U - lo))[free], (z_hi * (hi - U))[free]]
        # IPOPT's scaling of dual infeasibility and complementarity by the multipliers' mean
        # size: with u_0 = a the multiplier of a reaches 1e4, and rounding alone is 1e-12 of it
        duals = [d.lam_dyn, d.mu_obs, d.zeta, d.z_lo, d.z_hi] + ([d.lam_a] if d.lam_a is not None else [])
        mean = sum(float(np.abs(v).sum()) for v in duals) / max(1, sum(v.size for v in duals))
        amax = lambda ts: max((float(t.abs().max()) for t in ts if t.numel()), default=0.0)  # noqa: E731
        return {"stationarity": amax(stat), "primal": amax(prim), "complementarity": amax(comp),
                "scale": max(100.0, mean) / 100.0}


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
        lin = problem.linearise(X, U, duals, exact=settings.hessian == "exact")
        timings["linearise"] += time.perf_counter() - t0
        if duals is not None:
            residual = problem.kkt_residual(X, U, S, duals, lin)
            if residual <= settings.kkt_tol and it >= settings.min_iter:
                status = "converged"
                break
        if it == settings.max_iter:
            break
        hess, pos_diag = lin.H, lin.pos_diag
        hess_np = None if hess is None else hess.numpy()
        diag_np = None if pos_diag is None else pos_diag.numpy()
        for _ in range(settings.ls_max):
            t0 = time.perf_counter()
            # inexact SQP: the QP tolerance follows the NLP's residual down to qp_tol
            qp_tol = min(1e-6, 1e-2 * residual**2) if settings.inexact_qp and np.isfinite(residual) else None
            qp = sub.solve(problem.qp_values(X, U, lin, x0, a, rho, hess, pos_diag), hess_np, diag_np, qp_tol)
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
    phi0 = problem.merit(X, U, lam, penalty, lin.F)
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
    tiny = float((Xq - X).abs().max()) <= 1e-9 and float((Uq - U).abs().max()) <= 1e-9
    if tiny or (abs(predicted) <= noise and abs(phi0 - phi1) <= noise):
        # A (near) fixed point of the primal: the step only moves the multipliers, and merit
        # changes are rounding.  Accept; the KKT check decides.
        return 1.0, Xq, Uq
    if predicted <= noise:
        # The model sees nothing to gain: a step driven by the multipliers (a changed theta
        # at the old optimum).  Small ones are accepted for the KKT check to judge; large
        # ones mean the nonconvex QP found a saddle: reject and enlarge rho.
        small = float((Xq - X).abs().max()) <= 1e-2 and float((Uq - U).abs().max()) <= 1e-2
        return (1.0 if small else -1.0), Xq, Uq
    return (phi0 - phi1) / predicted, Xq, Uq
