"""scripts/oracle.py and the statistics it and scripts/sweep.py report (trainers.report): the
gap closed, the searches on a synthetic J, the cache, the seeded paired bootstrap."""

from __future__ import annotations

import json
import sys
from itertools import product
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))

import oracle  # noqa: E402

from trainers.build import mission_seeds  # noqa: E402
from trainers.config import validate_config  # noqa: E402
from trainers.report import gap_closed, improvement_ci, pooled_improvement_ci  # noqa: E402

AXES = [[0.25, 0.5, 1.0, 1.5, 2.0], [0.25, 0.5, 1.0, 1.5, 2.0], [5.0, 10.0, 20.0]]


def synthetic_J(p) -> float:
    """A bowl with its grid minimum at (0.5, 1.5, 20), weakly coupled."""
    a, b, c = p
    return 2700 + 40 * (a - 0.6) ** 2 + 25 * (b - 1.4) ** 2 + 30 * (np.log(c) - np.log(18)) ** 2 + 3 * (a - 0.6) * (b - 1.4)


class Counting:
    """A batched objective that counts how often each point is asked for."""

    def __init__(self):
        self.asked: list = []

    def __call__(self, points):
        self.asked.extend(points)
        return [synthetic_J(p) for p in points]


# ---------------------------------------------------------------------- gap closed
def test_gap_closed():
    assert gap_closed(100.0, 100.0, 80.0) == 0.0
    assert gap_closed(100.0, 80.0, 80.0) == 1.0
    assert gap_closed(100.0, 90.0, 80.0) == pytest.approx(0.5)
    assert gap_closed(100.0, 110.0, 80.0) == pytest.approx(-0.5)  # learning made it worse
    assert gap_closed(100.0, 70.0, 80.0) == pytest.approx(1.5)  # beyond the oracle's grid
    assert gap_closed(100.0, 90.0, 100.0) is None  # no gap: the oracle found nothing better
    with pytest.raises(ValueError, match="above J0"):
        gap_closed(100.0, 90.0, 101.0)


# ---------------------------------------------------------------------- searches
def test_coordinate_search_finds_the_grid_minimum_and_asks_each_point_once():
    grid_min = min(product(*AXES), key=synthetic_J)
    assert grid_min == (0.5, 1.5, 20.0)
    f = Counting()
    res = oracle.coordinate_search(AXES, (1.0, 1.0, 10.0), f)
    assert res.best == grid_min and res.value == synthetic_J(grid_min)
    assert len(f.asked) == len(set(f.asked)) == len(res.values)  # never the same point twice
    assert len(res.values) < len(list(product(*AXES))) / 3  # far fewer than the full grid
    assert res.values[(1.0, 1.0, 10.0)] == synthetic_J((1.0, 1.0, 10.0))


def test_the_start_joins_the_grid_and_ties_keep_the_current_point():
    flat = lambda points: [1.0 for _ in points]  # noqa: E731
    res = oracle.coordinate_search(AXES, (0.7, 1.0, 10.0), flat)
    assert res.best == (0.7, 1.0, 10.0) and res.rounds == 1
    assert (0.7, 0.25, 10.0) in res.values  # the start's value is on its axis' grid
    full = oracle.grid_search(AXES, Counting(), start=(0.7, 1.0, 10.0))
    assert len(full.values) == 6 * 5 * 3 and full.best == (0.5, 1.5, 20.0)


def test_the_points_strategy_evaluates_the_start_and_the_candidates_only():
    f = Counting()
    cands = [(0.5, 1.5, 20.0), (1.0, 1.0, 20.0)]
    res = oracle.points_search(cands, f, (3.0, 3.0, 10.0))
    assert sorted(f.asked) == sorted([(3.0, 3.0, 10.0), *cands]) and res.best == (0.5, 1.5, 20.0)
    # the start is a candidate too: when nothing beats it, it is theta*
    assert oracle.points_search([(3.0, 3.0, 5.0)], Counting(), (0.6, 1.4, 18.0)).best == (0.6, 1.4, 18.0)


def _fake_runner(calls):
    """Per (point, mission): the synthetic J plus a mission's own offset (common to all points)."""

    def run(cfg, points, indices):
        seeds = mission_seeds(cfg.seed, cfg.missions, cfg.evaluation.missions)[1]
        calls.append((dict(points), tuple(indices)))
        return {k: [{"seed": seeds[i], "cost": synthetic_J(p) + (seeds[i] % 97), "steps": 100, "terminated": True,
                     "collisions": 0, "min_clearance": 1.0, "solve_failures": 0, "wall_time": 0.0} for i in indices]
                for k, p in points.items()}

    return run


def test_the_cache_runs_each_point_and_mission_once_over_runs(tmp_path):
    path = tmp_path / "cache.json"
    cfg = validate_config({"seed": 3, "evaluation": {"missions": 2}})
    calls: list = []
    first = oracle.search_seed(cfg, AXES, "coordinate", oracle.Cache(path), runner=_fake_runner(calls))
    ran = sum(len(points) * len(idx) for points, idx in calls)
    assert first["mission_evaluations"] == {"run": ran, "from_cache": 0}
    assert ran == 2 * first["points_evaluated"]
    th0 = cfg.theta.theta_h
    assert first["theta_star"] == {"theta_h": [0.5, 1.5], "c": 20.0} and first["theta_0"] == {"theta_h": [th0, th0], "c": 10.0}
    assert first["J_0"] == pytest.approx(np.mean(first["J_0_per_mission"]))
    assert first["J_star"] <= first["J_0"] and first["improvement_star"] > 0
    # a re-run: nothing runs
    calls.clear()
    again = oracle.search_seed(cfg, AXES, "coordinate", oracle.Cache(path), runner=_fake_runner(calls))
    assert calls == [] and again["points"] == first["points"]
    # more missions: only the new mission of each point, the first two from the cache
    more = validate_config({"seed": 3, "evaluation": {"missions": 3}})
    oracle.search_seed(more, AXES, "coordinate", oracle.Cache(path), runner=_fake_runner(calls))
    assert calls and all(idx == (2,) for _, idx in calls)
    assert json.loads(path.read_text())["format"] == oracle.CACHE_FORMAT


def test_a_point_with_a_collision_is_listed_not_chosen(tmp_path):
    cfg = validate_config({"evaluation": {"missions": 2}})
    run = _fake_runner([])

    def colliding(cfg, points, indices):  # the grid's minimum collides
        out = run(cfg, points, indices)
        for k, p in points.items():
            for r in out[k]:
                r["collisions"] = int(p == (0.5, 1.5, 20.0))
        return out

    res = oracle.search_seed(cfg, AXES, "grid", oracle.Cache(None), runner=colliding)
    assert res["theta_star"] != {"theta_h": [0.5, 1.5], "c": 20.0} and not res["collisions_allowed"]
    listed = {(tuple(e["theta_h"]), e["c"]): e for e in res["points"]}
    assert listed[(0.5, 1.5), 20.0]["collisions"] == 2 and listed[(0.5, 1.5), 20.0]["J_mean"] < res["J_star"]
    allowed = oracle.search_seed(cfg, AXES, "grid", oracle.Cache(None), runner=colliding, allow_collisions=True)
    assert allowed["theta_star"] == {"theta_h": [0.5, 1.5], "c": 20.0}
    oracle.plot_landscape(res, tmp_path / "landscape.png")


def test_points_map_to_the_configuration():
    cfg = validate_config()
    assert oracle.theta_point(cfg) == (cfg.theta.theta_h, cfg.theta.theta_h, 10.0)
    moved = validate_config({"theta": oracle.point_overrides((0.5, 1.5, 20.0), cfg)["theta"]})
    assert moved.theta.theta_h == [0.5, 1.5] and moved.theta.terminal_distance_weights == [20.0, 1.0, 1.0]
    assert oracle.evaluation_key(cfg) == oracle.evaluation_key(validate_config({"seed": 4, "evaluation": {"workers": 1}}))
    assert oracle.evaluation_key(cfg) != oracle.evaluation_key(moved)
    # the learning's settings are not the evaluation's: one cache serves every learning method
    learner = validate_config({"trainer": {"method": "lstdq"}, "optimizer": {"name": "sgd", "lr": 1.0},
                               "theta": {"learn": ["theta_h"]}})
    assert oracle.evaluation_key(cfg) == oracle.evaluation_key(learner)
    assert oracle.evaluation_key(cfg) != oracle.evaluation_key(validate_config({"trainer": {"observe_in_learning": False}}))
    with pytest.raises(Exception, match="one theta\\^h per obstacle"):
        oracle.theta_point(validate_config({"theta": {"theta_h": [[1, 1], [0.5, 1], [1, 1]]}}))


def test_the_landscape_figure_is_drawn(tmp_path):
    cfg = validate_config({"evaluation": {"missions": 2}})
    res = oracle.search_seed(cfg, AXES, "coordinate", oracle.Cache(None), runner=_fake_runner([]))
    path = oracle.plot_landscape(res, tmp_path / "landscape.png")
    assert path.read_bytes()[:4] == b"\x89PNG" and path.stat().st_size > 20_000


# ---------------------------------------------------------------------- the bootstrap
def test_pooled_bootstrap_is_seeded_and_reduces_to_the_single_run():
    rng = np.random.default_rng(1)
    ji = rng.uniform(2500, 3000, size=(4, 8))
    jl = ji * rng.normal(0.98, 0.03, size=ji.shape)
    a = pooled_improvement_ci(ji, jl, seed=0)
    assert a == pooled_improvement_ci(ji, jl, seed=0) != pooled_improvement_ci(ji, jl, seed=1)
    point = np.mean([1 - l.mean() / i.mean() for i, l in zip(ji, jl)])
    assert a[0] < point < a[1]
    s = pooled_improvement_ci(ji, jl, seed=0, resample="seeds")
    assert s[0] < point < s[1] and s == pooled_improvement_ci(ji, jl, seed=0, resample="seeds")
    # one seed: the pooled interval is the run's
    assert pooled_improvement_ci(ji[:1], jl[:1], seed=0) == improvement_ci(ji[0], jl[0], seed=0)
    assert pooled_improvement_ci(ji[:1], jl[:1], resample="seeds") is None
    assert pooled_improvement_ci([[1.0]], [[1.0]]) is None
    with pytest.raises(ValueError):
        pooled_improvement_ci([[1.0, 2.0]], [[1.0]])
