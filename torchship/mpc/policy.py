r"""The solve policy: the SQP from a start, then an ordered chain of steps that may replace its
result.

One solve of eq. MPC is the SQP (:func:`~torchship.mpc.sqp.run_sqp`) from the start the
controller chose (a shifted warm start or the cold start, :mod:`torchship.mpc.warmstart`),
followed by the steps of :func:`default_steps`, in this order:

1. :class:`ColdRetry`: a warm-started SQP that did not converge runs once more from the cold
   start; the converged run is kept, else the one nearer to a KKT point.
2. :class:`IpoptFallback`: an SQP that still did not converge hands the NLP to IPOPT
   (:mod:`torchship.mpc.ipopt`), from the SQP's last iterate when that is near a KKT point,
   then cold; IPOPT's point is kept once the SQP's own KKT test accepts it.
3. :class:`StallRestart`: a converged warm V plan that gets the nominal scenario less than
   ``progress`` metres closer to X_ref is solved again from the cold start (the SQP alone),
   and the lower optimum is kept.

Each step sees the solve (:class:`Attempt`) and the result so far and returns it or a better
one; its :class:`~torchship.mpc.solution.SolveStats` count every run.  Another rule -- a
multi-start over the obstacles' sides, say -- is one more step in the chain.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, Sequence

import numpy as np

from torchship.mpc.parameters import MPCParameters, QuadraticTerminalCost
from torchship.mpc.solution import SolveStats
from torchship.mpc.sqp import Iterate, SQPProblem, SQPResult, SQPSettings, run_sqp
from torchship.mpc.subproblem import Multipliers
from torchship.mpc.warmstart import cold_start

if TYPE_CHECKING:
    from torchship.mpc.ipopt import IpoptNLP
    from torchship.mpc.nlp import ScenarioTreeNLP

__all__ = ["Attempt", "ColdRetry", "IpoptFallback", "StallRestart", "Step", "default_steps", "solve"]

#: the NLP-level fallback solvers (``ScenarioTreeMPC(fallback=...)``; None: none)
FALLBACKS = ("ipopt", None)
#: the largest scaled KKT residual of an SQP iterate IPOPT starts from
FALLBACK_GUESS_RESIDUAL = 0.1


@dataclass(frozen=True)
class Attempt:
    """One solve as the policy's steps see it.

    Args:
        problem: the solve's NLP for the SQP (theta fixed, the disturbance).
        s: [6] the state (in the solve's heading frame).
        a: [3] the fixed first input (Q), or None (V).
        warm: the SQP started from a warm start (a previous plan and its multipliers).
        settings: the SQP's options.
        theta: the MPC's parameters (IPOPT's NLP takes them as a vector).
    """

    problem: SQPProblem
    s: np.ndarray
    a: np.ndarray | None
    warm: bool
    settings: SQPSettings
    theta: MPCParameters

    def cold_sqp(self) -> SQPResult:
        """The SQP from the cold start."""
        return run_sqp(self.problem, cold_start(self.problem, self.s, self.a), self.s, self.a, self.settings)


class Step(Protocol):
    """A step of the policy: the result so far, or a better one."""

    def __call__(self, attempt: Attempt, res: SQPResult) -> SQPResult: ...


def solve(attempt: Attempt, init: Iterate, steps: Sequence[Step]) -> SQPResult:
    """The SQP from ``init``, then each of ``steps`` in order."""
    res = run_sqp(attempt.problem, init, attempt.s, attempt.a, attempt.settings)
    for step in steps:
        res = step(attempt, res)
    return res


def default_steps(fallback: str | None, restart_progress: float | None) -> tuple[Step, ...]:
    """The chain of the module docstring: the cold retry, IPOPT (``fallback="ipopt"``), the
    stall restart (``restart_progress`` metres, None: off)."""
    steps: list[Step] = [ColdRetry()]
    if fallback == "ipopt":
        steps.append(IpoptFallback())
    if restart_progress is not None:
        steps.append(StallRestart(restart_progress))
    return tuple(steps)


class ColdRetry:
    """A warm start the iteration cannot leave (a stall, or a divergence of the unstable model
    from a plan that no longer fits) is retried from the cold start's heading rollout: measured
    on four evaluation missions of the experiment, the cold SQP converged at 12 of 14 such
    states, at a fraction of IPOPT's time."""

    def __call__(self, attempt: Attempt, res: SQPResult) -> SQPResult:
        if res.status == "converged" or not attempt.warm:
            return res
        cold = attempt.cold_sqp()
        # the converged one, else the nearer to a KKT point (the fallback's start)
        kept = cold if cold.status == "converged" or cold.kkt_residual < res.kkt_residual else res
        kept.stats = dataclasses.replace(SolveStats.summed((cold.stats, res.stats)), cold_retry=True,
                                         cold_retry_taken=kept is cold, warm_iterations=res.iterations)
        return kept


class IpoptFallback:
    """The NLP solved by IPOPT from the SQP's last iterate (then cold), its point verified by
    the SQP; the failed result (with the attempt's stats) when neither converges.

    Needs the paper's terminal cost in closed form (a subclass may override ``forward``, which
    CasADi would not see); with another one the failed result stands.
    """

    @staticmethod
    def nlp(nlp: ScenarioTreeNLP, terminal_cost: QuadraticTerminalCost) -> IpoptNLP:
        """The fallback's IPOPT NLP for ``nlp``: shared in the process, keyed by the NLP's
        structure and the terminal cost's reference and smoothing (baked into the CasADi
        expressions), so a changed target gets its own; the MX graph, since a fallback runs
        rarely and its solvers then hold ~10 MB each, not ~45 (``scripts/bench_ipopt_graph.py``)."""
        from torchship.mpc.ipopt import IpoptNLP  # CasADi loads only when needed

        return IpoptNLP.shared(nlp, terminal_cost, max_iter=500, graph="mx")

    def __call__(self, attempt: Attempt, failed: SQPResult) -> SQPResult:
        from torchship.mpc.ipopt import theta_vector

        if failed.status == "converged" or type(attempt.theta.terminal_cost) is not QuadraticTerminalCost:
            return failed
        problem, s, a, settings = attempt.problem, attempt.s, attempt.a, attempt.settings
        t0 = time.perf_counter()
        nlp = self.nlp(problem.nlp, attempt.theta.terminal_cost)
        theta = theta_vector(attempt.theta)
        guesses = [] if (guess := self._guess(nlp, problem, failed, a)) is None else [guess]
        guesses.append(None)  # cold: the rollout guess
        result, iterations = failed, 0
        for guess in guesses:
            sol = nlp.solve(s, theta, a, disturbance=problem.disturbance, guess=guess)
            iterations += sol.iterations
            if not sol.success:
                continue
            parts = nlp.to_result(sol, problem.sub.dead)
            X, U = parts.pop("X"), parts.pop("U")
            parts.pop("S")
            # the SQP's KKT test at IPOPT's point (a few Newton steps if it is short of it)
            polished = run_sqp(problem, Iterate(X, U, Multipliers(**parts)), s, a,
                               dataclasses.replace(settings, max_iter=min(settings.max_iter, 10)))
            if polished.status == "converged":
                result = dataclasses.replace(polished, solver="ipopt", iterations=failed.iterations + polished.iterations)
                break
        runs = (failed.stats,) if result is failed else (failed.stats, result.stats)
        result.stats = dataclasses.replace(SolveStats.summed(runs), fallback=True, fallback_iterations=iterations,
                                           fallback_time=time.perf_counter() - t0, sqp_iterations=failed.iterations)
        return result

    @staticmethod
    def _guess(nlp: IpoptNLP, problem: SQPProblem, failed: SQPResult, a: np.ndarray | None):
        """IPOPT's start from the SQP's last iterate, or None where that is no start."""
        # the SQP's last iterate is a start only near a KKT point: measured on the closed loops
        # of the experiment's MPC, from iterates with a residual <= 0.1 IPOPT took 11-27
        # iterations against 34-65 cold, from worse ones 35-282 against 24-45
        near = np.isfinite(failed.kkt_residual) and failed.kkt_residual <= FALLBACK_GUESS_RESIDUAL
        if not (near and np.isfinite(failed.X).all() and np.isfinite(failed.U).all()):
            return None
        S = problem.slack(problem.obstacles(failed.X[:, :2])[0])
        d = failed.duals
        usable = d is not None and all(v is None or np.isfinite(v).all() for v in d.arrays())
        return nlp.guess_from(failed.X, failed.U, S, d if usable else None, a)


@dataclass(frozen=True)
class StallRestart:
    """A converged warm V plan that makes less than ``progress`` metres towards X_ref (while
    farther than twice that from it) is solved again from the cold start; the lower optimum
    is kept, the stats count both (``restart_iterations``: the SQP iterations of the other).

    The cold solve is the SQP's alone, without the fallback: the warm plan is a verified KKT
    point already, and the restart only looks for a lower one.  Replaying the default run's
    1312 training solves (``scripts/replay_solves.py``, 7 missions), 6 of the 18 restarts'
    cold SQPs stalled; IPOPT then converged every time, never lower than the warm plan, and
    took 59 % of the restarts' time.  A plan that already is a cold retry's is not restarted.
    """

    progress: float

    def __call__(self, attempt: Attempt, warm: SQPResult) -> SQPResult:
        if attempt.a is not None or not attempt.warm or warm.stats.cold_retry_taken \
                or not self.stalled(attempt.problem, attempt.s, warm):
            return warm
        problem = attempt.problem
        cold = attempt.cold_sqp()
        cost = lambda r: problem.cost(r.X, r.U, r.S)  # noqa: E731
        better = cold.status == "converged" and cost(cold) < cost(warm)
        kept, other = (cold, warm) if better else (warm, cold)
        kept.stats = dataclasses.replace(SolveStats.summed((kept.stats, other.stats)), restart=True,
                                         restart_taken=better, restart_iterations=other.iterations)
        return kept

    def stalled(self, problem: SQPProblem, s: np.ndarray, res: SQPResult) -> bool:
        """A converged plan that leaves the nominal scenario about as far from X_ref as it is."""
        if res.status != "converged":
            return False
        ref = problem.x_ref[:2]
        d0 = float(np.linalg.norm(s[:2] - ref))
        dN = float(np.linalg.norm(res.X[problem.sub.rows.terminal[0], :2] - ref))
        return d0 > 2.0 * self.progress and d0 - dN < self.progress
