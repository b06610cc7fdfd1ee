r"""The scenario-tree NLP of paper eq. MPC, but for theta: one definition of its model and data.

.. math::

    \min_{x, u, \sigma}\ \Phi_\theta(x, u, \sigma) \quad\text{s.t.}\quad
    x_{k,i+1} = f(x_{k,i}, u_{n(k,i)} \odot m_{b(k,i)}) + d,\quad x_{k,0} = s,\quad
    h_j(p_{k,i}) + \theta^h_{k,j} \le \sigma_{k,i,j},\quad \sigma \ge 0,\quad
    a_{min} \le u \le a_{max}\ [,\ u_0 = a]

with f the RK4 step of the (smoothed) Cybership II model of length dt (eq. con-dyn), m_b the
thruster mask of branch b (nominal, a main thruster dead), n(k, i) the input node of scenario
k at stage i (eq. non-ant), h_j the elliptic obstacles (eq. obs) and Phi the cost of eq. MPC,

.. math::

    \Phi_\theta = \sum_{k}\Big[\sum_{i<N} \gamma^i \big(\|x_{k,i} - x_{ref}\|^2_{\Theta^{l,x}_k}
        + \|u_{n(k,i)}\|^2_{\Theta^{l,u}_k}\big) + \gamma^N V^f_k(x_{k,N})\Big]
        + \sum_{k, i<N} \omega^\top \sigma_{k,i} + \sum_k \omega_f^\top \sigma_{k,N},
    \qquad h_j(p) = 1 - \|(p - c_j) / R_j\|^2 .

Phi, h and the theta-dependent part of the Lagrangian are written here once
(:meth:`ScenarioTreeNLP.objective`, :meth:`~ScenarioTreeNLP.obstacle_h`,
:meth:`~ScenarioTreeNLP.lagrangian`), on the rows of the SQP's layout, in operations common to
numpy, torch and CasADi (:mod:`torchship.mpc._ops`): the controller evaluates them in torch
for the gradients in theta, IPOPT's NLP is built from them in CasADi SX, and the SQP's
compiled kernels (the same sums as loops) are tested equal to them in numpy.

:class:`ScenarioTreeNLP` holds what does not change from solve to solve -- the model, the
tree, the obstacles, the reference and the bounds -- as data.  Every solver of the NLP is built
from it: the SQP's numpy problem (:class:`torchship.mpc.sqp.SQPProblem`), the IPOPT fallback and
peer (:class:`torchship.mpc.ipopt.IpoptNLP`) and the cold start (:mod:`torchship.mpc.guess`);
theta, the terminal cost and the disturbance d are passed per solve.

Row layout: the states X [M*(N+1), 6] scenario-major (row k(N+1) + i is x_{k,i}), the input
nodes U [num_nodes, 3], the slacks S [M*(N+1), N_o] on the state rows, and M*N dynamics rows
(row kN + i: the step from x_{k,i} with input node n(k, i)).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, NamedTuple, Sequence

import numpy as np
from numba import njit

from torchship.mpc._ops import ops_of
from torchship.mpc.tree import RowLayout, ScenarioTree
from torchship.vessel import CyberShip2

__all__ = ["RowWeights", "ScenarioTreeNLP"]

Array = np.ndarray


class RowWeights(NamedTuple):
    """theta's weights spread onto the rows (numpy, torch or CasADi, as theta)."""

    #: [M*(N+1), 6] gamma^i Theta^{l,x}_k on the state rows of stages i < N, 0 on the terminal rows
    state: Any
    #: [M*N, 3] gamma^i Theta^{l,u}_k on the dynamics rows
    input: Any
    #: [M*(N+1), N_o] omega on the state rows of stages i < N, omega_f on the terminal rows
    slack: Any
    #: [M*(N+1), N_o] the tightening theta^h_k on the state rows
    tightening: Any
    #: gamma^N, the terminal cost's discount
    terminal_discount: Any


@dataclass(frozen=True, eq=False)
class ScenarioTreeNLP:
    """The NLP's model and data (see the module docstring).

    Args:
        vessel: the prediction model (its ``step_np`` / ``step_derivatives_np``).
        dt: the prediction step (s).
        tree: the scenario tree.
        health: [m_d, 3] thruster masks of the branches (1: working, 0: dead).
        x_ref: [6] the reference state X_ref of the stage cost.
        centres, radii: [N_o, 2] the obstacles' centres and inflated semi-axes (r + r_o).
    """

    vessel: CyberShip2
    dt: float
    tree: ScenarioTree
    health: Array
    x_ref: Array
    centres: Array
    radii: Array
    #: the tree's row layout (the QP subproblem's too)
    rows: RowLayout = field(init=False, repr=False)

    def __post_init__(self) -> None:
        # 1 / R^2, taken once: h and its gradient are evaluated at every SQP iterate
        object.__setattr__(self, "inv_a2", 1.0 / (self.radii * self.radii))
        object.__setattr__(self, "rows", self.tree.row_layout())

    @classmethod
    def build(cls, vessel: CyberShip2, dt: float, tree: ScenarioTree, x_ref: Array,
              obstacles: Sequence[Any]) -> ScenarioTreeNLP:
        """From the MPC's arguments: ``obstacles`` are Ellipses (``center``, ``inflated_radii``)."""
        health = np.stack([vessel.health(b.failed).numpy() for b in tree.branches])
        centres = np.array([ob.center.numpy() for ob in obstacles], dtype=float).reshape(-1, 2)
        radii = np.array([ob.inflated_radii.numpy() for ob in obstacles], dtype=float).reshape(-1, 2)
        return cls(vessel, float(dt), tree, health, np.asarray(x_ref, dtype=float).copy(), centres, radii)

    # ------------------------------------------------------------------ sizes and layout
    @property
    def num_obstacles(self) -> int:
        return int(self.centres.shape[0])

    @property
    def a_min(self) -> Array:
        return self.vessel.a_min.numpy()

    @property
    def a_max(self) -> Array:
        return self.vessel.a_max.numpy()

    @property
    def masks(self) -> Array:
        """[M, N, 3] the thruster mask of every (scenario, stage)."""
        return self.health[self.tree.branch_index]

    def dead_inputs(self) -> Array:
        """[num_nodes, 3]: True where every scenario through the node has that thruster dead."""
        dead = np.ones((self.tree.num_nodes, 3), dtype=bool)
        alive = self.masks > 0
        for k in range(self.tree.num_scenarios):
            for i in range(self.tree.horizon):
                dead[self.tree.node_index[k, i]] &= ~alive[k, i]
        return dead

    # ------------------------------------------------------------------ model
    def step(self, x: Array, thrust: Array) -> Array:
        """f(x, a) on rows x [n, 6] with effective (masked) thrusts [n, 3] (eq. con-dyn, RK4)."""
        return self.vessel.step_np(x, thrust, self.dt)

    def step_derivatives(self, x: Array, thrust: Array, weights: Array | None = None):
        """(f, df/dx, df/da, sum_r w_r d2f_r/dz2 or None) on rows, see CyberShip2.step_derivatives_np."""
        return self.vessel.step_derivatives_np(x, thrust, self.dt, weights)

    def obstacles(self, P: Array) -> tuple[Array, Array]:
        """h_j(p) [n, N_o] and dh_j/dp [n, N_o, 2] in numpy (eq. obs): the SQP's compiled
        :meth:`obstacle_h` (tested equal to it) with its gradient, once per iterate."""
        return _obstacle_kernel(np.ascontiguousarray(P), self.centres, self.inv_a2)

    # ------------------------------------------------------------------ the NLP's functions
    # Written once for numpy, torch and CasADi (module docstring): rows, not broadcasting.
    def obstacle_h(self, P: Any) -> Any:
        """h_j(p) = 1 - |(p - c_j) / R_j|^2 [n, N_o] at positions P [n, 2] (eq. obs)."""
        ops, n, No = ops_of(P), P.shape[0], self.num_obstacles
        h = 1.0
        for a in range(2):
            d = ops.outer(ops.col(P, a), np.ones(No)) - ops.const(self.centres[:, a], (n, No))
            z = d * ops.const(1.0 / self.radii[:, a], (n, No))
            h = h - z * z
        return h

    def row_weights(self, theta: Mapping[str, Any]) -> RowWeights:
        """theta (``state_weights`` [M, 6], ``input_weights`` [M, 3], ``omega``, ``omega_f``
        [N_o], ``theta_h`` [M, N_o], ``gamma``) on the rows of the layout."""
        ops, N = ops_of(theta["state_weights"]), self.tree.horizon
        disc = ops.powers(theta["gamma"], N + 1)  # gamma^i, i = 0..N
        running = (self.rows.stage_of_row < N).astype(float)
        state = ops.rows(theta["state_weights"], self.rows.scen_of_row) * ops.outer(
            ops.rows(disc, self.rows.stage_of_row) * ops.const(running, running.shape), np.ones(6))
        inputs = ops.rows(theta["input_weights"], self.rows.scen_of_step) * ops.outer(
            ops.rows(disc, self.rows.stage_of_step), np.ones(3))
        slack = tightening = None
        if self.num_obstacles:
            slack = ops.outer(running, theta["omega"]) + ops.outer(1.0 - running, theta["omega_f"])
            tightening = ops.rows(theta["theta_h"], self.rows.scen_of_row)
        return RowWeights(state, inputs, slack, tightening, disc[N])

    def objective(self, X: Any, U: Any, S: Any, theta: Mapping[str, Any], terminal: Callable[[Any], Any]) -> Any:
        """Phi of eq. MPC (module docstring) at the states X, input nodes U and slacks S of
        the row layout; ``terminal``: V^f on the terminal states [M, 6] -> [M]."""
        return self._objective(X, U, S, self.row_weights(theta), terminal)

    def _objective(self, X: Any, U: Any, S: Any, w: RowWeights, terminal: Callable[[Any], Any]) -> Any:
        ops = ops_of(X)
        e = X - ops.const(self.x_ref, X.shape)
        u = ops.rows(U, self.rows.node_of_step)
        phi = ops.total(w.state * e * e) + ops.total(w.input * u * u)
        phi = phi + w.terminal_discount * ops.total(terminal(ops.rows(X, self.rows.terminal)))
        if self.num_obstacles:
            phi = phi + ops.total(w.slack * S)
        return phi

    def lagrangian(self, X: Any, U: Any, S: Any, mu: Any, theta: Mapping[str, Any],
                   terminal: Callable[[Any], Any]) -> Any:
        """Phi + mu^T (h + theta^h - S): the part of the Lagrangian of eq. MPC that depends on
        theta (the dynamics, initial-state, action and bound terms vanish at a feasible point
        and do not), for the obstacle multipliers mu [M*(N+1), N_o] >= 0."""
        w = self.row_weights(theta)
        phi = self._objective(X, U, S, w, terminal)
        if not self.num_obstacles:
            return phi
        ops = ops_of(X)
        return phi + ops.total(mu * (self.obstacle_h(ops.cols(X, 0, 2)) + w.tightening - S))


@njit(cache=True)
def _obstacle_kernel(P: Array, centres: Array, inv_a2: Array) -> tuple[Array, Array]:
    """(h [n, N_o], dh/dp [n, N_o, 2]) of :meth:`ScenarioTreeNLP.obstacle_h` as loops: numpy's
    broadcasting over ~60 x 3 entries costs more in dispatch than in arithmetic (measured)."""
    n, No = P.shape[0], centres.shape[0]
    h, dh = np.empty((n, No)), np.empty((n, No, 2))
    for r in range(n):
        for j in range(No):
            d0, d1 = P[r, 0] - centres[j, 0], P[r, 1] - centres[j, 1]
            h[r, j] = 1.0 - (d0 * d0 * inv_a2[j, 0] + d1 * d1 * inv_a2[j, 1])
            dh[r, j, 0] = -2.0 * d0 * inv_a2[j, 0]
            dh[r, j, 1] = -2.0 * d1 * inv_a2[j, 1]
    return h, dh
