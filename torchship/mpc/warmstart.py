r"""Where a solve starts: a previous plan shifted one stage ahead, or the cold start.

A :class:`WarmStart` is a converged plan -- the state s it was solved from, the trajectories
X [M*(N+1), 6], the input nodes U and the multipliers of eq. MPC -- in the solve's heading
frame.  For the next state s' it gives the SQP's first iterate (:meth:`WarmStart.guess`):

* the heading taken to the plan's frame, psi += 2 pi round((psi(s') - psi(s)) / 2 pi);
* unless s' = s, every scenario's trajectory, inputs and multipliers shifted one stage,
  x_{k,i} <- x_{k,i+1}, the last state extrapolated with the model and the last input,
  x_{k,N} <- f_k(x_{k,N}, u_{k,N-1}); the multipliers shifted alike, so that the first SQP
  iteration already has the Lagrangian's curvature (Gauss-Newton from a near solution
  overshoots);
* x_{k,0} = s' (eq. state-cons) and, for Q, u_0 = a (eq. action-cons).

Without a plan the start is the heading controller's rollout (:func:`cold_start`,
:mod:`torchship.mpc.guess`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from torchship.mpc.guess import heading_rollout
from torchship.mpc.solution import Solution, multipliers_of
from torchship.mpc.sqp import Iterate, SQPProblem, SQPResult
from torchship.mpc.subproblem import Multipliers
from torchship.mpc.tree import ScenarioTree

__all__ = ["WarmStart", "cold_start", "whole_turns"]


@dataclass(frozen=True)
class WarmStart:
    """A converged plan to start the next solve from (see the module docstring).

    Args:
        state: [6] the state s the plan was solved from (the solve's heading frame).
        X: [M*(N+1), 6] the states, in the row layout.
        U: [num_nodes, 3] the input nodes.
        duals: the plan's multipliers (None: primal only).
    """

    state: np.ndarray
    X: np.ndarray
    U: np.ndarray
    duals: Multipliers | None

    @classmethod
    def of_result(cls, s: np.ndarray, res: SQPResult) -> WarmStart:
        """The plan of a converged solve from s (its arrays shared, not copied)."""
        return cls(s.copy(), res.X, res.U, res.duals)

    @classmethod
    def of_solution(cls, sol: Solution, tree: ScenarioTree) -> WarmStart:
        """The plan (primal and multipliers) of a single, unbatched Solution."""
        if sol.states.ndim != 3:
            raise ValueError("warm_start must be a single Solution, not a batch")
        M, N, No = tree.num_scenarios, tree.horizon, sol.slacks.shape[-1]
        X = sol.states.detach().numpy().reshape(-1, 6)
        U = tree.to_nodes(sol.inputs.detach().numpy())
        return cls(X[0].copy(), X, U, multipliers_of(sol.duals, M, N, No))

    def guess(self, problem: SQPProblem, s: np.ndarray, a: np.ndarray | None) -> Iterate:
        """The SQP's first iterate for the solve from ``s`` (and ``a`` for Q)."""
        X, U, duals = self.X.copy(), self.U.copy(), self.duals
        # the guess in this solve's heading frame (its psi nearest s's)
        turns = whole_turns(s[2] - self.state[2])
        X[:, 2] += turns
        same = turns == 0.0 and np.array_equal(self.state, s)
        if not same:
            X, U = _shift(problem, X, U)
            duals = None if duals is None else _shift_duals(problem.nlp.tree, duals)
        X[problem.sub.rows.first] = s
        if duals is not None and (duals.lam_a is None) != (a is None):
            duals = dataclasses.replace(duals, lam_a=None if a is None else np.zeros(3))
        if a is not None:
            U[0] = a
        return Iterate(X, U, duals)


def cold_start(problem: SQPProblem, s: np.ndarray, a: np.ndarray | None) -> Iterate:
    """The heading controller's rollout on every scenario's model (:mod:`torchship.mpc.guess`)."""
    nlp = problem.nlp
    Xs, U_sc = heading_rollout(problem.step, s, nlp.tree.horizon, nlp.masks, nlp.a_min, nlp.a_max,
                               nlp.x_ref[:2], nlp.centres, nlp.radii, problem.theta_h_row[0], a)
    return Iterate(Xs.reshape(-1, 6), nlp.tree.to_nodes(U_sc), None)


def whole_turns(angle: float) -> float:
    """The multiple of 2 pi nearest ``angle`` (rad)."""
    return 2.0 * np.pi * round(float(angle) / (2.0 * np.pi))


def _shift(problem: SQPProblem, X: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shift a plan one stage ahead; the last stage is extrapolated with the model."""
    tree = problem.nlp.tree
    M, N = tree.num_scenarios, tree.horizon
    Xs = X.reshape(M, N + 1, 6)
    U_sc = U[tree.node_index]  # [M, N, 3]
    U_new = np.concatenate((U_sc[:, 1:], U_sc[:, -1:]), axis=1)
    health = problem.nlp.masks[:, -1]
    X_last = problem.step(Xs[:, -1], U_sc[:, -1] * health)
    X_new = np.concatenate((Xs[:, 1:], X_last[:, None]), axis=1)
    return X_new.reshape(-1, 6), tree.to_nodes(U_new)


def _shift_duals(tree: ScenarioTree, d: Multipliers) -> Multipliers:
    """Shift multipliers one stage like the primal plan (the last stage's repeated)."""
    M, N = tree.num_scenarios, tree.horizon

    def shift_rows(a: np.ndarray, length: int) -> np.ndarray:
        a = a.reshape(M, length, *a.shape[1:])
        return np.concatenate((a[:, 1:], a[:, -1:]), axis=1).reshape(M * length, *a.shape[2:])

    def shift_nodes(z: np.ndarray) -> np.ndarray:
        per = z[tree.node_index]
        return tree.to_nodes(np.concatenate((per[:, 1:], per[:, -1:]), axis=1))

    return dataclasses.replace(
        d,
        lam_dyn=shift_rows(d.lam_dyn, N),
        mu_obs=shift_rows(d.mu_obs, N + 1),
        zeta=shift_rows(d.zeta, N + 1),
        z_lo=shift_nodes(d.z_lo),
        z_hi=shift_nodes(d.z_hi),
    )
