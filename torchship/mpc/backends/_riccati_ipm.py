r"""The Riccati interior point's iteration, compiled with numba: Mehrotra's predictor-corrector
on the QP of :mod:`torchship.mpc.backends.riccati` (:func:`_ipm`), with the QP's values and KKT
residuals it needs, its starting points and step lengths.  Each Newton system is factored and
solved by :mod:`torchship.mpc.backends._riccati_factor`; the backend (settings, start, the
rescue) is :mod:`torchship.mpc.backends.riccati` (measurements: docs/design.md, "The solver").

**Interior point.**  Every inequality c_l(z) <= 0 gets a slack t_l >= 0 (c_l + t_l = 0) and a
multiplier y_l >= 0.  A Newton step on the perturbed KKT conditions
(grad f + D^T y + E^T lambda = 0, c + t = 0, t y = sigma mu) eliminates dt and dy,

.. math::

    dt = -r_p - D\,dz,\qquad dy = (-r_c - y\,dt) / t,\qquad
    (\nabla^2 f + D^\top \tfrac{y}{t} D + \delta I)\,dz + E^\top \lambda^+ = -\big(\nabla f + D^\top y
        + D^\top \tfrac{y r_p - r_c}{t}\big),\quad E\,dz = -r_E,

an equality-constrained QP in dz, the Riccati recursion's.  The predictor-corrector is
Mehrotra's (sigma = (mu_aff / mu)^3, second-order correction dt_aff * dy_aff), with one
fraction-to-boundary step length for primal and dual.  The multipliers of fixed inputs and
nu of x_{k,0} = s come from stationarity at the returned point.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from torchship.mpc.backends._riccati_factor import _NUMPY, _factor, _fixed_blocks, _solve

#: kernel status codes (:func:`_ipm` returns the index)
STATUS = ("solved", "max_iter", "saddle", "inertia_failure", "numerical_error", "jammed")
_TAU = 0.995  # fraction to the boundary
_DELTA_FIRST, _DELTA_MIN, _DELTA_MAX = 1e-4, 1e-20, 1e20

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

