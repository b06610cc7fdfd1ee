r"""The scenario-tree NLP of paper eq. MPC, but for theta: one definition of its model and data.

.. math::

    \min_{x, u, \sigma}\ \Phi_\theta(x, u, \sigma) \quad\text{s.t.}\quad
    x_{k,i+1} = f(x_{k,i}, u_{n(k,i)} \odot m_{b(k,i)}) + d,\quad x_{k,0} = s,\quad
    h_j(p_{k,i}) + \theta^h_{k,j} \le \sigma_{k,i,j},\quad \sigma \ge 0,\quad
    a_{min} \le u \le a_{max}\ [,\ u_0 = a]

with f the RK4 step of the (smoothed) Cybership II model of length dt (eq. con-dyn), m_b the
thruster mask of branch b (nominal, a main thruster dead), n(k, i) the input node of scenario
k at stage i (eq. non-ant), h_j the elliptic obstacles (eq. obs) and Phi the cost of eq. MPC.

:class:`ScenarioTreeNLP` holds what does not change from solve to solve -- the model, the
tree, the obstacles, the reference and the bounds -- as data.  Every solver of the NLP is built
from it: the SQP's numpy problem (:class:`torchship.mpc.sqp.SQPProblem`), the IPOPT fallback and
peer (:class:`torchship.mpc.ipopt.IpoptNLP`) and the cold start (:mod:`torchship.mpc.guess`);
theta, the terminal cost and the disturbance d are passed per solve.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from torchship.mpc.tree import ScenarioTree
from torchship.vessel import CyberShip2

__all__ = ["ScenarioTreeNLP"]

Array = np.ndarray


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

    def __post_init__(self) -> None:
        # 1 / R^2, taken once: h and its gradient are evaluated at every SQP iterate
        object.__setattr__(self, "inv_a2", 1.0 / (self.radii * self.radii))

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
        """h_j(p) = 1 - |(p - c_j) / R_j|^2 [n, N_o] and dh_j/dp [n, N_o, 2] (eq. obs)."""
        d = P[:, None, :] - self.centres
        return 1.0 - (d * d * self.inv_a2).sum(-1), -2.0 * d * self.inv_a2
