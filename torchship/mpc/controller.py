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

The value and its gradients (in theta, s and a) are :mod:`torchship.mpc.solution`'s; a solve's
start is :mod:`torchship.mpc.warmstart`'s, what follows a failed or stalled SQP
:mod:`torchship.mpc.policy`'s.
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
from torchship.mpc.solution import Solution, assemble, stack
from torchship.mpc.sqp import Iterate, SQPProblem, SQPSettings
from torchship.mpc.subproblem import SOLVERS, QPSubproblem
from torchship.mpc.tree import ScenarioTree
from torchship.mpc.warmstart import WarmStart, cold_start, whole_turns
from torchship.vessel import CyberShip2

__all__ = ["ScenarioTreeMPC", "MPCSolveError", "MPCSolveWarning"]

DTYPE = torch.float64


class MPCSolveError(RuntimeError):
    """Raised (with ``raise_on_failure=True``) when SQP does not converge."""


class MPCSolveWarning(RuntimeWarning):
    """Warned when SQP does not converge; the Solution's status says why."""


#: what ``warm_start`` takes: this instance's last plan, none (the cold start) or a Solution's
WarmStartArg = Union[Literal["auto"], None, Solution]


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
        restart_progress: metres (> 0), or None (the default: off).  A converged warm V plan
            that gets the nominal scenario less than this much closer to X_ref (while farther
            than twice this from it) is solved again from the cold start and the lower optimum
            kept (:class:`~torchship.mpc.policy.StallRestart`): a stalled plan of this unstable
            ship is a local minimum the warm start cannot leave.  Both are KKT points, so V's
            gradients hold either way.
        fallback: ``"ipopt"`` (default) or None.  An SQP that does not converge (a warm one
            after its cold retry, :class:`~torchship.mpc.policy.ColdRetry`) hands the NLP to
            IPOPT through CasADi, whose point the SQP's own KKT test then verifies, so the
            gradients are those of a verified KKT point
            (:class:`~torchship.mpc.policy.IpoptFallback`); ``Solution.solver`` says which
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
        settings: ``trainers.build.experiment_mpc(mission)``.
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
        """This controller's QP subproblem (V: ``fix`` False, Q: True), with its own solver objects."""
        if fix not in self._subproblems:
            lo, hi = self.vessel.a_min.numpy(), self.vessel.a_max.numpy()
            options = {"settings": self.riccati} if self.solver == "riccati" else None
            self._subproblems[fix] = QPSubproblem.shared(self.tree, len(self.obstacles), lo, hi, fix,
                                                         self.nlp.dead_inputs(), self.solver, self.qp_tol, options)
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
        return stack(sols)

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
        sol = assemble(problem, res, s, a, self.theta, self.cost, stats)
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

    def cost(self, X: Tensor, U: Tensor, S: Tensor) -> Tensor:
        """The objective Phi of eq. MPC (cost) at X [M*(N+1), 6], input nodes U, slacks S,
        differentiable in theta and in (X, U, S) (:meth:`ScenarioTreeNLP.objective`)."""
        return self.nlp.objective(X, U, S, self.theta.nlp_parameters(), self.theta.terminal_cost)
