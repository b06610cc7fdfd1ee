r"""The cold start of the scenario-tree NLP (paper eq. MPC): a heading controller rolled out on
every scenario's model, steering around the tightened obstacles.

The rollout applies, at every stage, both main thrusters at half their range and a tunnel
thrust :math:`f_1 = \mathrm{clip}(2 e_\psi - r + 10^{-3})` towards the reference heading of the
nominal scenario's position :math:`p`: the bearing of the target, or -- when the line there
crosses a tightened obstacle -- the tangent to that obstacle on the side of the target
(:func:`heading_reference`).  A guess straight through an obstacle puts the first SQP iterates
deep in the slacks (multipliers ~1e4, a strongly nonconvex QP); one around it starts near a
local optimum.  The SQP (:mod:`torchship.mpc.sqp`) and its IPOPT fallback
(:mod:`torchship.mpc.ipopt`) start from the same guess.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from torchship.mpc.parameters import tightening_scale

__all__ = ["heading_reference", "heading_rollout"]

Array = np.ndarray


def heading_reference(
    p: Array, target: Array, centres: Array, radii: Array, theta_h: Array, margin: float = 1.2
) -> float:
    """The reference heading (rad) at position ``p`` [2].

    ``centres``, ``radii`` [N_o, 2]: the obstacles' centres and inflated semi-axes;
    ``theta_h`` [N_o]: their tightening.  In the coordinates q = (p - c) / R the tightened
    ellipse h + theta^h = 0 is the circle |q| = sqrt(1 + theta^h), enlarged here by
    ``margin``; the tangents from q make the angle asin(r / |q|) with the direction to the
    centre.  Inside an obstacle the reference points straight out of it.
    """
    best, direction = np.inf, target - p
    for c, R, th in zip(centres, radii, theta_h):
        r = margin * float(tightening_scale(th))
        q, t = (p - c) / R, (target - c) / R
        nq = float(np.linalg.norm(q))
        if nq <= r:
            out = q * R
            return float(np.arctan2(out[1], out[0]))
        seg = t - q
        along = float(np.clip(-(q @ seg) / max(float(seg @ seg), 1e-12), 0.0, 1.0))
        if np.linalg.norm(q + along * seg) >= r or along * np.linalg.norm(seg) >= best:
            continue  # the line misses this obstacle, or another one blocks it first
        best = along * float(np.linalg.norm(seg))
        half = np.arcsin(min(r / nq, 1.0))
        centre = np.arctan2(-q[1], -q[0])
        to_target = np.arctan2(seg[1], seg[0])
        side = min((centre + half, centre - half),
                   key=lambda a: abs(np.arctan2(np.sin(a - to_target), np.cos(a - to_target))))
        direction = np.array([np.cos(side), np.sin(side)]) * R  # back to metres
    return float(np.arctan2(direction[1], direction[0]))


def heading_rollout(
    step: Callable[[Array, Array], Array], s: Array, horizon: int, health: Array, a_min: Array, a_max: Array,
    target: Array, centres: Array, radii: Array, theta_h: Array, action: Array | None = None,
) -> tuple[Array, Array]:
    """States [M, N+1, 6] and inputs [M, N, 3] of the heading controller from ``s`` on the M
    scenarios' models: ``step(x [M, 6], thrust [M, 3])`` is the prediction model and
    ``health`` [M, N, 3] each scenario's thruster mask; ``action`` fixes the first input."""
    M = health.shape[0]
    mean = 0.5 * (a_min + a_max)
    x = np.repeat(np.asarray(s, dtype=float)[None, :], M, axis=0)
    X, U = [x], np.empty((M, horizon, 3))
    for i in range(horizon):
        err = heading_reference(x[0, :2], target, centres, radii, theta_h) - x[0, 2]
        err = np.arctan2(np.sin(err), np.cos(err))
        u = mean.copy()
        # + 1e-3 N: exact-Hessian SQP keeps a mirror-symmetric guess symmetric, and on a
        # symmetric course that point is a saddle between two mirror minima (found by the
        # IPOPT cross-check); a tiny bias breaks the tie
        u[0] = np.clip(2.0 * err - 1.0 * x[0, 5] + 1e-3, a_min[0], a_max[0])
        if i == 0 and action is not None:
            u = np.asarray(action, dtype=float)
        U[:, i] = u
        x = step(x, u * health[:, i])
        X.append(x)
    return np.stack(X, axis=1), U
