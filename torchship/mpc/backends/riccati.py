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

**Where it lives.**  This module holds the backend: its options (:class:`RiccatiSettings`),
the start, the restart and the PIQP rescue (:class:`RiccatiBackend`) and the checks of the
tree it supports.  The compiled kernels are two private modules:
:mod:`~torchship.mpc.backends._riccati_ipm` (the interior-point iteration: Newton step,
Mehrotra's predictor-corrector) and :mod:`~torchship.mpc.backends._riccati_factor` (the
Riccati recursion that factors and solves each Newton system, over trees with inputs shared
at stage 0 only: robust horizon N_r <= 1).  Measurements: docs/design.md, "The solver".

**Inertia and regularisation.**  The factorisation counts the negative pivots of the
Riccati recursion's H_uu blocks: their number is that of the Newton QP's negative curvature
directions on the dynamics' null space.  Two modes:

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

from torchship.mpc.backends import make_backend
from torchship.mpc.backends._riccati_ipm import STATUS, _ipm
from torchship.mpc.backends.base import QPBackend
from torchship.mpc.subproblem import QPResult, QPSubproblem
from torchship.mpc.tree import RowLayout, ScenarioTree

__all__ = ["RiccatiBackend", "RiccatiSettings", "RiccatiSubproblem", "STATUS", "check_tree"]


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
