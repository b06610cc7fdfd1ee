r"""Sequential quadratic programming for the scenario-tree NLP (paper eq. MPC): the options
(:class:`SQPSettings`), the iterate and result types and the iteration itself
(:func:`run_sqp`, with its globalisation).  The problem it iterates on -- linearisation, QP
data, merit, the NLP's KKT residual -- is :class:`~torchship.mpc.sqp_problem.SQPProblem`
(re-exported here).

Each iteration, at the guess z̄ = (x̄, ū) of every scenario's trajectory:

1. *linearise* the dynamics eq. con-e (RK4, all M*N (scenario, stage) pairs in one batched
   call), the obstacle constraints eq. con-si1i (an inner approximation: h is concave) and
   the terminal cost at z̄ (:meth:`SQPProblem.linearise
   <torchship.mpc.sqp_problem.SQPProblem.linearise>`, the formulas in its module);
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

Everything here is numpy float64 on the SQP's row layout (why: :mod:`torchship.mpc.sqp_problem`).
Torch and autograd enter only after convergence (:mod:`torchship.mpc.controller`,
:mod:`torchship.mpc.sensitivity`).

A fixed point of the iteration with converged QP is a KKT point of the NLP, with the QP's
multipliers as the NLP's: the MPC returns those, and the gradients of
:mod:`torchship.mpc.controller` are evaluated there.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from torchship.mpc.solution import SolveStats
from torchship.mpc.sqp_problem import SQPProblem, _Linearisation, _rowwise
from torchship.mpc.subproblem import Multipliers, QPResult

__all__ = ["Iterate", "SQPProblem", "SQPResult", "SQPSettings", "run_sqp"]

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
