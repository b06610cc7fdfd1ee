r"""A structure-exploiting primal-dual interior point for the SQP's QP: a Riccati recursion over
the scenario tree's stages, compiled with numba, with an inertia test and regularisation.

The QP is the one :class:`~torchship.mpc.subproblem.QPSubproblem` defines (same parameter
values, same layouts, same sign convention of the multipliers):

.. math::

    \min\ f(z) = \sum W \odot X^2 + q_x^\top X + \sum W_u \odot U^2 + q_u^\top U
        + \sum_k \|L_k x_{k,N}\|^2 + \omega^\top S
        + \tfrac12 \sum_{k,i} z_{k,i}^\top H_{k,i} z_{k,i} + \tfrac12 \sum p^\top D_p\, p \\
    \text{s.t.}\ x_{k,i+1} = A_{k,i} x_{k,i} + B_{k,i} u_{n(k,i)} + c_{k,i}\ (\lambda),\quad
        x_{k,0} = s\ (\nu),\quad G_j p_{k,i} + g_{k,i,j} - S_{k,i,j} \le 0\ (\mu),\quad
        -S \le 0\ (\zeta),\quad a_{min} \le U \le a_{max}\ (z_{lo}, z_{hi}),

with z_{k,i} = (x_{k,i}, u_{n(k,i)}), p = (x, y) of a state row, dead inputs (and u_0 = a in the
Q problem) fixed.  H_{k,i} is the exact Lagrangian Hessian of the dynamics: indefinite.

**Interior point.**  Every inequality c_l(z) <= 0 gets a slack t_l >= 0 (c_l + t_l = 0) and a
multiplier y_l >= 0.  A Newton step on the perturbed KKT conditions
(grad f + D^T y + E^T lambda = 0, c + t = 0, t y = sigma mu) eliminates dt and dy,

.. math::

    dt = -r_p - D\,dz,\qquad dy = (-r_c - y\,dt) / t,\qquad
    (\nabla^2 f + D^\top \tfrac{y}{t} D + \delta I)\,dz + E^\top \lambda^+ = -\big(\nabla f + D^\top y
        + D^\top \tfrac{y r_p - r_c}{t}\big),\quad E\,dz = -r_E,

an equality-constrained QP in dz.  Each slack S_{k,i,j} appears in its own two rows only, so it
is eliminated in closed form (a 1x1 Schur complement), leaving curvature on p alone.  The
predictor-corrector is Mehrotra's (sigma = (mu_aff / mu)^3, second-order correction
dt_aff * dy_aff), with one fraction-to-boundary step length for primal and dual.

**Riccati recursion.**  Only trees whose inputs are shared at stage 0 alone are supported
(robust horizon N_r <= 1: one root input u_0 and independent scenario chains after it).  Per
scenario k, backward from P_N = Q_{k,N}, p_N = g_{k,N} (the condensed curvature and gradient):

.. math::

    H_{uu} = R + B^\top P B,\quad H_{ux} = S + B^\top P A,\quad H_{xx} = Q + A^\top P A,\quad
    h_u = g_u + B^\top(P e + p),\quad h_x = g_x + A^\top(P e + p),\\
    K = -H_{uu}^{-1} H_{ux},\quad k = -H_{uu}^{-1} h_u,\quad
    P \leftarrow H_{xx} + H_{ux}^\top K,\quad p \leftarrow h_x + H_{ux}^\top k,

with e = -(x_{+} - A x - B u - c) the dynamics residual.  At the root the scenarios' value
functions are summed: H_{uu}^0 = R_0 + \sum_k (H_{uu,k,0} + B_{k,0}^\top P_{k,1} B_{k,0}), and
x_{k,0} = s is fixed (dx_{k,0} = 0).  A forward pass gives du = K dx + k,
dx_{+} = A dx + B du + e and the dynamics' multipliers lambda_{k,i} = -(P_{k,i+1} dx_{k,i+1} +
p_{k,i+1}).  Fixed input components are eliminated (their rows of H_uu replaced by the
identity, du = 0); their multipliers, and nu of x_{k,0} = s, come from stationarity.

**Inertia and regularisation.**  With x_0 fixed, the reduced Hessian of the Newton QP on the
dynamics' null space is positive definite iff every H_uu of the recursion is (a nested Schur
complement), and by Sylvester's law the number of negative pivots of the H_uu's LDL^T
factors (diagonal pivoting) counts its negative curvature directions.  Two modes:

* default (``convexify=False``): negative pivots are kept and the step is the exact Newton
  step on the KKT conditions, as PIQP takes it (its LDL^T is not inertia-controlled either).
  The SQP's nonconvex QPs have local KKT points that are saddles of the QP (negative
  curvature the active constraints do not remove), and those are the steps the SQP has been
  taking with PIQP; a convexified step walks away from them.  Only a singular block
  (a pivot <= 1e-15 of its row's diagonal, or not finite) is regularised: the factorisation
  is repeated with delta*I added to the Hessian of all primal variables, delta grown as in
  IPOPT (first 1e-4, else a third of the last one, then x100 / x8; beyond 1e20:
  ``"inertia_failure"``).
* ``convexify=True``: wrong inertia is corrected the same way (delta until no pivot is
  negative), and a point whose last unregularised Newton matrix still had a negative pivot is
  reported ``"saddle"``, not ``"solved"``.

With delta > 0 the step is a proximal-point step (delta/2 |dz|^2 added); the residuals stay
those of the original QP, so a converged point is a KKT point of the QP itself.  ``info``
reports the largest delta, the iterations with negative curvature and the last matrix's
negative pivots.

**Start.**  From a guess (the SQP's linearisation point and multipliers, ``guess``), slacks
and multipliers pushed ``push`` inside their bounds: the interior point then stays at the KKT
point near the linearisation point (on these nonconvex QPs PIQP, started from its own default
point, lands more than 100 m away in 12 of 216 closed-loop QPs, measured).  Without a
guess, Mehrotra's start: a full affine step from a crude point (t = 1, y = omega / 2 or 1),
shifted into the interior.  A guess can start badly centred (a multiplier far from its
slack's mu / t): the fraction to the boundary then cuts every step to 1e-4-1e-9 and the run
ends at its iteration limit.  Such a run stops ``"jammed"`` after ``jam_window`` short steps
and restarts once from Mehrotra's start.  A QP this backend does not solve is handed to PIQP
(the rescue, ``RiccatiSettings.rescue``) unless that is switched off.

Termination (absolute plus relative, as PIQP): stationarity, primal feasibility and
complementarity y |c| of the returned point in the max-norm, each <= tol (1 + its scale), and
the interior point's mean complementarity <= tol.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit

from torchship.mpc.backends import make_backend
from torchship.mpc.backends.base import QPBackend
from torchship.mpc.subproblem import QPResult, QPSubproblem
from torchship.mpc.tree import RowLayout, ScenarioTree

__all__ = ["RiccatiBackend", "RiccatiSettings", "RiccatiSubproblem", "STATUS", "check_tree"]

#: kernel status codes
STATUS = ("solved", "max_iter", "saddle", "inertia_failure", "numerical_error", "jammed")
_TAU = 0.995  # fraction to the boundary

_PIVOT = 1e-15  # relative LDL^T pivot threshold: below it a block counts as singular
_DELTA_FIRST, _DELTA_MIN, _DELTA_MAX = 1e-4, 1e-20, 1e20




# reassociation and contraction (FMA) for the small dense products; no finite-math
# assumptions: NaN and inf must survive to the checks that turn them into a status
_FAST = {"reassoc", "contract", "nsz", "arcp"}
# numpy's floating-point rules in every kernel: a slack that reaches 0 makes inf/NaN, which the
# iteration's finiteness check turns into "numerical_error" (and the PIQP rescue), instead of
# Python's ZeroDivisionError escaping the solve (seen in a closed loop of the paper's RMPC)
_NUMPY = "numpy"

# ---------------------------------------------------------------------------- dense kernels
@njit(cache=True, fastmath=_FAST, error_model=_NUMPY)
def _ldl(Amat, L, dv, perm, n, W, diag):
    """Symmetric LDL^T with diagonal pivoting: Amat[perm][:, perm] = L diag(dv) L^T.

    W [n, n] and diag [n] are scratch.  Returns the number of negative pivots (the inertia, by Sylvester's law), or -1 when the
    largest remaining diagonal pivot is <= _PIVOT times its row's diagonal entry (singular, or
    an indefinite block that needs a 2x2 pivot): the caller then regularises.
    """
    for i in range(n):
        perm[i] = i
        diag[i] = abs(Amat[i, i])
        for j in range(n):
            W[i, j] = Amat[i, j]
    nneg = 0
    for j in range(n):
        # pivot: the largest remaining |diagonal| (keeps L bounded for 1x1 pivots)
        best = j
        for i in range(j + 1, n):
            if abs(W[i, i]) > abs(W[best, best]):
                best = i
        if best != j:
            for m in range(n):
                tmp = W[j, m]
                W[j, m] = W[best, m]
                W[best, m] = tmp
            for m in range(n):
                tmp = W[m, j]
                W[m, j] = W[m, best]
                W[m, best] = tmp
            for m in range(j):
                tmp = L[j, m]
                L[j, m] = L[best, m]
                L[best, m] = tmp
            tp = perm[j]
            perm[j] = perm[best]
            perm[best] = tp
            tmp = diag[j]
            diag[j] = diag[best]
            diag[best] = tmp
        d = W[j, j]
        # relative to the row's own diagonal (fixed inputs carry 1 next to 1e4-scaled rows)
        if not abs(d) > _PIVOT * diag[j] + 1e-300:  # also catches NaN
            return -1
        dv[j] = d
        if d < 0.0:
            nneg += 1
        L[j, j] = 1.0
        for i in range(j + 1, n):
            L[i, j] = W[i, j] / d
        for i in range(j + 1, n):
            for m in range(j + 1, n):
                W[i, m] -= L[i, j] * d * L[m, j]
        for i in range(j):
            L[i, j] = 0.0
    return nneg


@njit(cache=True, fastmath=_FAST, error_model=_NUMPY)
def _ldl_solve(L, dv, perm, b, out, n, w):
    """out = Amat^{-1} b from _ldl's factors (w [n] scratch: no allocation in the hot loop)."""
    for i in range(n):
        v = b[perm[i]]
        for k in range(i):
            v -= L[i, k] * w[k]
        w[i] = v
    for i in range(n):
        w[i] /= dv[i]
    for i in range(n - 1, -1, -1):
        v = w[i]
        for k in range(i + 1, n):
            v -= L[k, i] * w[k]
        w[i] = v
    for i in range(n):
        out[perm[i]] = w[i]


# ---------------------------------------------------------------------------- the QP pieces
@njit(cache=True, error_model=_NUMPY)
def _grad_f(X, U, S, W, qx, Wu, qu, LtL, G, om, Hs, pd, node, M, N, gX, gU, gS):
    """Gradient of the objective f (without the constraints' terms)."""
    nx = X.shape[0]
    No = S.shape[1]
    for r in range(nx):
        for j in range(6):
            gX[r, j] = 2.0 * W[r, j] * X[r, j] + qx[r, j]
        gX[r, 0] += pd[r, 0] * X[r, 0]
        gX[r, 1] += pd[r, 1] * X[r, 1]
        for j in range(No):
            gS[r, j] = om[r, j]
    for n in range(U.shape[0]):
        for j in range(3):
            gU[n, j] = 2.0 * Wu[n, j] * U[n, j] + qu[n, j]
    for k in range(M):
        rt = k * (N + 1) + N
        for a in range(6):
            v = 0.0
            for b in range(6):
                v += LtL[k, a, b] * X[rt, b]
            gX[rt, a] += v
        for i in range(N):
            d = k * N + i
            rp = k * (N + 1) + i
            n = node[k, i]
            for a in range(9):
                v = 0.0
                for b in range(6):
                    v += Hs[d, a, b] * X[rp, b]
                for b in range(3):
                    v += Hs[d, a, 6 + b] * U[n, b]
                if a < 6:
                    gX[rp, a] += v
                else:
                    gU[n, a - 6] += v


@njit(cache=True, error_model=_NUMPY)
def _dyn_residual(X, U, A, B, c, node, M, N, out):
    """out = x_{k,i+1} - A x_{k,i} - B u - c per dynamics row."""
    for k in range(M):
        for i in range(N):
            d = k * N + i
            rp = k * (N + 1) + i
            n = node[k, i]
            for a in range(6):
                v = X[rp + 1, a] - c[d, a]
                for b in range(6):
                    v -= A[d, a, b] * X[rp, b]
                for b in range(3):
                    v -= B[d, a, b] * U[n, b]
                out[d, a] = v


@njit(cache=True, error_model=_NUMPY)
def _ineq(X, U, S, G, g, lb, ub, ca, cb, ch, cl):
    """Inequality values c <= 0: obstacle rows, -S, U - ub, lb - U (inf for absent bounds)."""
    for r in range(X.shape[0]):
        for j in range(S.shape[1]):
            ca[r, j] = G[j, r, 0] * X[r, 0] + G[j, r, 1] * X[r, 1] + g[r, j] - S[r, j]
            cb[r, j] = -S[r, j]
    for n in range(U.shape[0]):
        for j in range(3):
            ch[n, j] = U[n, j] - ub[n, j]
            cl[n, j] = lb[n, j] - U[n, j]


# ---------------------------------------------------------------------------- factorisation
@njit(cache=True, error_model=_NUMPY)
def _fixed_blocks(W, Wu, LtL, Hs, pd, node, M, N, Q0, R0, Ssx):
    """The stage blocks of the objective's Hessian (once per solve): Q0 [M, N+1, 6, 6],
    R0 [nn, 3, 3] (a node's own input curvature plus that of every dynamics row using it),
    Ssx [M, N, 3, 6] (input-state cross terms)."""
    Q0[:] = 0.0
    R0[:] = 0.0
    for k in range(M):
        for i in range(N + 1):
            r = k * (N + 1) + i
            for a in range(6):
                Q0[k, i, a, a] = 2.0 * W[r, a]
            Q0[k, i, 0, 0] += pd[r, 0]
            Q0[k, i, 1, 1] += pd[r, 1]
        for a in range(6):
            for b in range(6):
                Q0[k, N, a, b] += LtL[k, a, b]
    for n in range(R0.shape[0]):
        for a in range(3):
            R0[n, a, a] = 2.0 * Wu[n, a]
    for k in range(M):
        for i in range(N):
            d = k * N + i
            n = node[k, i]
            for a in range(6):
                for b in range(6):
                    Q0[k, i, a, b] += Hs[d, a, b]
            for a in range(3):
                for b in range(6):
                    Ssx[k, i, a, b] = Hs[d, 6 + a, b]
                for b in range(3):
                    R0[n, a, b] += Hs[d, 6 + a, 6 + b]


@njit(cache=True, fastmath=_FAST, error_model=_NUMPY)
def _factor(A, B, G, node, fixed, M, N, wa, wb, wh, wl, hmask, lmask, delta,
            Q0, R0, Ssx, Q, R, P, Luu, Duu, Puu, Kmat, Hux):
    """Riccati factorisation of the condensed Newton matrix.

    Q0/R0/Ssx: the objective's blocks (:func:`_fixed_blocks`); Q [M, N+1, 6, 6], R [nn, 3, 3]:
    the condensed blocks (barrier terms added, S eliminated, + delta I); P [M, N+1, 6, 6]
    cost-to-go; Luu/Duu/Puu [M, N, ...] the LDL^T factors of H_uu (the root's in slot [0, 0],
    which the chains do not use: their stage 0 has no own input); Kmat [M, N, 3, 6] feedback;
    Hux [M, N, 3, 6].  Returns the number of negative pivots of all H_uu (0: the reduced
    Hessian is positive definite) or -1 on a singular block.
    """
    No = wa.shape[1]
    nn = R.shape[0]
    for k in range(M):
        for i in range(N + 1):
            r = k * (N + 1) + i
            for a in range(6):
                for b in range(6):
                    Q[k, i, a, b] = Q0[k, i, a, b]
                Q[k, i, a, a] += delta
            for j in range(No):
                kss = wa[r, j] + wb[r, j] + delta
                w = wa[r, j] - wa[r, j] * wa[r, j] / kss  # = wa (wb + delta) / kss
                g0 = G[j, r, 0]
                g1 = G[j, r, 1]
                Q[k, i, 0, 0] += w * g0 * g0
                Q[k, i, 0, 1] += w * g0 * g1
                Q[k, i, 1, 0] += w * g0 * g1
                Q[k, i, 1, 1] += w * g1 * g1
    for n in range(nn):
        for a in range(3):
            for b in range(3):
                R[n, a, b] = R0[n, a, b]
            R[n, a, a] += delta
            if hmask[n, a]:
                R[n, a, a] += wh[n, a]
            if lmask[n, a]:
                R[n, a, a] += wl[n, a]
    # backward recursion per scenario chain
    PA = np.empty((6, 6))
    PB = np.empty((6, 3))
    Huu = np.empty((3, 3))
    Huu0 = np.empty((3, 3))
    Wk = np.empty((3, 3))
    dk = np.empty(3)
    nneg = 0
    col = np.empty(3)
    sol = np.empty(3)
    for a in range(3):
        for b in range(3):
            Huu0[a, b] = R[0, a, b]
    for k in range(M):
        for a in range(6):
            for b in range(6):
                P[k, N, a, b] = Q[k, N, a, b]
        for i in range(N - 1, -1, -1):
            d = k * N + i
            n = node[k, i]
            Pn = P[k, i + 1]
            Ad = A[d]
            Bd = B[d]
            for a in range(6):
                for b in range(6):
                    v = 0.0
                    for m in range(6):
                        v += Pn[a, m] * Ad[m, b]
                    PA[a, b] = v
                for b in range(3):
                    v = 0.0
                    for m in range(6):
                        v += Pn[a, m] * Bd[m, b]
                    PB[a, b] = v
            for a in range(3):
                for b in range(6):
                    v = Ssx[k, i, a, b]
                    for m in range(6):
                        v += Bd[m, a] * PA[m, b]
                    Hux[k, i, a, b] = v
                for b in range(3):
                    v = 0.0
                    for m in range(6):
                        v += Bd[m, a] * PB[m, b]
                    Huu[a, b] = v
            if i == 0:
                # the root input is shared: accumulate its block, x_{k,0} is fixed
                for a in range(3):
                    for b in range(3):
                        Huu0[a, b] += Huu[a, b]
                continue
            for a in range(3):
                for b in range(3):
                    Huu[a, b] += R[n, a, b]
            for a in range(3):
                if fixed[n, a]:  # eliminated component: du_a = 0
                    for b in range(3):
                        Huu[a, b] = 0.0
                        Huu[b, a] = 0.0
                    Huu[a, a] = 1.0
                    for b in range(6):
                        Hux[k, i, a, b] = 0.0
            neg = _ldl(Huu, Luu[k, i], Duu[k, i], Puu[k, i], 3, Wk, dk)
            if neg < 0:
                return -1
            nneg += neg
            for b in range(6):
                for a in range(3):
                    col[a] = Hux[k, i, a, b]
                _ldl_solve(Luu[k, i], Duu[k, i], Puu[k, i], col, sol, 3, dk)
                for a in range(3):
                    Kmat[k, i, a, b] = -sol[a]
            # P = Q + A^T P A + Hux^T K, symmetrised
            for a in range(6):
                for b in range(a, 6):
                    v = Q[k, i, a, b]
                    for m in range(6):
                        v += Ad[m, a] * PA[m, b]
                    for m in range(3):
                        v += Hux[k, i, m, a] * Kmat[k, i, m, b]
                    P[k, i, a, b] = v
                    P[k, i, b, a] = v
    for a in range(3):
        if fixed[0, a]:
            for b in range(3):
                Huu0[a, b] = 0.0
                Huu0[b, a] = 0.0
            Huu0[a, a] = 1.0
    neg = _ldl(Huu0, Luu[0, 0], Duu[0, 0], Puu[0, 0], 3, Wk, dk)
    return -1 if neg < 0 else nneg + neg


@njit(cache=True, fastmath=_FAST, error_model=_NUMPY)
def _solve(A, B, G, node, fixed, M, N, wa, wb, delta, e, gx, gu, gs,
           P, Luu, Duu, Puu, Kmat, Hux, dX, dU, dS, lam):
    """Backward vector pass and forward pass of the factored system.

    gx [nx, 6], gu [nn, 3], gs [nx, No]: condensed gradient (before eliminating S); e [nd, 6]
    the dynamics right-hand side.  Returns dX, dU, dS and the new dynamics multipliers lam.
    """
    No = gs.shape[1]
    nn = gu.shape[0]
    # eliminate S: gx_p += wa G gs / kss
    px = np.empty((M, N + 1, 6))
    kv = np.empty((M, N, 3))
    gxr = np.empty((gx.shape[0], 6))
    for r in range(gx.shape[0]):
        for a in range(6):
            gxr[r, a] = gx[r, a]
        for j in range(No):
            kss = wa[r, j] + wb[r, j] + delta
            f = wa[r, j] * gs[r, j] / kss
            gxr[r, 0] += f * G[j, r, 0]
            gxr[r, 1] += f * G[j, r, 1]
    h0 = np.zeros(3)
    for a in range(3):
        h0[a] = gu[0, a]
    v6 = np.empty(6)
    hu = np.empty(3)
    sol = np.empty(3)
    w3 = np.empty(3)
    for k in range(M):
        rt = k * (N + 1) + N
        for a in range(6):
            px[k, N, a] = gxr[rt, a]
        for i in range(N - 1, -1, -1):
            d = k * N + i
            n = node[k, i]
            Pn = P[k, i + 1]
            # v6 = P e + p
            for a in range(6):
                v = px[k, i + 1, a]
                for m in range(6):
                    v += Pn[a, m] * e[d, m]
                v6[a] = v
            for a in range(3):
                v = 0.0
                for m in range(6):
                    v += B[d, m, a] * v6[m]
                hu[a] = v
            if i == 0:
                for a in range(3):
                    h0[a] += hu[a]
                continue
            for a in range(3):
                hu[a] += gu[n, a]
                if fixed[n, a]:
                    hu[a] = 0.0
            _ldl_solve(Luu[k, i], Duu[k, i], Puu[k, i], hu, sol, 3, w3)
            for a in range(3):
                kv[k, i, a] = -sol[a]
            r = k * (N + 1) + i
            for a in range(6):
                v = gxr[r, a]
                for m in range(6):
                    v += A[d, m, a] * v6[m]
                for m in range(3):
                    v += Hux[k, i, m, a] * kv[k, i, m]
                px[k, i, a] = v
    for a in range(3):
        if fixed[0, a]:
            h0[a] = 0.0
    _ldl_solve(Luu[0, 0], Duu[0, 0], Puu[0, 0], h0, sol, 3, w3)
    for a in range(3):
        dU[0, a] = -sol[a]
    # forward pass
    for k in range(M):
        r0 = k * (N + 1)
        for a in range(6):
            dX[r0, a] = 0.0
        for i in range(N):
            d = k * N + i
            n = node[k, i]
            r = r0 + i
            if i > 0:
                for a in range(3):
                    v = kv[k, i, a]
                    for b in range(6):
                        v += Kmat[k, i, a, b] * dX[r, b]
                    dU[n, a] = v
            for a in range(6):
                v = e[d, a]
                for b in range(6):
                    v += A[d, a, b] * dX[r, b]
                for b in range(3):
                    v += B[d, a, b] * dU[n, b]
                dX[r + 1, a] = v
            # lam_{k,i} = -(P_{i+1} dx_{i+1} + p_{i+1})
            for a in range(6):
                v = px[k, i + 1, a]
                for b in range(6):
                    v += P[k, i + 1, a, b] * dX[r + 1, b]
                lam[d, a] = -v
    # dS from K_SS dS - wa G.dp + gs = 0
    for r in range(gx.shape[0]):
        for j in range(No):
            kss = wa[r, j] + wb[r, j] + delta
            gdp = G[j, r, 0] * dX[r, 0] + G[j, r, 1] * dX[r, 1]
            dS[r, j] = -(gs[r, j] - wa[r, j] * gdp) / kss
    for n in range(nn):
        for a in range(3):
            if fixed[n, a]:
                dU[n, a] = 0.0


# ---------------------------------------------------------------------------- the iteration
@njit(cache=True, error_model=_NUMPY)
def _max_abs(x):
    m = 0.0
    xf = x.ravel()
    for idx in range(xf.size):
        m = max(m, abs(xf[idx]))
    return m


@njit(cache=True, error_model=_NUMPY)
def _kkt(X, U, S, lam, ya, yb, yh, yl, A, B, c, W, qx, Wu, qu, LtL, G, g, om, Hs, pd, node, lb, ub,
         fixed, hmask, lmask, M, N, gX, gU, gS, rX, rU, rS, rdyn, ca, cb, ch, cl):
    """Residuals of the QP's KKT conditions at a primal-dual point.

    Fills gX/gU/gS (grad f), rX/rU/rS (grad of the Lagrangian without the x0/fixed-input
    multipliers: those rows are not checked), rdyn, c.  Returns (stationarity, primal,
    complementarity, dual scale, primal scale).
    """
    _grad_f(X, U, S, W, qx, Wu, qu, LtL, G, om, Hs, pd, node, M, N, gX, gU, gS)
    _dyn_residual(X, U, A, B, c, node, M, N, rdyn)
    _ineq(X, U, S, G, g, lb, ub, ca, cb, ch, cl)
    nx = X.shape[0]
    No = S.shape[1]
    sd = max(_max_abs(gX), _max_abs(gU), _max_abs(gS))
    cons = 0.0
    for r in range(nx):
        for a in range(6):
            rX[r, a] = 0.0
        for j in range(No):
            rX[r, 0] += ya[r, j] * G[j, r, 0]
            rX[r, 1] += ya[r, j] * G[j, r, 1]
            rS[r, j] = -ya[r, j] - yb[r, j]
    for n in range(U.shape[0]):
        for a in range(3):
            rU[n, a] = 0.0
            if hmask[n, a]:
                rU[n, a] += yh[n, a]
            if lmask[n, a]:
                rU[n, a] -= yl[n, a]
    for k in range(M):
        for i in range(N):
            d = k * N + i
            rp = k * (N + 1) + i
            n = node[k, i]
            for a in range(6):
                rX[rp + 1, a] += lam[d, a]
                v = 0.0
                for m in range(6):
                    v += A[d, m, a] * lam[d, m]
                rX[rp, a] -= v
            for a in range(3):
                v = 0.0
                for m in range(6):
                    v += B[d, m, a] * lam[d, m]
                rU[n, a] -= v
    cons = max(_max_abs(rX), _max_abs(rU), _max_abs(rS))
    stat = 0.0
    for r in range(nx):
        first = r % (N + 1) == 0
        for a in range(6):
            rX[r, a] += gX[r, a]
            if not first:
                stat = max(stat, abs(rX[r, a]))
        for j in range(No):
            rS[r, j] += gS[r, j]
            stat = max(stat, abs(rS[r, j]))
    for n in range(U.shape[0]):
        for a in range(3):
            rU[n, a] += gU[n, a]
            if not fixed[n, a]:
                stat = max(stat, abs(rU[n, a]))
    prim = _max_abs(rdyn)
    comp = 0.0
    for r in range(nx):
        for j in range(No):
            prim = max(prim, ca[r, j], cb[r, j])
            comp = max(comp, abs(ya[r, j] * ca[r, j]), abs(yb[r, j] * cb[r, j]))
    for n in range(U.shape[0]):
        for a in range(3):
            if hmask[n, a]:
                prim = max(prim, ch[n, a])
                comp = max(comp, abs(yh[n, a] * ch[n, a]))
            if lmask[n, a]:
                prim = max(prim, cl[n, a])
                comp = max(comp, abs(yl[n, a] * cl[n, a]))
    sp_ = max(_max_abs(X), _max_abs(U), _max_abs(c))
    return stat, prim, comp, max(sd, cons), sp_


@njit(cache=True, error_model=_NUMPY)
def _shift(t, y, mask):
    """Mehrotra's starting point for one group of slacks and multipliers: the affine step's
    (t, y), shifted into the interior and balanced (Nocedal & Wright, eq. 16.60 ff.)."""
    tf = t.ravel()
    yf = y.ravel()
    mf = mask.ravel()
    tmin = np.inf
    ymin = np.inf
    cnt = 0
    for idx in range(t.size):
        if mf[idx]:
            tmin = min(tmin, tf[idx])
            ymin = min(ymin, yf[idx])
            cnt += 1
    if cnt == 0:
        return
    dt = max(-1.5 * tmin, 0.0)
    dy = max(-1.5 * ymin, 0.0)
    ty = 0.0
    st = 0.0
    sy = 0.0
    for idx in range(t.size):
        if mf[idx]:
            tv = tf[idx] + dt
            yv = yf[idx] + dy
            ty += tv * yv
            st += tv
            sy += yv
    dt2 = 0.5 * ty / sy if sy > 0 else 0.0
    dy2 = 0.5 * ty / st if st > 0 else 0.0
    # keep both strictly positive even when the affine point is degenerate
    floor_t = 1e-8 * max(1.0, st / cnt)
    floor_y = 1e-8 * max(1.0, sy / cnt)
    for idx in range(t.size):
        if mf[idx]:
            tf[idx] = max(tf[idx] + dt + dt2, floor_t)
            yf[idx] = max(yf[idx] + dy + dy2, floor_y)


@njit(cache=True, error_model=_NUMPY)
def _step_to_boundary(v, dv, mask, alpha):
    """Largest step <= alpha keeping v + step dv >= 0 where mask."""
    vf = v.ravel()
    df = dv.ravel()
    mf = mask.ravel()
    for idx in range(vf.size):
        if mf[idx] and df[idx] < 0.0:
            alpha = min(alpha, -vf[idx] / df[idx])
    return alpha


@njit(cache=True, error_model=_NUMPY)
def _step_all(alpha, ta, dta, tb, dtb, th, dth, tl, dtl, ya, dya, yb, dyb, yh, dyh, yl, dyl, ones, hmask, lmask):
    """The largest step <= alpha keeping every slack (t) and multiplier (y) nonnegative."""
    alpha = _step_to_boundary(ta, dta, ones, alpha)
    alpha = _step_to_boundary(tb, dtb, ones, alpha)
    alpha = _step_to_boundary(th, dth, hmask, alpha)
    alpha = _step_to_boundary(tl, dtl, lmask, alpha)
    alpha = _step_to_boundary(ya, dya, ones, alpha)
    alpha = _step_to_boundary(yb, dyb, ones, alpha)
    alpha = _step_to_boundary(yh, dyh, hmask, alpha)
    return _step_to_boundary(yl, dyl, lmask, alpha)


@njit(cache=True, error_model=_NUMPY)
def _ipm(A, B, c, W, qx, Wu, qu, LtL, x0, G, g, om, Hs, pd, node, lb, ub, fixed, ufix, tol, max_iter,
         X, U, S, lam, ya, yb, yh, yl, ta, tb, th, tl, warm, push, convexify, prox, trace, nu, eta,
         jam_window, jam_step):
    """Mehrotra predictor-corrector; X..tl are in/out (the start when ``warm``).

    Stops ``"jammed"`` (code 5) when ``jam_window`` > 0 consecutive steps were all shorter
    than ``jam_step`` (the fraction to the boundary blocks every direction).

    nu [M, 6], eta [3] (out): the multipliers of x_{k,0} = s and of the root's fixed inputs,
    from stationarity at the returned point (the Lagrangian's gradient in those rows).

    Returns (status code, iterations, largest delta, factorisations, stationarity, primal,
    complementarity).
    """
    M, N = node.shape
    nx = X.shape[0]
    nn = U.shape[0]
    nd = A.shape[0]
    No = S.shape[1]
    hmask = np.isfinite(ub) & ~fixed
    lmask = np.isfinite(lb) & ~fixed
    ones = np.ones((nx, No), dtype=np.bool_)
    m_tot = 2 * nx * No + hmask.sum() + lmask.sum()
    # work arrays
    gX = np.empty((nx, 6)); gU = np.empty((nn, 3)); gS = np.empty((nx, No))
    rX = np.empty((nx, 6)); rU = np.empty((nn, 3)); rS = np.empty((nx, No))
    rdyn = np.empty((nd, 6)); e = np.empty((nd, 6))
    ca = np.empty((nx, No)); cb = np.empty((nx, No)); ch = np.empty((nn, 3)); cl = np.empty((nn, 3))
    wa = np.empty((nx, No)); wb = np.empty((nx, No)); wh = np.zeros((nn, 3)); wl = np.zeros((nn, 3))
    Q = np.empty((M, N + 1, 6, 6)); R = np.empty((nn, 3, 3)); Ssx = np.empty((M, N, 3, 6))
    Q0 = np.empty((M, N + 1, 6, 6)); R0 = np.empty((nn, 3, 3))
    _fixed_blocks(W, Wu, LtL, Hs, pd, node, M, N, Q0, R0, Ssx)
    P = np.empty((M, N + 1, 6, 6)); Luu = np.zeros((M, N, 3, 3)); Kmat = np.empty((M, N, 3, 6))
    Hux = np.empty((M, N, 3, 6)); Duu = np.ones((M, N, 3)); Puu = np.zeros((M, N, 3), dtype=np.int64)
    dX = np.empty((nx, 6)); dU = np.empty((nn, 3)); dS = np.empty((nx, No)); lamn = np.empty((nd, 6))
    dta = np.empty((nx, No)); dtb = np.empty((nx, No)); dth = np.zeros((nn, 3)); dtl = np.zeros((nn, 3))
    dya = np.empty((nx, No)); dyb = np.empty((nx, No)); dyh = np.zeros((nn, 3)); dyl = np.zeros((nn, 3))
    gx = np.empty((nx, 6)); gu = np.empty((nn, 3)); gs = np.empty((nx, No))
    rca = np.empty((nx, No)); rcb = np.empty((nx, No)); rch = np.zeros((nn, 3)); rcl = np.zeros((nn, 3))

    # fixed parts of the primal: x_{k,0} = s and fixed inputs, held exactly
    for k in range(M):
        for a in range(6):
            X[k * (N + 1), a] = x0[a]
    for n in range(nn):
        for a in range(3):
            if fixed[n, a]:
                U[n, a] = ufix[n, a]
    _ineq(X, U, S, G, g, lb, ub, ca, cb, ch, cl)
    if not warm:
        # slacks at their feasible value, and a well-centred start for the slacks t
        for r in range(nx):
            for j in range(No):
                S[r, j] = max(ca[r, j] + S[r, j], 0.0) + 1.0
                ta[r, j] = 1.0
                tb[r, j] = S[r, j]
                ya[r, j] = 0.5 * om[r, j]
                yb[r, j] = 0.5 * om[r, j]
        for n in range(nn):
            for a in range(3):
                th[n, a] = max(-ch[n, a], 1.0) if hmask[n, a] else 1.0
                tl[n, a] = max(-cl[n, a], 1.0) if lmask[n, a] else 1.0
                yh[n, a] = 1.0 if hmask[n, a] else 0.0
                yl[n, a] = 1.0 if lmask[n, a] else 0.0
        for d in range(nd):
            for a in range(6):
                lam[d, a] = 0.0
    else:
        # keep the warm point strictly inside: slacks and multipliers at least ``push`` (times
        # omega for the obstacle rows, whose multipliers sum to omega)
        for r in range(nx):
            for j in range(No):
                ta[r, j] = max(-ca[r, j], push)
                tb[r, j] = max(S[r, j], push)
                ya[r, j] = max(ya[r, j], push * om[r, j] + 1e-8)
                yb[r, j] = max(yb[r, j], push * om[r, j] + 1e-8)
        for n in range(nn):
            for a in range(3):
                th[n, a] = max(-ch[n, a], push) if hmask[n, a] else 1.0
                tl[n, a] = max(-cl[n, a], push) if lmask[n, a] else 1.0
                yh[n, a] = max(yh[n, a], push) if hmask[n, a] else 0.0
                yl[n, a] = max(yl[n, a], push) if lmask[n, a] else 0.0

    delta_last = 0.0
    delta_max = 0.0
    neg_iters = 0
    final_neg = 0
    nfact = 0
    it = 0
    status = 1
    stat = prim = comp = np.inf
    init_phase = not warm
    jam = 0
    for it in range(max_iter + 1):
        stat, prim, comp, sd, sp_ = _kkt(X, U, S, lam, ya, yb, yh, yl, A, B, c, W, qx, Wu, qu, LtL, G, g, om,
                                        Hs, pd, node, lb, ub, fixed, hmask, lmask, M, N, gX, gU, gS, rX, rU,
                                        rS, rdyn, ca, cb, ch, cl)
        if not (np.isfinite(stat) and np.isfinite(prim) and np.isfinite(comp)):
            status = 4
            break
        # the slacks t follow c once the point is primal feasible; measure the IP's own mu too
        mu = 0.0
        for r in range(nx):
            for j in range(No):
                mu += ta[r, j] * ya[r, j] + tb[r, j] * yb[r, j]
        for n in range(nn):
            for a in range(3):
                if hmask[n, a]:
                    mu += th[n, a] * yh[n, a]
                if lmask[n, a]:
                    mu += tl[n, a] * yl[n, a]
        mu /= max(m_tot, 1)
        trace[it, 0] = stat
        trace[it, 1] = prim
        trace[it, 2] = comp
        trace[it, 3] = mu
        converged = stat <= tol * (1.0 + sd) and prim <= tol * (1.0 + sp_) and comp <= tol * (1.0 + sp_)
        if converged and mu <= tol and not init_phase:
            status = 0
            break
        if it == max_iter:
            status = 1
            break
        # barrier weights
        for r in range(nx):
            for j in range(No):
                wa[r, j] = ya[r, j] / ta[r, j]
                wb[r, j] = yb[r, j] / tb[r, j]
        for n in range(nn):
            for a in range(3):
                wh[n, a] = yh[n, a] / th[n, a] if hmask[n, a] else 0.0
                wl[n, a] = yl[n, a] / tl[n, a] if lmask[n, a] else 0.0
        # inertia correction (IPOPT's rule): a singular block always, wrong inertia (negative
        # curvature on the dynamics' null space) only when convexifying
        delta = prox
        neg = _factor(A, B, G, node, fixed, M, N, wa, wb, wh, wl, hmask, lmask, delta,
                      Q0, R0, Ssx, Q, R, P, Luu, Duu, Puu, Kmat, Hux)
        nfact += 1
        final_neg = neg  # the inertia of the unregularised (delta = prox) matrix
        if neg > 0:
            neg_iters += 1
        if neg < 0 or (convexify and neg > 0):
            delta = max(prox, _DELTA_FIRST if delta_last == 0.0 else max(_DELTA_MIN, delta_last / 3.0))
            while True:
                neg = _factor(A, B, G, node, fixed, M, N, wa, wb, wh, wl, hmask, lmask,
                              delta, Q0, R0, Ssx, Q, R, P, Luu, Duu, Puu, Kmat, Hux)
                nfact += 1
                if neg == 0 or (neg > 0 and not convexify):
                    break
                delta *= 100.0 if delta_last == 0.0 else 8.0
                if delta > _DELTA_MAX:
                    break
            if delta > _DELTA_MAX:
                status = 3
                break
            delta_last = delta
        delta_max = max(delta_max, delta)
        for d in range(nd):
            for a in range(6):
                e[d, a] = -rdyn[d, a]
        # residuals of c + t = 0
        # predictor (sigma = 0) then corrector
        for phase in range(2):
            if phase == 0:
                # predictor (affine, sigma = 0)
                for r in range(nx):
                    for j in range(No):
                        rca[r, j] = ta[r, j] * ya[r, j]
                        rcb[r, j] = tb[r, j] * yb[r, j]
                for n in range(nn):
                    for a in range(3):
                        rch[n, a] = th[n, a] * yh[n, a] if hmask[n, a] else 0.0
                        rcl[n, a] = tl[n, a] * yl[n, a] if lmask[n, a] else 0.0
            else:
                alpha = _step_all(1.0, ta, dta, tb, dtb, th, dth, tl, dtl, ya, dya, yb, dyb, yh, dyh, yl, dyl,
                                  ones, hmask, lmask)
                mu_aff = 0.0
                for r in range(nx):
                    for j in range(No):
                        mu_aff += (ta[r, j] + alpha * dta[r, j]) * (ya[r, j] + alpha * dya[r, j])
                        mu_aff += (tb[r, j] + alpha * dtb[r, j]) * (yb[r, j] + alpha * dyb[r, j])
                for n in range(nn):
                    for a in range(3):
                        if hmask[n, a]:
                            mu_aff += (th[n, a] + alpha * dth[n, a]) * (yh[n, a] + alpha * dyh[n, a])
                        if lmask[n, a]:
                            mu_aff += (tl[n, a] + alpha * dtl[n, a]) * (yl[n, a] + alpha * dyl[n, a])
                mu_aff /= max(m_tot, 1)
                sigma = min(1.0, (mu_aff / mu) ** 3) if mu > 0 else 0.0
                sm = sigma * mu
                for r in range(nx):
                    for j in range(No):
                        rca[r, j] = ta[r, j] * ya[r, j] + dta[r, j] * dya[r, j] - sm
                        rcb[r, j] = tb[r, j] * yb[r, j] + dtb[r, j] * dyb[r, j] - sm
                for n in range(nn):
                    for a in range(3):
                        rch[n, a] = th[n, a] * yh[n, a] + dth[n, a] * dyh[n, a] - sm if hmask[n, a] else 0.0
                        rcl[n, a] = tl[n, a] * yl[n, a] + dtl[n, a] * dyl[n, a] - sm if lmask[n, a] else 0.0
            # condensed gradient: grad f + D^T (y + (y r_p - r_c) / t), r_p = c + t
            for r in range(nx):
                for a in range(6):
                    gx[r, a] = gX[r, a]
                for j in range(No):
                    rho_a = (ya[r, j] * (ca[r, j] + ta[r, j]) - rca[r, j]) / ta[r, j]
                    rho_b = (yb[r, j] * (cb[r, j] + tb[r, j]) - rcb[r, j]) / tb[r, j]
                    gx[r, 0] += (ya[r, j] + rho_a) * G[j, r, 0]
                    gx[r, 1] += (ya[r, j] + rho_a) * G[j, r, 1]
                    gs[r, j] = gS[r, j] - (ya[r, j] + rho_a) - (yb[r, j] + rho_b)
            for n in range(nn):
                for a in range(3):
                    v = gU[n, a]
                    if hmask[n, a]:
                        v += yh[n, a] + (yh[n, a] * (ch[n, a] + th[n, a]) - rch[n, a]) / th[n, a]
                    if lmask[n, a]:
                        v -= yl[n, a] + (yl[n, a] * (cl[n, a] + tl[n, a]) - rcl[n, a]) / tl[n, a]
                    gu[n, a] = v
            _solve(A, B, G, node, fixed, M, N, wa, wb, delta, e, gx, gu, gs, P, Luu, Duu, Puu, Kmat, Hux,
                   dX, dU, dS, lamn)
            # dt = -r_p - D dz, dy = (-r_c - y dt) / t
            for r in range(nx):
                for j in range(No):
                    ddp = G[j, r, 0] * dX[r, 0] + G[j, r, 1] * dX[r, 1] - dS[r, j]
                    dta[r, j] = -(ca[r, j] + ta[r, j]) - ddp
                    dtb[r, j] = -(cb[r, j] + tb[r, j]) + dS[r, j]
                    dya[r, j] = (-rca[r, j] - ya[r, j] * dta[r, j]) / ta[r, j]
                    dyb[r, j] = (-rcb[r, j] - yb[r, j] * dtb[r, j]) / tb[r, j]
            for n in range(nn):
                for a in range(3):
                    if hmask[n, a]:
                        dth[n, a] = -(ch[n, a] + th[n, a]) - dU[n, a]
                        dyh[n, a] = (-rch[n, a] - yh[n, a] * dth[n, a]) / th[n, a]
                    if lmask[n, a]:
                        dtl[n, a] = -(cl[n, a] + tl[n, a]) + dU[n, a]
                        dyl[n, a] = (-rcl[n, a] - yl[n, a] * dtl[n, a]) / tl[n, a]
            if init_phase:
                break
        if init_phase:
            # cold start: the full affine step from the crude point, shifted inside
            init_phase = False
            for r in range(nx):
                for a in range(6):
                    X[r, a] += dX[r, a]
                for j in range(No):
                    S[r, j] += dS[r, j]
                    ta[r, j] += dta[r, j]
                    tb[r, j] += dtb[r, j]
                    ya[r, j] += dya[r, j]
                    yb[r, j] += dyb[r, j]
            for n in range(nn):
                for a in range(3):
                    U[n, a] += dU[n, a]
                    if hmask[n, a]:
                        th[n, a] += dth[n, a]
                        yh[n, a] += dyh[n, a]
                    if lmask[n, a]:
                        tl[n, a] += dtl[n, a]
                        yl[n, a] += dyl[n, a]
            for d in range(nd):
                for a in range(6):
                    lam[d, a] = lamn[d, a]
            _shift(ta, ya, ones)
            _shift(tb, yb, ones)
            _shift(th, yh, hmask)
            _shift(tl, yl, lmask)
            trace[it, 4] = 1.0
            trace[it, 5] = delta
            continue
        tau = 1.0 - min(1.0 - _TAU, max(mu, 1e-12))
        alpha = _step_all(1.0 / tau, ta, dta, tb, dtb, th, dth, tl, dtl, ya, dya, yb, dyb, yh, dyh, yl, dyl,
                          ones, hmask, lmask)
        # fraction to the boundary 1 - min(0.005, mu): near-full steps in the superlinear tail
        alpha = min(1.0, tau * alpha)
        trace[it, 4] = alpha
        trace[it, 5] = delta
        if jam_window > 0 and alpha < jam_step:
            jam += 1
            if jam >= jam_window:
                # apply this step and stop: the caller restarts from another point
                status = 5
        else:
            jam = 0
        for r in range(nx):
            for a in range(6):
                X[r, a] += alpha * dX[r, a]
            for j in range(No):
                S[r, j] += alpha * dS[r, j]
                ta[r, j] += alpha * dta[r, j]
                tb[r, j] += alpha * dtb[r, j]
                ya[r, j] += alpha * dya[r, j]
                yb[r, j] += alpha * dyb[r, j]
        for n in range(nn):
            for a in range(3):
                U[n, a] += alpha * dU[n, a]
                if hmask[n, a]:
                    th[n, a] += alpha * dth[n, a]
                    yh[n, a] += alpha * dyh[n, a]
                if lmask[n, a]:
                    tl[n, a] += alpha * dtl[n, a]
                    yl[n, a] += alpha * dyl[n, a]
        for d in range(nd):
            for a in range(6):
                lam[d, a] += alpha * (lamn[d, a] - lam[d, a])
        if status == 5:
            it += 1  # the steps taken
            break
    if status == 0 and convexify and final_neg > 0:
        # the last Newton matrix (at the point the iteration converged from) had negative
        # curvature that the barrier terms did not cover: a saddle, not a local minimiser
        status = 2
    # rX, rU hold the gradient of the Lagrangian without these multipliers at the final point
    for k in range(M):
        for a in range(6):
            nu[k, a] = -rX[k * (N + 1), a]
    for a in range(3):
        eta[a] = -rU[0, a]
    return status, it, delta_max, nfact, neg_iters, final_neg, stat, prim, comp


# ---------------------------------------------------------------------------- the backend
def check_tree(tree: ScenarioTree) -> np.ndarray:
    """The tree's node index [M, N] if this backend supports it (inputs shared at stage 0 only)."""
    node = np.asarray(tree.node_index)
    M, N = node.shape
    chains = bool((node[:, 0] == node[0, 0]).all()) and len(np.unique(node[:, 1:])) == M * (N - 1)
    if not chains or node[0, 0] != 0:
        raise ValueError(
            f"the Riccati backend supports robust horizons N_r <= 1 (inputs shared at stage 0 "
            f"only), got a tree with robust_horizon={tree.robust_horizon}"
        )
    return node


def check_layout(rows: RowLayout, M: int, N: int) -> None:
    """The kernels' loops index state row k(N+1) + i and dynamics row kN + i by arithmetic on
    (k, i), the tree's :class:`~torchship.mpc.tree.RowLayout` by definition: a layout that ever
    differs must fail here, not give wrong steps."""
    k, i = np.divmod(np.arange(M * N), N)
    start = np.arange(M) * (N + 1)
    same = (np.array_equal(rows.prev, k * (N + 1) + i) and np.array_equal(rows.next, k * (N + 1) + i + 1)
            and np.array_equal(rows.first, start) and np.array_equal(rows.terminal, start + N))
    if not same:  # pragma: no cover - a structural bug, not user input
        raise RuntimeError("the tree's row layout is not the one the Riccati kernels index")


@dataclass(frozen=True)
class RiccatiSettings:
    """Options of the Riccati interior point (:class:`RiccatiBackend`).

    Args:
        convexify: correct wrong inertia too (IPOPT's rule, delta I until every H_uu is
            positive definite) and report a converged point whose reduced Hessian is not
            positive definite as ``"saddle"``.  Off (the default), negative curvature is kept
            in the Newton step (the pivoted LDL^T factors indefinite H_uu), as PIQP does: the
            SQP's nonconvex QPs have local KKT points that are saddles, and those are the steps
            the SQP takes (measured: convexifying fails on them or walks to far minima).
            Singular blocks are regularised in both modes.
        prox: a delta added to every Newton matrix (a proximal term on the step), >= 0.
        push: how far a ``guess``'s slacks and multipliers are pushed inside their bounds.
        push_scale: with a ``guess`` that carries the NLP's KKT residual r at it (the SQP's),
            the push is ``push_scale * r`` instead, within [1e-8, push]; None: always
            ``push``.  Near the NLP's solution its guess is near the QP's, and a start that
            close to complementarity needs fewer iterations: replaying 770 training solves of
            the default run (``scripts/replay_solves.py``, missions 1-4), 0.1 took 15 % fewer
            interior-point iterations and 3 % fewer SQP iterations than a fixed 1e-2.
        max_iter: interior-point iterations before giving up (and handing the QP to PIQP).
        jam_window, jam_step: stop a run whose last ``jam_window`` steps were all shorter
            than ``jam_step`` (0: never) and, from a ``guess``, restart once from Mehrotra's
            start before the rescue.  Measured on 4013 QPs of three closed-loop missions:
            187 warm runs ended at ``max_iter`` with steps of 1e-4-1e-9 (a start the
            fraction to the boundary blocks); the rule (8, 0.01) stops them after a median 13
            iterations and 6 runs that would have converged (after 23-58 iterations), and a
            cold restart solves most of them (80 of 98 in a median 19 iterations).  A
            quicker rule (4, 0.05) stopped 39 such runs, and the SQP alone then converged at
            5 fewer of the 376 hard states (``scripts/hard_states.py``: 367 against 372).
        rescue: solve a QP this backend fails on with PIQP (on the subproblem's canonical
            data; ``info["rescued"]`` then names the failure).  This is the QP-level rescue;
            the NLP-level fallback is IPOPT's (``ScenarioTreeMPC(fallback="ipopt")``).
    """

    convexify: bool = False
    prox: float = 0.0
    push: float = 1e-2
    push_scale: float | None = 0.1
    max_iter: int = 60
    jam_window: int = 8
    jam_step: float = 0.01
    rescue: bool = True

    def __post_init__(self) -> None:
        if not self.prox >= 0.0:
            raise ValueError(f"prox must be >= 0, got {self.prox!r}")
        if not 0.0 < self.push < 1.0:
            raise ValueError(f"push must be in (0, 1), got {self.push!r}")
        if isinstance(self.max_iter, bool) or not isinstance(self.max_iter, int) or self.max_iter < 1:
            raise ValueError(f"max_iter must be an integer >= 1, got {self.max_iter!r}")
        if isinstance(self.jam_window, bool) or not isinstance(self.jam_window, int) or self.jam_window < 0:
            raise ValueError(f"jam_window must be an integer >= 0, got {self.jam_window!r}")
        if not 0.0 < self.jam_step < 1.0:
            raise ValueError(f"jam_step must be in (0, 1), got {self.jam_step!r}")
        if self.push_scale is not None and not self.push_scale > 0.0:
            raise ValueError(f"push_scale must be None or > 0, got {self.push_scale!r}")
        # the kernel's argument types (numba compiles one specialisation per type)
        for name, kind in (("convexify", bool), ("prox", float), ("push", float), ("jam_step", float)):
            object.__setattr__(self, name, kind(getattr(self, name)))
        if self.push_scale is not None:
            object.__setattr__(self, "push_scale", float(self.push_scale))


class RiccatiBackend(QPBackend):
    """The subproblem's QP solved by the Riccati interior point of this module.

    It takes the structured linearisation as it comes (no canonical data), starts from the
    SQP's guess (``accepts_guess``) and composes with a second backend: a QP it fails on is
    solved by PIQP on the subproblem's canonical data (the rescue, ``settings.rescue``).

    Args:
        sub: the subproblem (its layout, bounds, tree and tolerance).
        max_iter: the PIQP rescue's iteration limit.
        settings: the interior point's options (:class:`RiccatiSettings`; None: the defaults).

    Raises:
        ValueError: for trees that share inputs beyond stage 0 (robust horizon >= 2).
    """

    name = "riccati"
    accepts_guess = True  # the SQP passes its linearisation point and multipliers to ``solve``

    def __init__(self, sub: QPSubproblem, max_iter: int, settings: RiccatiSettings | None = None) -> None:
        super().__init__(sub, max_iter)
        node = check_tree(sub.tree)
        check_layout(sub.rows, sub.M, sub.N)
        self.settings = RiccatiSettings() if settings is None else settings
        #: the backend that solves what this one fails on (None: report the failure)
        self.rescue: QPBackend | None = make_backend("piqp", sub, max_iter) if self.settings.rescue else None
        self.M, self.No, self.nx, self.nd, self.nn, self.tol = sub.M, sub.No, sub.nx, sub.nd, sub.nn, sub.tol
        nn = self.nn
        self._node = np.ascontiguousarray(node, dtype=np.int64)
        self._fixed = sub.dead.copy()
        if sub.fix_first_input:
            self._fixed[0] = True
        lb = np.array(np.broadcast_to(sub.a_min, (nn, 3)), dtype=float)
        ub = np.array(np.broadcast_to(sub.a_max, (nn, 3)), dtype=float)
        lb[self._fixed], ub[self._fixed] = -np.inf, np.inf
        self._lb_u, self._ub_u = lb, ub
        self._fix_first = sub.fix_first_input

    def reset(self) -> None:
        """The interior point keeps nothing between solves; its rescue may."""
        if self.rescue is not None:
            self.rescue.reset()

    def solve(
        self,
        values: dict[str, np.ndarray],
        hessian: np.ndarray | None = None,
        pos_diag: np.ndarray | None = None,
        tol: float | None = None,
        guess: tuple | None = None,
    ) -> QPResult:
        """Solve the QP with parameter ``values`` (see :meth:`QPSubproblem.solve`, which passes ``tol``).

        ``guess`` (X [M*(N+1), 6], U [num_nodes, 3], duals: QPResult or None[, the NLP's
        KKT residual there or None]): a starting point, the SQP's linearisation point and
        multipliers; slacks and multipliers are pushed ``push`` inside their bounds (less near
        the NLP's solution, see ``push_scale``).  Without it the start is Mehrotra's (an affine step from
        a crude point, shifted inside).  On the SQP's QPs the guess keeps the interior point at
        the KKT point near the linearisation point (measured: never farther from it than
        PIQP's) in fewer iterations.

        ``info``: ``delta`` (the largest regularisation used, 0 when no block needed it),
        ``negative_curvature_iterations`` (Newton matrices with wrong inertia),
        ``final_negative_pivots`` (at the solution: > 0 is a saddle), ``factorisations``, the
        final residuals, ``trace`` (per iteration: stationarity, primal, complementarity, mu,
        step, delta), after a restart ``restart`` (the warm run's status) and
        ``warm_iterations`` (counted in ``iterations``), and after the PIQP rescue, ``rescued``
        (this backend's status), ``riccati_iterations`` and ``riccati_time``.
        """
        res = self._solve_riccati(values, hessian, pos_diag, tol, guess)
        if res.status in ("jammed", "max_iter") and guess is not None:
            # a blocked warm start: once more from Mehrotra's start, its time and iterations
            # counted with the first run's
            first = res
            res = self._solve_riccati(values, hessian, pos_diag, tol, None)
            res.info.update(restart=first.status, warm_iterations=first.iterations)
            res.iterations += first.iterations
            res.solve_time += first.solve_time
        if res.status == "solved" or self.rescue is None:
            return res
        ref = self.rescue.solve(values, hessian, pos_diag, tol)
        ref.info.update(rescued=res.status, riccati_iterations=res.iterations, riccati_time=res.solve_time)
        ref.solve_time += res.solve_time
        return ref

    def _push(self, guess: tuple | None) -> float:
        """How far the guess is pushed inside (``push``, or ``push_scale`` times its residual)."""
        push, scale = self.settings.push, self.settings.push_scale
        residual = guess[3] if guess is not None and len(guess) > 3 else None
        if scale is None or residual is None or not np.isfinite(residual):
            return push
        return float(min(max(scale * residual, 1e-8), push))

    def _solve_riccati(self, values, hessian, pos_diag, tol, guess) -> QPResult:
        M, No, nx, nd, nn = self.M, self.No, self.nx, self.nd, self.nn
        f64 = lambda a, shape: np.ascontiguousarray(np.asarray(a, dtype=float).reshape(shape))  # noqa: E731
        A = f64(values["A"], (nd, 6, 6))
        B = f64(values["B"], (nd, 6, 3))
        Lt = f64(values["Lt"], (M, 6, 6))
        LtL = 2.0 * np.einsum("kab,kac->kbc", Lt, Lt)
        if No:
            G = f64(values["G"], (No, nx, 2))
            g, om = f64(values["g"], (nx, No)), f64(values["omega"], (nx, No))
        else:
            G, g, om = np.zeros((0, nx, 2)), np.zeros((nx, 0)), np.zeros((nx, 0))
        Hs = np.zeros((nd, 9, 9)) if hessian is None else f64(hessian, (nd, 9, 9))
        pd = np.zeros((nx, 2)) if pos_diag is None else f64(pos_diag, (nx, 2))
        ufix = np.zeros((nn, 3))
        if self._fix_first:
            ufix[0] = np.asarray(values["a"], dtype=float)
        tol = self.tol if tol is None else max(float(tol), self.tol)
        warm = guess is not None
        push = self._push(guess)
        if guess is not None:
            # a primal guess (the SQP's linearisation point): slacks at their optimal value,
            # multipliers at a centred default
            warm = True
            X = np.array(guess[0], dtype=float)
            U = np.clip(np.array(guess[1], dtype=float), self._lb_u, self._ub_u)
            viol = np.einsum("jrc,rc->rj", G, X[:, :2]) + g if No else np.zeros((nx, 0))
            S = np.maximum(viol, 0.0) + push
            duals = guess[2] if len(guess) > 2 else None
            if duals is not None and duals.mu_obs.shape != (nx, No):
                duals = None
            if duals is None:
                lam = np.zeros((nd, 6))
                ya, yb = 0.5 * om, 0.5 * om
                yh, yl = np.ones((nn, 3)), np.ones((nn, 3))
            else:  # the previous multipliers (the kernel pushes them inside)
                lam = np.array(duals.lam_dyn, dtype=float)
                ya, yb = np.array(duals.mu_obs, dtype=float), np.array(duals.zeta, dtype=float)
                yh, yl = np.array(duals.z_hi, dtype=float), np.array(duals.z_lo, dtype=float)
        else:
            # every state at s: the plan starts there (the origin can be far outside the
            # obstacle linearisations)
            X = np.tile(np.asarray(values["x0"], dtype=float), (nx, 1))
            U, S = np.clip(np.zeros((nn, 3)), self._lb_u, self._ub_u), np.zeros((nx, No))
            lam, ya, yb = np.zeros((nd, 6)), np.zeros((nx, No)), np.zeros((nx, No))
            yh, yl = np.zeros((nn, 3)), np.zeros((nn, 3))
        X[:, :] = np.where(np.isfinite(X), X, 0.0)
        # C order for every array the kernel writes: numba compiles one specialisation per
        # layout (a Fortran-ordered warm start from the SQP's shifted duals cost a 17 s compile)
        X, U, S, lam, ya, yb, yh, yl = (np.ascontiguousarray(v, dtype=float) for v in (X, U, S, lam, ya, yb, yh, yl))
        ta, tb, th, tl = np.empty((nx, No)), np.empty((nx, No)), np.empty((nn, 3)), np.empty((nn, 3))
        opts = self.settings
        trace = np.zeros((opts.max_iter + 1, 6))
        lam_x0, eta = np.empty((M, 6)), np.empty(3)
        t0 = time.perf_counter()
        code, iters, delta, nfact, neg_iters, final_neg, stat, prim, comp = _ipm(
            A, B, f64(values["c"], (nd, 6)), f64(values["W"], (nx, 6)), f64(values["qx"], (nx, 6)),
            f64(values["Wu"], (nn, 3)), f64(values["qu"], (nn, 3)), LtL, f64(values["x0"], (6,)),
            G, g, om, Hs, pd, self._node, self._lb_u, self._ub_u, self._fixed, ufix, tol, opts.max_iter,
            X, U, S, lam, ya, yb, yh, yl, ta, tb, th, tl, warm, push, opts.convexify, opts.prox, trace, lam_x0, eta,
            opts.jam_window, opts.jam_step,
        )
        elapsed = time.perf_counter() - t0
        status = STATUS[code]
        lam_a = eta if self._fix_first else None
        return QPResult(
            X=X, U=U, S=S, lam_dyn=lam, lam_x0=lam_x0, lam_a=lam_a, mu_obs=ya, zeta=yb,
            z_lo=np.where(np.isfinite(self._lb_u), yl, 0.0), z_hi=np.where(np.isfinite(self._ub_u), yh, 0.0),
            status=status, iterations=int(iters), solve_time=elapsed,
            info={"delta": float(delta), "factorisations": int(nfact), "negative_curvature_iterations": int(neg_iters),
                  "final_negative_pivots": int(final_neg), "stationarity": float(stat),
                  "primal": float(prim), "complementarity": float(comp), "trace": trace[: iters + 1]},
        )


class RiccatiSubproblem(QPSubproblem):
    """``QPSubproblem(..., solver="riccati")`` with the interior point's ``settings``.

    ``RiccatiSubproblem(tree, num_obstacles, a_min, a_max, tol=..., settings=RiccatiSettings(...))``:
    the subproblem's arguments, then the backend's options (:class:`RiccatiSettings`).
    """

    def __init__(self, tree: ScenarioTree, *args: Any, settings: RiccatiSettings | None = None, **kwargs: Any) -> None:
        check_tree(tree)  # before the cvxpy structure is compiled
        super().__init__(tree, *args, solver="riccati", backend_options={"settings": settings}, **kwargs)
