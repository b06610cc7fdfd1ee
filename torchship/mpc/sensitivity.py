r"""Sensitivities of the MPC's solution d(x*, u*)/d theta by implicit differentiation (eq. MPC).

At a converged KKT point with strict complementarity, the active constraints c_A(z, theta) = 0
(dynamics, x_0 = s, u_0 = a, dead inputs, the strongly active obstacle, slack and input-bound
constraints) and stationarity define z*(theta) implicitly:

.. math::

    r(z, \nu, \theta) = \begin{bmatrix} \nabla_z \Phi(z; \theta) + J_A(z)^\top \nu \\
        c_A(z, \theta) \end{bmatrix} = 0, \qquad
    K = \begin{bmatrix} \nabla^2_{zz} \mathcal{L} & J_A^\top \\ J_A & 0 \end{bmatrix}.

For a loss with gradient g = dl/dz*, the vector-Jacobian product is
:math:`\bar\theta = -w^\top \partial r / \partial \theta` with :math:`K w = [g; 0]` (K is
symmetric).  Only Phi (weights, terminal cost) and the tightened obstacle constraints
(:math:`\partial c / \partial \theta^h = 1`) depend on theta, so
:math:`\bar\theta = -\nabla_\theta (w_z^\top \nabla_z \Phi) - \sum_{\text{active}} w_{\nu}`.
The initial state and the fixed first input enter only through eq. state-cons
(:math:`x_{k,0} - s = 0`) and eq. action-cons (:math:`u_{k,0} - a = 0`), so
:math:`\bar s = \sum_k w_{\nu, x_{k,0}}` and :math:`\bar a = w_{\nu, u_0}`: d pi / ds is the same
factorisation with one more right-hand side.
The Lagrangian Hessian is the exact one the SQP uses (cost, dynamics' RK4 curvature with the
multipliers, obstacles' curvature).  Weakly active constraints (zero multiplier) are treated
as inactive: there the solution map is only directionally differentiable.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch
from torch import Tensor

if TYPE_CHECKING:  # pragma: no cover
    from torchship.mpc.sqp import SQPProblem, SQPResult

__all__ = ["attach_sensitivity"]

# A constraint is strongly active when its multiplier is clearly positive AND it holds with
# equality: interior-point multipliers of inactive constraints are 1e-9..1e-8, not zero, and
# making those rows equalities gave wrong sensitivities (found by the IPOPT cross-check).
ACTIVE_MULTIPLIER = 1e-6  # relative to the multiplier's scale (omega, or 1 for bounds)
ACTIVE_RESIDUAL = 1e-7


class _KKTSystem:
    """The KKT matrix of the converged NLP and what backward needs; factorised on demand."""

    def __init__(self, problem: SQPProblem, res: SQPResult, fixed_action: bool,
                 objective: Callable[[Tensor, Tensor, Tensor], Tensor], theta_h: Tensor) -> None:
        self.problem, self.objective, self.theta_h = problem, objective, theta_h
        self.X, self.U, self.S = res.X, res.U, res.S  # numpy, the converged point
        self.duals, self.fixed = res.duals, fixed_action
        self._lu = None
        self.params: list[Tensor] = []

    # ------------------------------------------------------------------ layout
    def _layout(self) -> tuple[int, int, int]:
        nx, nn = self.X.shape[0], self.U.shape[0]
        return nx * 6, nn * 3, self.S.size

    def _assemble(self) -> sp.csc_matrix:
        pb, sub, d = self.problem, self.problem.sub, self.duals
        X, U = self.X, self.U
        nX, nU, nS = self._layout()
        n = nX + nU + nS
        xi = np.arange(nX).reshape(-1, 6)  # variable index of X[row, c]
        ui = nX + np.arange(nU).reshape(-1, 3)
        si = nX + nU + np.arange(nS).reshape(-1, max(sub.No, 1))[:, : sub.No]
        lin = pb.linearise(X, U, d, exact=True)
        rows, cols, vals = [], [], []

        def add(r, c, v):
            rows.append(np.asarray(r).ravel())
            cols.append(np.asarray(c).ravel())
            vals.append(np.asarray(v, dtype=float).ravel())

        # Hessian of the Lagrangian: stage weights, terminal cost, input weights, curvature
        add(xi, xi, 2.0 * pb.Wx)
        gN = pb.gamma_N
        term = xi[sub.rows.terminal]  # [M, 6]
        add(np.repeat(term[:, :, None], 6, 2), np.repeat(term[:, None, :], 6, 1), gN * lin.d2Vf)
        add(ui, ui, 2.0 * pb.Wu_node)
        cols9 = np.concatenate((xi[sub.rows.prev], ui[sub.rows.node_of_step]), axis=1)  # [nd, 9]
        add(np.repeat(cols9[:, :, None], 9, 2), np.repeat(cols9[:, None, :], 9, 1), lin.H)
        if lin.pos_diag is not None:
            add(xi[:, :2], xi[:, :2], lin.pos_diag)
        H = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
        # Jacobian of the active constraints, one block of rows at a time
        jr, jc, jv = [], [], []
        m = 0

        def con(local_rows, c, v, count):
            nonlocal m
            jr.append(m + np.asarray(local_rows).ravel())
            jc.append(np.asarray(c).ravel())
            jv.append(np.asarray(v, dtype=float).ravel())
            m += count

        nd = len(sub.rows.prev)
        eye6 = np.arange(nd * 6).reshape(nd, 6)
        A, B = lin.A, lin.B
        con(eye6, xi[sub.rows.next], np.ones((nd, 6)), 0)
        con(np.repeat(eye6[:, :, None], 6, 2), np.repeat(xi[sub.rows.prev][:, None, :], 6, 1), -A, 0)
        con(np.repeat(eye6[:, :, None], 3, 2), np.repeat(ui[sub.rows.node_of_step][:, None, :], 6, 1), -B, nd * 6)
        first = xi[sub.rows.first].ravel()
        self.x0_row0 = m  # the rows of eq. state-cons, [M, 6] in order
        con(np.arange(first.size), first, np.ones(first.size), first.size)
        fixed = np.zeros_like(self.U, dtype=bool)
        fixed[self.problem.nlp.dead_inputs()] = True
        if self.fixed:
            fixed[0] = True
        # the rows of eq. action-cons among the fixed inputs (boolean indexing is row-major)
        self.a_rows = m + np.searchsorted(np.flatnonzero(fixed.ravel()), np.arange(3)) if self.fixed else None
        f_idx = ui[fixed]
        con(np.arange(f_idx.size), f_idx, np.ones(f_idx.size), f_idx.size)
        # strongly active inequalities become equalities
        lo, hi = pb.a_min, pb.a_max
        Un = self.U
        z_act = (
            ((d.z_lo > ACTIVE_MULTIPLIER) & (np.abs(Un - lo) < ACTIVE_RESIDUAL))
            | ((d.z_hi > ACTIVE_MULTIPLIER) & (np.abs(hi - Un) < ACTIVE_RESIDUAL))
        ) & ~fixed
        b_idx = ui[z_act]
        con(np.arange(b_idx.size), b_idx, np.ones(b_idx.size), b_idx.size)
        omega = pb.omega_row
        viol = lin.h + pb.theta_h_row - self.S
        self.obs_active = np.argwhere(
            (d.mu_obs > ACTIVE_MULTIPLIER * omega) & (np.abs(viol) < ACTIVE_RESIDUAL)
        )  # [n_a, 2]: (row, obstacle)
        r_, j_ = self.obs_active[:, 0], self.obs_active[:, 1]
        na = len(r_)
        dh = lin.dh
        loc = np.arange(na)
        con(np.repeat(loc[:, None], 2, 1), xi[r_, :2], dh[r_, j_], 0)
        con(loc, si[r_, j_], -np.ones(na), na)
        s_idx = si[(d.zeta > ACTIVE_MULTIPLIER * omega) & (self.S < ACTIVE_RESIDUAL)]
        con(np.arange(s_idx.size), s_idx, np.ones(s_idx.size), s_idx.size)
        J = sp.csc_matrix((np.concatenate(jv), (np.concatenate(jr), np.concatenate(jc))), shape=(m, n))
        self.n, self.m = n, m
        self.obs_row0 = m - s_idx.size - na  # first active-obstacle row
        return sp.bmat([[H, J.T], [J, None]], format="csc")

    # ------------------------------------------------------------------ backward
    def adjoint(self, gX: Tensor, gU: Tensor) -> np.ndarray:
        """w = K^{-1} [g_z; 0] for the loss gradients on X and on the input nodes U."""
        if self._lu is None:
            self._lu = spla.splu(self._assemble())
        rhs = np.zeros(self.n + self.m)
        nX, nU, _ = self._layout()
        rhs[:nX] = gX.detach().reshape(-1).numpy()
        rhs[nX : nX + nU] = gU.detach().reshape(-1).numpy()
        w = self._lu.solve(rhs)
        if not np.isfinite(w).all():
            raise RuntimeError("the KKT matrix of the MPC is singular at this solution (LICQ or SOSC fails)")
        return w

    def theta_vjp(self, w: np.ndarray, params: list[Tensor]) -> list[Tensor | None]:
        """-grad_theta (w_z^T grad_z Phi) - sum of w over the active obstacle rows (theta^h)."""
        nX, nU, nS = self._layout()
        wz = torch.as_tensor(w[: nX + nU + nS])
        with torch.enable_grad():
            X = torch.tensor(self.X, requires_grad=True)
            U = torch.tensor(self.U, requires_grad=True)
            S = torch.tensor(self.S, requires_grad=True)
            phi = self.objective(X, U, S)
            gX, gU, gS = torch.autograd.grad(phi, (X, U, S), create_graph=True, allow_unused=True)
            parts = [gX.reshape(-1), gU.reshape(-1)] + ([gS.reshape(-1)] if gS is not None and nS else [])
            directional = (torch.cat(parts) * wz[: sum(p.numel() for p in parts)]).sum()
            grads = torch.autograd.grad(directional, params, allow_unused=True)
        out = [None if g is None else -g for g in grads]
        theta_h = self.theta_h
        for i, p in enumerate(params):
            if p is theta_h and len(self.obs_active):
                k = self.problem.rows.scen_of_row[self.obs_active[:, 0]]
                wn = torch.as_tensor(w[self.n + self.obs_row0 : self.n + self.obs_row0 + len(k)])
                extra = torch.zeros_like(theta_h).index_put_(
                    (torch.as_tensor(k), torch.as_tensor(self.obs_active[:, 1])), wn, accumulate=True
                )
                out[i] = (out[i] if out[i] is not None else torch.zeros_like(theta_h)) - extra
        return out

    def state_vjp(self, w: np.ndarray) -> Tensor:
        """s-bar = sum over the scenarios of w on the rows x_{k,0} - s = 0."""
        M = self.problem.sub.rows.first.size
        rows = w[self.n + self.x0_row0 : self.n + self.x0_row0 + 6 * M]
        return torch.as_tensor(rows.reshape(M, 6).sum(0))

    def action_vjp(self, w: np.ndarray) -> Tensor:
        """a-bar = w on the rows u_0 - a = 0 (a Q solve only)."""
        return torch.as_tensor(w[self.n + self.a_rows])


class _Sensitivity(torch.autograd.Function):
    """(s, a, theta...) -> (X*, U*) with the KKT vjp as backward."""

    @staticmethod
    def forward(ctx, system: _KKTSystem, state: Tensor, action: Tensor | None,  # type: ignore[override]
                *params: Tensor) -> tuple[Tensor, Tensor]:
        ctx.system = system
        ctx.save_for_backward(*params)
        return torch.tensor(system.X), torch.tensor(system.U)

    @staticmethod
    def backward(ctx, gX: Tensor, gU: Tensor):  # type: ignore[override]
        ctx.saved_tensors  # unpacking checks that theta was not modified in place since forward
        system: _KKTSystem = ctx.system
        gX = torch.zeros(system.X.shape, dtype=torch.float64) if gX is None else gX
        gU = torch.zeros(system.U.shape, dtype=torch.float64) if gU is None else gU
        w = system.adjoint(gX, gU)
        grads = system.theta_vjp(w, system.params) if any(ctx.needs_input_grad[3:]) else [None] * len(system.params)
        g_s = system.state_vjp(w) if ctx.needs_input_grad[1] else None
        g_a = system.action_vjp(w) if ctx.needs_input_grad[2] else None
        return (None, g_s, g_a, *grads)


def attach_sensitivity(problem: SQPProblem, res: SQPResult, fixed_action: bool, theta: torch.nn.Module,
                       objective: Callable[[Tensor, Tensor, Tensor], Tensor], state: Tensor,
                       action: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """X* [M*(N+1), 6] and input nodes U* with autograd (lazy KKT) to the learnable ``theta``,
    to the initial ``state`` s [6] and, for a Q solve, to the fixed first ``action`` a [3];
    ``objective``: Phi(X, U, S) of eq. MPC in torch, differentiable in theta."""
    params = [p for p in theta.parameters() if p.requires_grad]
    system = _KKTSystem(problem, res, fixed_action, objective, theta.theta_h)
    system.params = params
    return _Sensitivity.apply(system, state, action, *params)
