r"""What one MPC solve returns: :class:`Solution`, its :class:`SolveStats`, and its assembly
from the solver's result with the gradients of eq. MPC (:func:`assemble`).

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

The solvers keep the multipliers in their row layout
(:class:`~torchship.mpc.subproblem.Multipliers`, the sign convention of
:mod:`torchship.mpc.subproblem`), a Solution in the scenarios' shapes; :data:`DUAL_NAMES` is
the one naming of both, and :func:`duals_of` / :func:`multipliers_of` convert between them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, Iterable, Union

import numpy as np
import torch
from torch import Tensor

from torchship.mpc.sensitivity import attach_sensitivity
from torchship.mpc.subproblem import Multipliers

if TYPE_CHECKING:  # pragma: no cover
    from torchship.mpc.parameters import MPCParameters
    from torchship.mpc.sqp import SQPProblem, SQPResult

__all__ = ["DUAL_NAMES", "Solution", "SolveStats", "assemble", "duals_of", "multipliers_of"]

DTYPE = torch.float64

#: the solvers' multiplier (a :class:`Multipliers` field) -> its key in ``Solution.duals``:
#: eq. con-e, state-cons, con-si1i/con-si2i, sigma >= 0, the input bounds, action-cons (Q only)
DUAL_NAMES = {
    "lam_dyn": "dynamics",
    "lam_x0": "initial_state",
    "mu_obs": "obstacles",
    "zeta": "slack_bounds",
    "z_lo": "input_lower",
    "z_hi": "input_upper",
    "lam_a": "action",
}


def _row_shapes(M: int, N: int, No: int) -> dict[str, tuple[tuple[int, ...], tuple[int, ...]]]:
    """The multipliers kept on rows: (row layout shape, Solution shape); the others are alike."""
    return {"lam_dyn": ((M * N, 6), (M, N, 6)), "mu_obs": ((M * (N + 1), No), (M, N + 1, No)),
            "zeta": ((M * (N + 1), No), (M, N + 1, No))}


def duals_of(m: Multipliers, M: int, N: int, No: int) -> dict[str, Tensor]:
    """``Solution.duals`` from the solvers' multipliers (tensors sharing their memory)."""
    shapes = _row_shapes(M, N, No)
    duals = {}
    for name, key in DUAL_NAMES.items():
        value = getattr(m, name)
        if value is None:  # a V solve has no action multiplier
            continue
        t = torch.as_tensor(value)
        duals[key] = t.reshape(shapes[name][1]) if name in shapes else t
    return duals


def multipliers_of(duals: dict[str, Tensor], M: int, N: int, No: int) -> Multipliers:
    """The solvers' multipliers from ``Solution.duals`` (detached numpy, the row layout)."""
    shapes = _row_shapes(M, N, No)
    parts: dict[str, np.ndarray | None] = {}
    for name, key in DUAL_NAMES.items():
        value = duals.get(key)
        value = None if value is None else value.detach().numpy()
        parts[name] = value.reshape(shapes[name][0]) if value is not None and name in shapes else value
    return Multipliers(**parts)


@dataclass
class SolveStats:
    """What a solve took and what its policy (:mod:`torchship.mpc.policy`) did.

    Seconds (``*_time``), counts and flags.  The SQP's parts count every SQP run of the solve
    (the warm one, a cold retry or restart, the IPOPT point's polishing); a batch's stats are
    its solves' summed, a flag set when any solve's is.
    """

    #: the whole solve, checks and the Solution's assembly included
    total_time: float = 0.0
    #: the SQP's linearisations of the NLP
    linearise_time: float = 0.0
    #: the SQP's QPs
    qp_time: float = 0.0
    #: the SQP's merit evaluations and trial points (globalisation)
    globalise_time: float = 0.0
    #: the IPOPT fallback, its polishing SQP included
    fallback_time: float = 0.0
    #: QPs the SQP solved
    qp_solves: int = 0
    #: of those, QPs with the curvature convexified (after a rejected exact step)
    convex_qps: int = 0
    #: SQP iterations of the warm run a cold retry followed
    warm_iterations: int = 0
    #: SQP iterations of the stall restart's solve that was not kept
    restart_iterations: int = 0
    #: IPOPT iterations of the fallback, over its attempts
    fallback_iterations: int = 0
    #: SQP iterations before the fallback took over
    sqp_iterations: int = 0
    #: a failed warm SQP was run again from the cold start ...
    cold_retry: bool = False
    #: ... and that run was kept
    cold_retry_taken: bool = False
    #: a stalled warm V plan was solved again from the cold start ...
    restart: bool = False
    #: ... and that lower optimum was kept
    restart_taken: bool = False
    #: the IPOPT fallback ran
    fallback: bool = False

    @staticmethod
    def summed(stats: Iterable[SolveStats]) -> SolveStats:
        """The stats of several runs together: times and counts added, flags or-ed."""
        out = SolveStats()
        for s in stats:
            for f in dataclasses.fields(SolveStats):
                a, b = getattr(out, f.name), getattr(s, f.name)
                setattr(out, f.name, (a or b) if isinstance(a, bool) else a + b)
        return out


@dataclass
class Solution:
    """One MPC solution (or a batch of them, with a leading B dimension on every tensor).

    ``value`` has autograd to every parameter of the MPC when ``status == "converged"``; a
    failed solve returns a detached value, so that no gradient flows from it silently.  It
    is the Lagrangian of eq. MPC at the returned primal-dual point (Phi plus the multipliers
    times the constraints' residuals the tolerance leaves): equal to Phi at an exact KKT
    point, and first-order closer to the optimal value than Phi at an inexact one.

    Accuracy: the value gradient is first-order accurate in the KKT residual and fine at the
    default ``kkt_tol = 1e-6``; the sensitivities of ``states``/``inputs``/``action`` are
    evaluated at the returned point and can be off by percent at 1e-6 (measured at one closed
    -loop state: 7 % at 1e-6, 1e-7 relative at 1e-10).  For policy gradients, tighten
    ``SQPSettings(kkt_tol=1e-10)`` and ``qp_tol=1e-12``.
    """

    value: Tensor
    action: Tensor
    states: Tensor
    inputs: Tensor
    slacks: Tensor
    #: the multipliers of eq. MPC by name (:data:`DUAL_NAMES`)
    duals: dict[str, Tensor]
    status: Union[str, list[str]]
    iterations: Union[int, list[int]]
    kkt_residual: Union[float, list[float]]
    stats: SolveStats = field(default_factory=SolveStats)
    #: who found the returned point: ``"sqp"``, or ``"ipopt"`` (the fallback, its point
    #: polished by the SQP's KKT check); a batch gives one entry per state
    solver: Union[str, list[str]] = "sqp"

    def __len__(self) -> int:
        if self.states.ndim != 4:
            raise TypeError("a single Solution has no length; batched ones (from [B, 6] states) do")
        return self.states.shape[0]

    def __getitem__(self, b: int) -> Solution:
        """Element ``b`` of a batched Solution (autograd kept), e.g. a per-element warm start."""
        n = len(self)
        if not -n <= b < n:
            raise IndexError(f"batch index {b} out of range for a batch of {n}")
        pick = lambda v: v[b] if isinstance(v, list) else v  # noqa: E731
        return Solution(
            value=self.value[b], action=self.action[b], states=self.states[b], inputs=self.inputs[b],
            slacks=self.slacks[b], duals={k: v[b] for k, v in self.duals.items()}, status=pick(self.status),
            iterations=pick(self.iterations), kkt_residual=pick(self.kkt_residual),
            solver=pick(self.solver),  # no stats: the batch's are summed over its elements
        )

    @property
    def ok(self) -> bool:
        """True when every solve converged."""
        statuses = self.status if isinstance(self.status, list) else [self.status]
        return all(s == "converged" for s in statuses)


def stack(sols: list[Solution]) -> Solution:
    """One batched Solution of single ones."""
    return Solution(
        value=torch.stack([s.value for s in sols]),
        action=torch.stack([s.action for s in sols]),
        states=torch.stack([s.states for s in sols]),
        inputs=torch.stack([s.inputs for s in sols]),
        slacks=torch.stack([s.slacks for s in sols]),
        duals={k: torch.stack([s.duals[k] for s in sols]) for k in sols[0].duals},
        status=[s.status for s in sols],
        iterations=[s.iterations for s in sols],
        kkt_residual=[s.kkt_residual for s in sols],
        solver=[s.solver for s in sols],
        stats=SolveStats.summed(s.stats for s in sols),
    )


def assemble(problem: SQPProblem, res: SQPResult, s: Tensor, a: Tensor | None, theta: MPCParameters,
             objective: Callable[[Tensor, Tensor, Tensor], Tensor], stats: SolveStats) -> Solution:
    """The Solution of a solve's result: its value (and gradients, module docstring) at the
    point ``res`` of ``problem`` from s (and a); ``objective``: Phi(X, U, S) in torch, for the
    sensitivities' backward."""
    tree = problem.nlp.tree
    M, N, No = tree.num_scenarios, tree.horizon, problem.nlp.num_obstacles
    duals = duals_of(res.duals, M, N, No)
    X, U, S = (torch.from_numpy(t) for t in (res.X, res.U, res.S))
    mu = duals["obstacles"].reshape(M * (N + 1), No)  # the obstacles' multipliers on the rows
    value = _value(problem, res, X, U, S, mu, s, a, theta, duals)
    wants = (s.requires_grad or (a is not None and a.requires_grad)
             or any(p.requires_grad for p in theta.parameters()))
    if res.status == "converged" and torch.is_grad_enabled() and wants:
        X, U = attach_sensitivity(problem, res, a is not None, theta, objective, s, a)
    inputs = U[torch.as_tensor(tree.node_index)]
    return Solution(
        value=value, action=inputs[0, 0], states=X.reshape(M, N + 1, 6), inputs=inputs,
        slacks=S.reshape(M, N + 1, No), duals=duals, status=res.status, iterations=res.iterations,
        kkt_residual=res.kkt_residual, stats=stats, solver=res.solver,
    )


def _value(problem: SQPProblem, res: SQPResult, X: Tensor, U: Tensor, S: Tensor, mu: Tensor, s: Tensor,
           a: Tensor | None, theta: MPCParameters, duals: dict[str, Tensor]) -> Tensor:
    """The Lagrangian of eq. MPC at the detached point, with autograd to theta (and s, a) when
    the solve converged and a gradient is wanted."""
    d = res.duals
    # + lam^T c of the defects c the tolerance leaves: no theta in it, and the value is then
    # the Lagrangian's at the returned point, first-order closer to the optimal value
    defects = problem.dynamics_term(res.X, res.U, d.lam_dyn)
    if not np.isfinite(defects):  # a failed solve's wild iterate: its value is Phi's, detached
        defects = 0.0
    if not torch.is_grad_enabled():  # no gradient wanted: the same value without torch's per-operation cost
        return torch.tensor(problem.lagrangian(res.X, res.U, res.S, d.mu_obs) + defects, dtype=DTYPE)
    # the Lagrangian's terms that depend on theta (ScenarioTreeNLP.lagrangian), in torch
    value = problem.nlp.lagrangian(X, U, S, mu, theta.nlp_parameters(), theta.terminal_cost) + defects
    converged = res.status == "converged"
    if converged and (s.requires_grad or (a is not None and a.requires_grad)):
        value = value + _boundary_term(s, a, duals)  # zero; its gradient is dV/ds, dQ/da
    return value if converged else value.detach()


def _boundary_term(s: Tensor, a: Tensor | None, duals: dict[str, Tensor]) -> Tensor:
    """lam_x0^T (x_0 - s) + lam_a^T (u_0 - a) of eq. state-cons and action-cons: zero at the
    solution (x_0 = s, u_0 = a hold exactly), its gradient dV/ds = -sum_k lam_{x,k,0} and
    dQ/da = -lam_a (envelope theorem)."""
    term = -(duals["initial_state"].sum(0) * (s - s.detach())).sum()
    if a is not None:
        term = term - (duals["action"] * (a - a.detach())).sum()
    return term
