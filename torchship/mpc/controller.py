r"""ScenarioTreeMPC: V_theta(s), Q_theta(s, a) and pi_theta(s) with autograd to theta (eq. MPC).

.. math::

    Q_\theta(s, a) = \min_{x, u, \sigma}\ \sum_{k=1}^M \Big(\gamma^N V^f_k(x_{k,N})
        + \omega_f^\top\sigma_{k,N} + \sum_{i=0}^{N-1} \gamma^i l_k(x_{k,i}, u_{k,i})
        + \omega^\top\sigma_{k,i}\Big)

subject to eq. con-e (branch models), con-si1i/con-si2i (h + theta^h <= sigma), con-ii (input
bounds), non-ant, state-cons (x_{k,0} = s) and action-cons (u_{k,0} = a); V_theta(s) drops
action-cons and pi_theta(s) = u*_{k,0}.  Optionally the branch models carry an additive
disturbance estimate, f_k(x, u) + d (offset-free MPC, :mod:`torchship.mpc.observer`); d = 0 is
the paper's problem.

The heading psi is an angle: the plant's psi accumulates whole turns, while a heading weight in
l_k or V^f_k penalises psi - psi_ref.  Each solve therefore works on the state with psi taken
to the 2 pi-equivalent nearest psi_ref (the dynamics and obstacles are 2 pi-periodic in psi, so
this is the same problem with a periodic heading cost) and returns its predictions turned back
to the caller's psi.  Without it a learned heading weight made the ship unwind its turns
(measured: loops after psi had grown to 12 rad in a training mission).

Gradients:

* ``Solution.value`` is the Lagrangian of eq. MPC evaluated in torch at the SQP's converged
  primal-dual point, with the point detached: its value is the optimal cost (complementarity)
  and its gradient is :math:`\nabla_\theta Q = \nabla_\theta \mathcal{L}_\theta(s, a, y^\star)`
  (the paper's sensitivity, envelope theorem) -- no backward solve, and it works for any
  parametrisation, a neural terminal cost included.
* ``Solution.states`` / ``inputs`` / ``action`` carry autograd through
  :mod:`torchship.mpc.sensitivity`: implicit differentiation of the NLP's KKT conditions at
  the converged point (one sparse LU of the KKT matrix, only when backward is called).
* In the state and the action (a ``state`` or ``action`` with ``requires_grad``): the value's
  gradient is the multipliers of eq. state-cons and action-cons,
  :math:`\nabla_s V = -\sum_k \lambda_{x_{k,0}}` and :math:`\nabla_a Q = -\lambda_a`, and
  d pi / ds, d x* / ds, d x* / da come from the same KKT factorisation as d pi / d theta.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
import warnings
from typing import Any, Literal, Mapping, Sequence, Union

import numpy as np
import torch
from torch import Tensor, nn

from torchship.mpc import policy
from torchship.mpc.backends.riccati import RiccatiSettings
from torchship.mpc.nlp import ScenarioTreeNLP
from torchship.mpc.parameters import MPCParameters
from torchship.mpc.policy import FALLBACKS, Attempt
from torchship.mpc.sensitivity import attach_sensitivity
from torchship.mpc.solution import Solution, SolveStats, _stack, duals_of
from torchship.mpc.sqp import Iterate, SQPProblem, SQPResult, SQPSettings
from torchship.mpc.subproblem import SOLVERS, QPSubproblem
from torchship.mpc.tree import ScenarioTree
from torchship.mpc.warmstart import WarmStart, cold_start, whole_turns
from torchship.vessel import CyberShip2

#: the QP backends ScenarioTreeMPC accepts: the cvxpy-compiled ones and the Riccati interior point

__all__ = ["ScenarioTreeMPC", "MPCSolveError", "MPCSolveWarning"]

DTYPE = torch.float64


class MPCSolveError(RuntimeError):
    """Raised (with ``raise_on_failure=True``) when SQP does not converge."""


class MPCSolveWarning(RuntimeWarning):
    """Warned when SQP does not converge; the Solution's status says why."""


#: what ``warm_start`` takes: this instance's last plan, none (the cold start) or a Solution's
WarmStartArg = Union[Literal["auto"], None, Solution]


_COMPILED: dict[tuple, QPSubproblem] = {}  # the process's compiled subproblems, by structure


def _compile_subproblem(tree: ScenarioTree, num_obstacles: int, a_min: np.ndarray, a_max: np.ndarray, fix: bool,
                        dead: np.ndarray, solver: str, tol: float) -> QPSubproblem:
    return QPSubproblem(tree, num_obstacles, a_min, a_max, fix_first_input=fix, dead_inputs=dead, solver=solver,
                        tol=tol)


class ScenarioTreeMPC(nn.Module):
    """The differentiable scenario-tree robust MPC (paper eq. MPC), solved by SQP.

    Args:
        vessel: the prediction model (:class:`~torchship.vessel.CyberShip2`).
        tree: the scenario tree (branch models, robust horizon, horizon).
        obstacles: elliptic obstacles (:class:`torchship.environment.Ellipse`; the NLP takes their
            centres and inflated radii, eq. obs).
        x_ref: reference state X_ref [6].
        dt: sampling time of the prediction model (s).
        theta: the parameters; defaults to :class:`~torchship.mpc.parameters.MPCParameters`.
        solver: QP solver: ``"riccati"`` (the structured interior point of
            :mod:`torchship.mpc.backends.riccati`, robust horizons N_r <= 1), ``"piqp"`` or
            ``"clarabel"`` (sparse, through the cvxpy-compiled data); None (default) takes
            ``"riccati"`` where the tree allows it, else ``"piqp"``.  Its QPs take a third of
            PIQP's time, and at hard states the SQP converges with it where PIQP's far KKT
            points of the nonconvex QPs make it crawl: ``scripts/hard_states.py --quick``,
            the SQP alone converges at 55 of 56 solves (median 48 ms), with ``--solver piqp``
            at 28 (427 ms).
        qp_tol: QP solver tolerance.
        sqp: SQP options (:class:`~torchship.mpc.sqp.SQPSettings`).
        raise_on_failure: raise :class:`MPCSolveError` instead of warning.
        num_threads: torch intra-op threads during a solve (restored after); ``None`` leaves
            torch's setting alone.  The SQP works on tiny tensors (its hot loop on numpy), so
            one thread costs little, and it keeps a solve from oversubscribing a loaded
            2-core machine (see the README's design notes for what was measured).
        restart_progress: metres (> 0), or None (the default: off).  When a warm-started V
            solve converges to a plan whose nominal scenario gets less than this much closer
            to X_ref's position over the horizon (while farther than twice this from it), the
            NLP is also solved from the cold start (by the SQP, without the fallback) and the
            lower optimum is kept: a stalled plan of this unstable ship (stopped, pointing
            away, the current unknown) is a local minimum the warm start cannot leave, while
            the cold start's heading controller turns to the target.  Both are KKT points, so V's gradients hold either way; the
            lower value is the better approximation of V's global minimum.
        fallback: ``"ipopt"`` (default) or None.  A warm-started SQP that does not converge
            is first run once more from the cold start (measured on four evaluation missions
            of the experiment: the cold SQP converged at 12 of 14 such states, at a fraction
            of IPOPT's time).  When the SQP still does not converge, the same NLP
            is solved by IPOPT through CasADi (:mod:`torchship.mpc.ipopt`), warm-started from
            the SQP's last iterate and, if that fails, cold; its primal-dual point is then
            checked (and polished) by the SQP's own KKT test, so the value gradient and the
            sensitivities are those of a verified KKT point.  ``Solution.solver`` says which
            solver found it.  Needs the paper's terminal cost
            (:class:`~torchship.mpc.parameters.QuadraticTerminalCost`); with another one the
            fallback is skipped.
        riccati: the Riccati interior point's options
            (:class:`~torchship.mpc.backends.riccati.RiccatiSettings`: convexify, push,
            push_scale, max_iter, the jam rule and its PIQP rescue of a failed QP); None: its
            defaults.  Only with ``solver="riccati"``.
    """

    def __init__(
        self,
        vessel: CyberShip2,
        tree: ScenarioTree,
        obstacles: Sequence[Any],
        x_ref: Sequence[float] | Tensor,
        dt: float = 0.5,
        theta: MPCParameters | None = None,
        solver: str | None = None,
        qp_tol: float = 1e-9,
        sqp: SQPSettings | None = None,
        raise_on_failure: bool = False,
        num_threads: int | None = 1,
        restart_progress: float | None = None,
        fallback: str | None = "ipopt",
        riccati: RiccatiSettings | None = None,
    ) -> None:
        super().__init__()
        if fallback not in FALLBACKS:
            raise ValueError(f"fallback must be one of {FALLBACKS}, got {fallback!r}")
        self.fallback = fallback
        number = isinstance(restart_progress, (int, float)) and not isinstance(restart_progress, bool)
        if restart_progress is not None and not (number and math.isfinite(restart_progress) and restart_progress > 0):
            raise ValueError(f"restart_progress must be None or a number > 0 (metres), got {restart_progress!r}")
        self.restart_progress = None if restart_progress is None else float(restart_progress)
        if num_threads is not None and (isinstance(num_threads, bool) or not isinstance(num_threads, int) or num_threads < 1):
            raise ValueError(f"num_threads must be None or an integer >= 1, got {num_threads!r}")
        self.num_threads = num_threads
        if solver is None:  # the structured interior point where it applies (robust horizon <= 1)
            solver = "riccati" if tree.robust_horizon <= 1 else "piqp"
        if solver not in SOLVERS:
            raise ValueError(f"solver must be None or one of {SOLVERS}, got {solver!r}")
        if not (isinstance(dt, (int, float)) and dt > 0):
            raise ValueError(f"dt must be > 0 seconds, got {dt!r}")
        self.vessel, self.tree, self.dt = vessel, tree, float(dt)
        self.obstacles = list(obstacles)
        x_ref_t = torch.as_tensor(x_ref, dtype=DTYPE)
        if x_ref_t.shape != (6,):
            raise ValueError(f"x_ref must have shape [6], got {tuple(x_ref_t.shape)}")
        self.register_buffer("x_ref", x_ref_t.clone())
        if theta is None:
            theta = MPCParameters(tree.num_scenarios, len(self.obstacles), x_ref_t)
        if theta.theta_h.shape != (tree.num_scenarios, len(self.obstacles)):
            raise ValueError(
                f"theta.theta_h must have shape [M={tree.num_scenarios}, N_o={len(self.obstacles)}], "
                f"got {tuple(theta.theta_h.shape)}"
            )
        self.theta = theta
        if riccati is not None and solver != "riccati":
            raise ValueError(f"riccati settings apply to solver='riccati' only, the solver is {solver!r}")
        self.solver, self.qp_tol, self.riccati = solver, float(qp_tol), riccati
        self.settings = sqp if sqp is not None else SQPSettings()
        self.raise_on_failure = raise_on_failure
        #: the NLP's model and data, the one definition every solver of it is built from
        self.nlp = ScenarioTreeNLP.build(vessel, self.dt, tree, x_ref_t.numpy(), self.obstacles)
        self._node_index = torch.as_tensor(tree.node_index)  # [M, N] input node of (k, i)
        self._subproblems: dict[bool, QPSubproblem] = {}
        self._warm: WarmStart | None = None  # the last converged plan (warm_start="auto")

    # ------------------------------------------------------------------ constructors
    @classmethod
    def paper(cls, mission: Any, **kwargs: Any) -> ScenarioTreeMPC:
        """The paper's problem with the library's default theta and solver settings.

        N = 20, dt = 0.5, N_r = 1, M = 3 (nominal, f2 dead, f3 dead), the mission's obstacles,
        X_ref = [target, 0, 0, 0, 0]; theta is :class:`MPCParameters`'s defaults (theta^h 0.2,
        omega 1000, a quadratic terminal cost) unless ``theta`` or ``theta_kwargs`` say
        otherwise, the SQP :class:`SQPSettings`'s (kkt_tol 1e-6).  The MPC the experiment
        (``torchship-train``) learns with is this problem with its configuration's theta and
        settings: ``trainers.config.experiment_mpc(mission)``.
        """
        theta_kwargs = kwargs.pop("theta_kwargs", {})
        vessel = kwargs.pop("vessel", None) or CyberShip2(abs_smoothing=0.01)
        tree = ScenarioTree(3, robust_horizon=1, horizon=kwargs.pop("horizon", 20))
        target = torch.as_tensor(mission.target, dtype=DTYPE)
        x_ref = torch.cat((target, torch.zeros(4, dtype=DTYPE)))
        theta = kwargs.pop("theta", None) or MPCParameters(
            tree.num_scenarios, len(mission.obstacles), x_ref, **theta_kwargs
        )
        return cls(vessel, tree, mission.obstacles, x_ref, dt=kwargs.pop("dt", mission.dt), theta=theta, **kwargs)

    # ------------------------------------------------------------------ public API
    def value(self, state: Tensor, warm_start: WarmStartArg = "auto", disturbance: Tensor | None = None) -> Solution:
        """V_theta(s): the MPC without eq. action-cons; ``state`` [6] or [B, 6].

        ``disturbance`` d [6] (or [B, 6]): an additive term of the prediction model,
        x_{k,i+1} = f_k(x_{k,i}, u_{k,i}) + d, e.g. an observer's estimate of the plant's
        one-step prediction error (offset-free MPC); None is the paper's model (d = 0).
        Under ``torch.no_grad()`` the Solution carries no autograd (no KKT sensitivity is
        attached): the cheaper solve for acting only.
        """
        return self._batched(state, None, warm_start, disturbance)

    def q_value(
        self, state: Tensor, action: Tensor, warm_start: WarmStartArg = "auto", disturbance: Tensor | None = None
    ) -> Solution:
        """Q_theta(s, a): the MPC with u_{k,0} = a for all k (eq. action-cons)."""
        return self._batched(state, action, warm_start, disturbance)

    def policy(self, state: Tensor, disturbance: Tensor | None = None) -> Tensor:
        """pi_theta(s) = u*_{k,0} (detached; use ``value(s).action`` for its gradient)."""
        return self.value(state, disturbance=disturbance).action.detach()

    def clone(self, theta_state: Mapping[str, Tensor] | None = None) -> ScenarioTreeMPC:
        """A new MPC of the same model, tree, obstacles and solver settings with a *copy* of theta
        (loaded from ``theta_state`` if given); its own warm start and QP solver objects."""
        theta = copy.deepcopy(self.theta)
        if theta_state is not None:
            theta.load_state_dict(theta_state)
        return ScenarioTreeMPC(self.vessel, self.tree, self.obstacles, self.x_ref, dt=self.dt, theta=theta,
                               solver=self.solver, qp_tol=self.qp_tol, sqp=self.settings,
                               raise_on_failure=self.raise_on_failure, num_threads=self.num_threads,
                               restart_progress=self.restart_progress, fallback=self.fallback, riccati=self.riccati)

    def reset(self) -> None:
        """Forget every earlier solve: no warm start, fresh QP solver objects.

        PIQP's ``update`` after a history of solves differs from a fresh ``setup`` in the last
        bits; after ``reset()`` the next solves depend on (state, theta) alone, which is what
        makes a resumed training run bit-identical to an uninterrupted one.
        """
        self._warm = None
        for sub in self._subproblems.values():
            sub.reset()

    # ------------------------------------------------------------------ geometry
    def obstacle_h(self, p: Tensor) -> Tensor:
        """h_j(p) [..., N_o] at positions p [..., 2] (eq. obs; :meth:`ScenarioTreeNLP.obstacle_h`)."""
        p = torch.as_tensor(p, dtype=DTYPE)
        return self.nlp.obstacle_h(p.reshape(-1, 2)).reshape(*p.shape[:-1], len(self.obstacles))

    # ------------------------------------------------------------------ internals
    def _check_state(self, state: Tensor) -> Tensor:
        s = torch.as_tensor(state, dtype=DTYPE)
        if s.ndim not in (1, 2) or s.shape[-1] != 6:
            raise ValueError(f"state must have shape [6] or [B, 6], got {tuple(s.shape)}")
        if not bool(torch.isfinite(s).all()):
            raise ValueError("state contains NaN or inf")
        return s  # autograd kept: dV/ds, dQ/ds and d pi/ds (module docstring)

    @staticmethod
    def _check_disturbance(disturbance: Tensor | None, batch: tuple[int, ...]) -> np.ndarray | None:
        if disturbance is None:
            return None
        d = torch.as_tensor(disturbance, dtype=DTYPE).detach()
        if d.shape not in ((6,), (*batch, 6)):
            shapes = "[6]" if not batch else f"[6] or {[*batch, 6]}"  # one shape for one state
            raise ValueError(f"disturbance must have shape {shapes}, got {list(d.shape)}")
        if not bool(torch.isfinite(d).all()):
            raise ValueError("disturbance contains NaN or inf")
        return d.expand(*batch, 6).numpy().copy()

    def _check_action(self, action: Tensor, batch: tuple[int, ...]) -> Tensor:
        a = torch.as_tensor(action, dtype=DTYPE)
        if a.shape != (*batch, 3):
            raise ValueError(f"action must have shape {(*batch, 3)}, got {tuple(a.shape)}")
        if not bool(torch.isfinite(a).all()):
            raise ValueError("action contains NaN or inf")
        lo, hi = self.vessel.a_min, self.vessel.a_max
        if bool((a < lo - 1e-9).any()) or bool((a > hi + 1e-9).any()):
            raise ValueError(f"action must lie in [a_min, a_max] = [{lo.tolist()}, {hi.tolist()}], got {a.tolist()}")
        return a + (torch.minimum(torch.maximum(a, lo), hi) - a).detach()  # clipped by <= 1e-9, gradient 1

    def _subproblem(self, fix: bool) -> QPSubproblem:
        """This controller's QP subproblem (V: ``fix`` False, Q: True), a copy of the process's
        compiled one of the same structure: every MPC copy of a run (evaluation missions,
        the terminal controller) would otherwise compile the same cvxpy problem again."""
        if fix not in self._subproblems:
            lo, hi, dead = self.vessel.a_min.numpy(), self.vessel.a_max.numpy(), self.nlp.dead_inputs()
            key = (self.solver, self.tree.node_index.tobytes(), self.tree.node_index.shape, len(self.obstacles),
                   lo.tobytes(), hi.tobytes(), dead.tobytes(), bool(fix), self.qp_tol)
            if key not in _COMPILED:
                _COMPILED[key] = _compile_subproblem(self.tree, len(self.obstacles), lo, hi, fix, dead,
                                                     self.solver, self.qp_tol)
            # the backend's options are this MPC's; the compiled structure does not depend on them
            options = {"settings": self.riccati} if self.solver == "riccati" else None
            self._subproblems[fix] = _COMPILED[key].copy(options)
        return self._subproblems[fix]

    def _batched(self, state: Tensor, action: Tensor | None, warm_start: WarmStartArg, disturbance: Tensor | None) -> Solution:
        s = self._check_state(state)
        if s.ndim == 2 and s.shape[0] == 0:  # a Solution of no solves has no shape to stack
            raise ValueError("state is an empty batch [0, 6]: give at least one state")
        d = self._check_disturbance(disturbance, s.shape[:-1])
        self.theta.check()
        if s.ndim == 1:
            a = None if action is None else self._check_action(action, ())
            return self._solve(s, a, warm_start, d)
        acts = None if action is None else self._check_action(action, (s.shape[0],))
        # The states of a batch are not a closed loop: "auto" must not chain them (nor leave
        # the last one as this instance's warm start), so each starts cold unless told otherwise;
        # a batched Solution warm-starts each element from its own entry.
        last = self._warm
        if isinstance(warm_start, Solution) and warm_start.states.ndim == 4:
            if len(warm_start) != s.shape[0]:
                raise ValueError(f"warm_start has a batch of {len(warm_start)}, the states {s.shape[0]}")
            per = [warm_start[b] for b in range(s.shape[0])]
        else:
            per = [None if warm_start == "auto" else warm_start] * s.shape[0]
        sols = [
            self._solve(s[b], None if acts is None else acts[b], per[b], None if d is None else d[b])
            for b in range(s.shape[0])
        ]
        self._warm = last
        return _stack(sols)

    def _solve(self, s: Tensor, a: Tensor | None, warm_start: WarmStartArg, d: np.ndarray | None = None) -> Solution:
        if self.num_threads is None or self.num_threads == torch.get_num_threads():
            return self._solve_unthreaded(s, a, warm_start, d)
        previous = torch.get_num_threads()
        torch.set_num_threads(self.num_threads)
        try:
            return self._solve_unthreaded(s, a, warm_start, d)
        finally:
            torch.set_num_threads(previous)

    def _solve_unthreaded(self, s: Tensor, a: Tensor | None, warm_start: WarmStartArg, d: np.ndarray | None) -> Solution:
        t_start = time.perf_counter()
        sub = self._subproblem(a is not None)
        theta = {k: v.detach() for k, v in self.theta.nlp_parameters().items()}
        problem = SQPProblem(self.nlp, sub, theta, self.theta.terminal_cost, d)
        turns = whole_turns(float(s[2].detach()) - float(self.x_ref[2]))
        if turns:  # solve in the frame where psi is nearest psi_ref (module docstring)
            s = s.clone()
            s[2] -= turns
        s_np, a_np = s.detach().numpy(), None if a is None else a.detach().numpy()
        init = self._initial_guess(problem, s_np, a_np, warm_start)
        attempt = Attempt(problem, s_np, a_np, init.duals is not None, self.settings, self.theta)
        res = policy.solve(attempt, init, policy.default_steps(self.fallback, self.restart_progress))
        # a failed solve is no warm start: the next one starts cold
        ok = res.status == "converged"
        self._warm = WarmStart.of_result(s_np, res) if ok else None
        stats = dataclasses.replace(res.stats, total_time=time.perf_counter() - t_start)
        sol = self._make_solution(problem, s, a, res, stats)
        if turns:
            sol.states = sol.states + torch.tensor([0.0, 0.0, turns, 0.0, 0.0, 0.0], dtype=DTYPE)
        if res.status != "converged":
            msg = f"MPC did not converge: status {res.status}, KKT residual {res.kkt_residual:.3g} after {res.iterations} SQP iterations"
            if self.raise_on_failure:
                raise MPCSolveError(msg)
            warnings.warn(msg, MPCSolveWarning, stacklevel=3)
        return sol

    def _initial_guess(self, problem: SQPProblem, s: np.ndarray, a: np.ndarray | None,
                       warm_start: WarmStartArg) -> Iterate:
        """The SQP's first iterate: ``warm_start``'s plan shifted (:mod:`torchship.mpc.warmstart`),
        this instance's last plan (``"auto"``) or, without one, the cold start."""
        if isinstance(warm_start, Solution):
            plan = WarmStart.of_solution(warm_start, self.tree)
        elif warm_start == "auto":
            plan = self._warm
        elif warm_start is not None:
            raise ValueError(f"warm_start must be 'auto', None or a Solution, got {warm_start!r}")
        else:
            plan = None
        return cold_start(problem, s, a) if plan is None else plan.guess(problem, s, a)

    def _make_solution(self, problem: SQPProblem, s: Tensor, a: Tensor | None, res: SQPResult,
                       stats: SolveStats) -> Solution:
        M, N, No = self.tree.num_scenarios, self.tree.horizon, len(self.obstacles)
        d = res.duals
        duals = duals_of(d, M, N, No)
        X, U, S = (torch.from_numpy(t) for t in (res.X, res.U, res.S))
        converged = res.status == "converged"
        # + lam^T c of the defects c the tolerance leaves: no theta in it, and the value is then
        # the Lagrangian's at the returned point, first-order closer to the optimal value
        defects = problem.dynamics_term(res.X, res.U, d.lam_dyn)
        if not np.isfinite(defects):  # a failed solve's wild iterate: its value is Phi's, detached
            defects = 0.0
        if torch.is_grad_enabled():
            value = self._lagrangian(X, U, S, duals["obstacles"].reshape(M * (N + 1), No)) + defects
            if converged and (s.requires_grad or (a is not None and a.requires_grad)):
                value = value + self._boundary_term(s, a, duals)  # zero; its gradient is dV/ds, dQ/da
            if not converged:
                value = value.detach()
        else:  # no gradient wanted: the same value without torch's per-operation cost
            value = torch.tensor(problem.lagrangian(res.X, res.U, res.S, d.mu_obs) + defects, dtype=DTYPE)
        wants = (s.requires_grad or (a is not None and a.requires_grad)
                 or any(p.requires_grad for p in self.theta.parameters()))
        if converged and torch.is_grad_enabled() and wants:
            X, U = attach_sensitivity(problem, res, a is not None, self.theta, self.cost, s, a)
        states = X.reshape(M, N + 1, 6)
        inputs = U[self._node_index]
        return Solution(
            value=value,
            action=inputs[0, 0],
            states=states,
            inputs=inputs,
            slacks=S.reshape(M, N + 1, No),
            duals=duals,
            status=res.status,
            iterations=res.iterations,
            kkt_residual=res.kkt_residual,
            stats=stats,
            solver=res.solver,
        )

    @staticmethod
    def _boundary_term(s: Tensor, a: Tensor | None, duals: dict[str, Tensor]) -> Tensor:
        """lam_x0^T (x_0 - s) + lam_a^T (u_0 - a) of eq. state-cons and action-cons: zero at the
        solution (x_0 = s, u_0 = a hold exactly), its gradient dV/ds = -sum_k lam_{x,k,0} and
        dQ/da = -lam_a (envelope theorem)."""
        term = -(duals["initial_state"].sum(0) * (s - s.detach())).sum()
        if a is not None:
            term = term - (duals["action"] * (a - a.detach())).sum()
        return term

    def cost(self, X: Tensor, U: Tensor, S: Tensor) -> Tensor:
        """The objective Phi of eq. MPC (cost) at X [M*(N+1), 6], input nodes U, slacks S,
        differentiable in theta and in (X, U, S) (:meth:`ScenarioTreeNLP.objective`)."""
        return self.nlp.objective(X, U, S, self.theta.nlp_parameters(), self.theta.terminal_cost)

    def _lagrangian(self, X: Tensor, U: Tensor, S: Tensor, mu: Tensor) -> Tensor:
        """The Lagrangian of eq. MPC at a detached primal-dual point as a function of theta
        (:meth:`ScenarioTreeNLP.lagrangian`: its terms that depend on theta)."""
        return self.nlp.lagrangian(X, U, S, mu, self.theta.nlp_parameters(), self.theta.terminal_cost)

