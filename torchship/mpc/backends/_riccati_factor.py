r"""The Riccati interior point's linear algebra, compiled with numba: the condensed Newton
matrix of one interior-point iteration factored by a Riccati recursion over the scenario
chains (:func:`_factor`, with its inertia), and the step solved with those factors
(:func:`_solve`).  The iteration that calls them is :mod:`torchship.mpc.backends._riccati_ipm`,
the backend :mod:`torchship.mpc.backends.riccati` (measurements: docs/design.md, "The solver").

**Slacks.**  Each slack S_{k,i,j} appears in its own two inequality rows only (barrier weights
w_a = y_a / t_a, w_b = y_b / t_b), so it is eliminated in closed form, a 1x1 Schur complement
with k_SS = w_a + w_b + delta: the curvature w_a (w_b + delta) / k_SS G_j^T G_j is left on
p = (x, y), and dS follows from k_SS dS - w_a G_j dp + g_S = 0 after the solve.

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
identity, du = 0).

**Inertia.**  With x_0 fixed, the reduced Hessian of the Newton QP on the dynamics' null space
is positive definite iff every H_uu of the recursion is (a nested Schur complement), and by
Sylvester's law the negative pivots of the H_uu's LDL^T factors (:func:`_ldl`, diagonal
pivoting) count its negative curvature directions: :func:`_factor` returns that count, or -1
for a singular block, and the iteration decides what to regularise.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_PIVOT = 1e-15  # relative LDL^T pivot threshold: below it a block counts as singular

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

