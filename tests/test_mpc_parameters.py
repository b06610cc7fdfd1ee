"""theta's ranges: one table (MPCParameters.BOUNDS) for the constructor, project_, check and the schema."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
import torch

import torchship as ts
from torchship.mpc.parameters import tightened_radii, tightening_scale
from trainers.config import ConfigError, validate_config

X_REF = torch.zeros(6, dtype=torch.float64)
# a value just outside each part's range
OUTSIDE = {"theta_h": -0.1, "state_weights": -1.0, "input_weights": 0.0, "terminal_weights": -1.0,
           "terminal_distance_weights": -1.0, "omega": 0.0, "omega_f": 0.0, "gamma": 1.5}


def test_every_bounded_part_has_a_value_outside_its_range():
    assert set(OUTSIDE) == set(ts.MPCParameters.BOUNDS)


@pytest.mark.parametrize("name", sorted(OUTSIDE))
def test_construction_fails_naming_the_field_and_its_range(name):
    bound = ts.MPCParameters.BOUNDS[name]
    with pytest.raises(ValueError, match=f"^{name} must be finite and {re.escape(str(bound))}, got"):
        ts.MPCParameters(3, 2, X_REF, **{name: OUTSIDE[name]})
    with pytest.raises(ValueError, match=f"^{name} must be finite"):
        ts.MPCParameters(3, 2, X_REF, **{name: math.nan})


def test_zero_slack_weight_fails_at_construction_not_at_the_first_solve():
    with pytest.raises(ValueError, match=r"omega must be finite and > 0, got \[0.0, 0.0\]"):
        ts.MPCParameters(3, 2, X_REF, omega=0)


def test_projection_lands_inside_every_range_and_check_reads_the_same_table():
    theta = ts.MPCParameters(3, 2, X_REF)
    with torch.no_grad():
        for name, t in theta.bounded().items():
            t.fill_(-5.0)
        theta.gamma.fill_(7.0)
    with pytest.raises(ValueError, match="must be finite and"):
        theta.check()
    theta.project_()
    theta.check()
    for name, t in theta.bounded().items():
        bound = ts.MPCParameters.BOUNDS[name]
        expected = 1.0 if name == "gamma" else (theta.min_weight if bound.strict else 0.0)
        assert bool((t == expected).all()), name


@pytest.mark.parametrize("name", ["theta_h", "input_weights", "omega", "omega_f", "terminal_weights"])
def test_the_schema_states_the_tables_range(name):
    want = re.escape(str(ts.MPCParameters.BOUNDS[name]))
    with pytest.raises(ConfigError, match=rf"theta\.{name}: must be .*each {want}, got"):
        validate_config({"theta": {name: OUTSIDE[name]}})


def test_tightened_radii_scale_the_inflated_ellipse_by_sqrt_one_plus_theta():
    radii = np.array([[2.0, 3.0], [1.0, 4.0]])
    th = np.array([3.0, 0.0])
    np.testing.assert_array_equal(tightened_radii(radii, th), [[4.0, 6.0], [1.0, 4.0]])
    assert float(tightening_scale(-0.5)) == 1.0  # below theta's bound: no tightening
    # on the boundary of the tightened ellipse, h + theta^h = 0
    mission = ts.Mission.paper(0)
    obs = mission.obstacles[0]
    r = tightened_radii(obs.inflated_radii.numpy(), 0.7)
    p = obs.center + torch.tensor([r[0], 0.0], dtype=torch.float64)
    assert float(obs.h(p)) + 0.7 == pytest.approx(0.0, abs=1e-14)
