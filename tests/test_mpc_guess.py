"""The cold start's heading reference (torchship.mpc.guess): geometry checked by hand."""

import math

import numpy as np

from torchship.mpc.guess import heading_reference

TARGET = np.array([40.0, 0.0])
CENTRE = np.array([[20.0, 0.0]])
RADII = np.array([[4.0, 2.0]])


def test_free_line_heads_at_the_target():
    # the obstacle lies 10 m to the east of the line: the bearing of the target
    psi = heading_reference(np.array([0.0, 0.0]), TARGET, CENTRE + [0.0, 10.0], RADII, np.array([0.5]))
    assert psi == 0.0


def test_blocked_line_heads_along_a_tangent_of_the_tightened_ellipse():
    p, theta_h, margin = np.array([0.0, 0.3]), np.array([0.5]), 1.2
    psi = heading_reference(p, TARGET, CENTRE, RADII, theta_h, margin)
    # in q = (x - c) / R the tightened, enlarged ellipse is the circle of radius r: the line
    # from q along the scaled heading direction touches it
    r = margin * math.sqrt(1.0 + theta_h[0])
    q = (p - CENTRE[0]) / RADII[0]
    d = np.array([math.cos(psi), math.sin(psi)]) / RADII[0]
    d /= np.linalg.norm(d)
    dist = abs(q[0] * d[1] - q[1] * d[0])  # distance of the centre from the line
    assert abs(dist - r) < 1e-12
    # the side the ship is already on (east, y > 0): the tangent passing east of the centre
    assert psi > 0.0


def test_inside_an_obstacle_heads_straight_out():
    p = np.array([19.0, 0.5])
    psi = heading_reference(p, TARGET, CENTRE, RADII, np.array([0.5]))
    assert abs(psi - math.atan2(0.5, -1.0)) < 1e-12


def test_the_nearest_blocking_obstacle_decides():
    centres = np.array([[30.0, 0.0], [10.0, 0.0]])
    radii = np.array([[2.0, 2.0], [2.0, 2.0]])
    both = heading_reference(np.array([0.0, 0.1]), TARGET, centres, radii, np.array([0.0, 0.0]), 1.0)
    near = heading_reference(np.array([0.0, 0.1]), TARGET, centres[1:], radii[1:], np.array([0.0]), 1.0)
    assert both == near
