"""The oracle: the best theta a search finds on a seed's evaluation missions, learning off.

What learning could at best reach, measured with the evaluation ``torchship-train --seed S``
ends with: the same missions (``evaluation.missions`` of them, their seeds drawn from S), the
same terminal controller and observer, ``evaluation.workers`` processes
(``evaluate_theta.evaluate_missions``).  The search runs over the learnable part of theta
that moves J most: theta^h per obstacle (one value per obstacle, the same in every scenario)
and the nominal scenario's terminal distance weight c (``theta.terminal_distance_weights[0]``);
everything else is the configuration's.  J(theta) is the mean closed-loop cost over the
missions, and every candidate sees the same missions (common random numbers: differences
between candidates are the thetas', not the missions').  A theta with a collision step in
any mission is listed but not chosen (``--allow-collisions`` lets it be).

A point costs one evaluation per mission (~4-6 s of a core each), so the default strategy is
a coordinate search over the grid's values: from the configuration's theta (added to the
grid), along one axis at a time to its best value, until a full round moves nothing; it finds
a coordinate-wise minimum of the grid (the grid's minimum when J is separable).
``--strategy grid`` evaluates the whole product, ``--strategy points --point H1 H2 C ...`` the
given candidates and theta_0 only (a re-evaluation after a change of the code).  Every (point, mission) evaluated is kept in a
JSON cache (``OUT/cache.json``): a re-run, a finer grid or more missions (the evaluation
missions of a seed are prefix-stable) only run what is missing.

J(theta*) is the minimum over the candidates on the same missions, so it is biased low (the
winner's curse grows with the number of candidates); ``gap_closed`` with it understates how
much of the gain learning got.  Evaluating theta* on other missions (another ``--seeds``
value's, or more missions) removes the bias.

Writes ``OUT/oracle.json`` (also printed): per seed theta_0 and J(theta_0), theta* and
J(theta*), the improvement 1 - J*/J0 with its paired bootstrap interval, and every point
evaluated; and ``OUT/landscape_seed_S.png``: J over each obstacle's theta^h (one line per c,
the other theta^h at theta*'s value) and a heat map over both theta^h at c*.

    python scripts/oracle.py --seeds 0 [--missions 16] [--theta-h 0.5 1 1.5 2 3] [--c 5 10 20]
                             [--strategy coordinate|grid] [--config FILE] [--out runs/oracle]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from itertools import product
from pathlib import Path
from typing import Any

import numpy as np

from trainers.build import build_missions, build_mpc, mission_seeds
from trainers.config import Config, ConfigError, deep_merge, read_config_file, validate_config
from trainers.report import gap_closed, improvement_ci, relative_improvement

from _report import emit_json  # scripts/ is on sys.path when a script runs

__all__ = ["Point", "AXES", "gap_closed", "coordinate_search", "grid_search", "SearchResult", "Cache",
           "SeedObjective", "theta_point", "point_overrides", "evaluation_key", "search_seed"]

#: a candidate: (theta^h of obstacle 1, theta^h of obstacle 2, nominal terminal distance weight c)
Point = tuple[float, float, float]
AXES = ("theta_h_1", "theta_h_2", "c")
CACHE_FORMAT = "torchship.oracle-cache/1"
#: the per-mission numbers kept for a point (MissionRecord.summary's)
ROW_FIELDS = ("seed", "cost", "steps", "terminated", "collisions", "min_clearance", "solve_failures", "wall_time")


# ---------------------------------------------------------------------- theta <-> point
def theta_point(cfg: Config) -> Point:
    """The configuration's theta as a point; its theta^h must be the same in every scenario
    (the search moves one value per obstacle)."""
    th = np.broadcast_to(np.asarray(cfg.theta.theta_h, dtype=float), (3, 2))
    if not (th == th[0]).all():
        raise ConfigError(f"theta.theta_h = {cfg.theta.theta_h}: the oracle searches one theta^h per obstacle "
                          "shared by the scenarios; start from such a theta")
    return float(th[0, 0]), float(th[0, 1]), float(cfg.theta.terminal_distance_weights[0])


def point_overrides(point: Point, cfg: Config) -> dict[str, Any]:
    """The configuration entries that make ``cfg``'s theta the point (the failure scenarios'
    distance weights stay the configuration's)."""
    c_rest = list(cfg.theta.terminal_distance_weights[1:])
    return {"theta": {"theta_h": [point[0], point[1]], "terminal_distance_weights": [point[2], *c_rest]}}


#: what only the learning reads: an evaluation (learning off) is the same whatever they are
LEARNING_ONLY = {"optimizer": None, "exploration": None, "theta": ("learn",),
                 "trainer": ("method", "lstd", "dpg", "spsa", "gamma", "cost_scale", "reuse_value_solve")}


def evaluation_key(cfg: Config) -> str:
    """What an evaluation mission's result depends on besides the mission's own seed: the whole
    configuration but the run's seed, its training missions, the evaluation's count and
    workers (the evaluation is bit-identical in any number of processes) and the settings only
    the learning reads (:data:`LEARNING_ONLY`: the learning method, its step sizes, ...)."""
    rest = {k: v for k, v in cfg.model_dump().items() if k not in ("seed", "missions", "evaluation")}
    for section, fields in LEARNING_ONLY.items():
        if fields is None:
            rest.pop(section, None)
        elif section in rest:
            rest[section] = {k: v for k, v in rest[section].items() if k not in fields}
    return hashlib.sha256(json.dumps(rest, sort_keys=True).encode()).hexdigest()[:20]


def _theta_dict(point: Point) -> dict[str, Any]:
    return {"theta_h": [point[0], point[1]], "c": point[2]}


# ---------------------------------------------------------------------- the cache
class Cache:
    """Every (point, evaluation mission) evaluated: ``{"points": {key: {"theta": ..., "missions":
    {mission seed: row}}}}`` in a JSON file, rewritten (atomically) after each batch.

    It holds results of one version of the code: after a change to the solver, the costs or
    the missions, start a new cache (``--cache``).
    """

    def __init__(self, path: str | Path | None = None) -> None:
        self.path = Path(path) if path is not None else None
        self.data: dict[str, Any] = {"format": CACHE_FORMAT, "code": _code_version(), "points": {}}
        if self.path is not None and self.path.exists():
            data = json.loads(self.path.read_text())
            if data.get("format") != CACHE_FORMAT:
                raise ValueError(f"{self.path}: not a {CACHE_FORMAT} file")
            if data.get("code") != self.data["code"]:
                print(f"oracle: {self.path} was written by code {data.get('code')}, this is {self.data['code']}: "
                      "its results are reused (start a new cache if the solver or the costs changed)", file=sys.stderr)
            self.data["points"] = data["points"]

    def rows(self, key: str) -> dict[str, dict[str, Any]]:
        """Mission seed (as a string) -> row, of the points evaluated under ``key``."""
        return self.data["points"].get(key, {}).get("missions", {})

    def add(self, key: str, theta: Mapping[str, Any], rows: Sequence[Mapping[str, Any]]) -> None:
        entry = self.data["points"].setdefault(key, {"theta": dict(theta), "missions": {}})
        for r in rows:
            entry["missions"][str(r["seed"])] = {k: r[k] for k in ROW_FIELDS if k in r}

    def save(self) -> None:
        if self.path is not None:
            from trainers.run_folder import atomic_write_text

            atomic_write_text(self.path, json.dumps(self.data, indent=1) + "\n")


def _code_version() -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(Path(__file__).resolve().parent), "rev-parse", "--short", "HEAD"],
                             capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


# ---------------------------------------------------------------------- J(point) for a seed
#: runs points on missions: (cfg, name -> point, mission indices) -> name -> rows
Runner = Callable[[Config, Mapping[str, Point], Sequence[int]], Mapping[str, Sequence[Mapping[str, Any]]]]


def run_points(cfg: Config, points: Mapping[str, Point], indices: Sequence[int]
               ) -> dict[str, list[dict[str, Any]]]:
    """The points on the configuration's evaluation missions ``indices``, all in one
    evaluation (one pool of ``evaluation.workers`` processes for every (point, mission))."""
    from evaluate_theta import evaluate_missions

    mission = build_missions(cfg)[0][0]
    thetas = {}
    for name, p in points.items():
        mpc = build_mpc(validate_config(deep_merge(cfg, point_overrides(p, cfg))), mission)
        thetas[name] = {k: v.detach().clone() for k, v in mpc.theta.state_dict().items()}
    return evaluate_missions(cfg, thetas, indices)


class SeedObjective:
    """J(point) on one seed's evaluation missions: the mean cost over them; infinite for a
    point with a collision step in any of them unless ``allow_collisions`` (J prices a
    collision only through the obstacle penalty, and no collision is a target of its own: an
    oracle that buys cost with collisions is not one learning should be measured against).

    Each (point, mission) runs at most once over all invocations (``cache``); a call with
    several points runs the missing ones together (``runner``, default :func:`run_points`).
    """

    def __init__(self, cfg: Config | Mapping[str, Any], cache: Cache, runner: Runner | None = None,
                 allow_collisions: bool = False) -> None:
        self.cfg = validate_config(cfg)
        self.cache = cache
        self.runner = runner or run_points
        self.allow_collisions = allow_collisions
        self.eval_seeds = mission_seeds(self.cfg.seed, self.cfg.missions, self.cfg.evaluation.missions)[1]
        self.ran = 0  # mission evaluations run by this object (not read from the cache)
        self.cached = 0

    def key(self, point: Point) -> str:
        return evaluation_key(validate_config(deep_merge(self.cfg, point_overrides(point, self.cfg))))

    def rows(self, point: Point) -> list[dict[str, Any]]:
        """The point's row of each evaluation mission, in the missions' order (all cached)."""
        have = self.cache.rows(self.key(point))
        return [have[str(s)] for s in self.eval_seeds]

    def __call__(self, points: Sequence[Point]) -> list[float]:
        keys = [self.key(p) for p in points]
        groups: dict[tuple[int, ...], dict[str, Point]] = {}
        for p, k in zip(points, keys):
            have = self.cache.rows(k)
            missing = tuple(i for i, s in enumerate(self.eval_seeds) if str(s) not in have)
            self.cached += len(self.eval_seeds) - len(missing)
            if missing:
                groups.setdefault(missing, {})[k] = p
        for missing, named in groups.items():
            t0 = time.perf_counter()
            results = self.runner(self.cfg, named, missing)
            for k, p in named.items():
                rows = list(results[k])
                if [int(r["seed"]) for r in rows] != [self.eval_seeds[i] for i in missing]:
                    raise RuntimeError(f"the evaluation of {p} returned other missions than asked for")
                self.cache.add(k, _theta_dict(p), rows)
                self.ran += len(rows)
            self.cache.save()
            # a long search says where it is (stderr: stdout is the JSON)
            print(f"oracle: seed {self.cfg.seed}: {len(named)} point(s) x {len(missing)} mission(s) in "
                  f"{time.perf_counter() - t0:.0f} s: " + ", ".join(
                      f"{_theta_dict(p)} J {np.mean([r['cost'] for r in self.rows(p)]):.1f}" for p in named.values()),
                  file=sys.stderr, flush=True)
        return [self.value(p) for p in points]

    def value(self, point: Point) -> float:
        """The search's J of a cached point (see the class)."""
        rows = self.rows(point)
        if not self.allow_collisions and any(r["collisions"] for r in rows):
            return math.inf
        return float(np.mean([r["cost"] for r in rows]))


# ---------------------------------------------------------------------- the searches
@dataclass
class SearchResult:
    """The best point, its J, every point's J (in the order evaluated) and the search's rounds."""

    best: Point
    value: float
    values: dict[Point, float] = field(default_factory=dict)
    rounds: int = 0


def _memo(objective: Callable[[Sequence[Point]], Sequence[float]], values: dict[Point, float],
          points: Sequence[Point]) -> list[float]:
    """J of the points, asking ``objective`` only for those not yet in ``values``."""
    new = list(dict.fromkeys(p for p in points if p not in values))
    if new:
        values.update(zip(new, objective(new)))
    return [values[p] for p in points]


def coordinate_search(axes: Sequence[Sequence[float]], start: Sequence[float],
                      objective: Callable[[Sequence[Point]], Sequence[float]], max_rounds: int = 10) -> SearchResult:
    """Coordinate search over a grid: from ``start``, each axis in turn to its best value with
    the others fixed, until a round changes nothing (or ``max_rounds``).

    Args:
        axes: The grid's values per coordinate (``start``'s values are added if missing).
        start: The first point (the configuration's theta).
        objective: Points -> their J (called once per axis line with the points not yet evaluated).
        max_rounds: At most this many rounds over the axes.

    Returns:
        A coordinate-wise minimum of J over the grid; ties keep the current point.
    """
    grid = [sorted(set(map(float, a)) | {float(s)}) for a, s in zip(axes, start)]
    values: dict[Point, float] = {}
    current = tuple(float(s) for s in start)
    (best,) = _memo(objective, values, [current])
    rounds = 0
    for rounds in range(1, max_rounds + 1):
        moved = False
        for d, axis in enumerate(grid):
            line = [current[:d] + (v,) + current[d + 1:] for v in axis]
            js = _memo(objective, values, line)
            k = int(np.argmin(js))
            if js[k] < best:
                current, best, moved = line[k], js[k], True
        if not moved:
            break
    return SearchResult(current, best, values, rounds)


def grid_search(axes: Sequence[Sequence[float]], objective: Callable[[Sequence[Point]], Sequence[float]],
                start: Sequence[float] | None = None) -> SearchResult:
    """Every point of the grid (``start`` added to it), evaluated in one call of ``objective``."""
    grid = [sorted(set(map(float, a)) | ({float(s)} if start is not None else set()))
            for a, s in zip(axes, start if start is not None else [None] * len(axes))]
    values: dict[Point, float] = {}
    points = [tuple(p) for p in product(*grid)]
    js = _memo(objective, values, points)
    k = int(np.argmin(js))
    return SearchResult(points[k], js[k], values, 1)


def points_search(points: Sequence[Sequence[float]], objective: Callable[[Sequence[Point]], Sequence[float]],
                  start: Sequence[float]) -> SearchResult:
    """The best of ``start`` and the given points, evaluated in one call of ``objective``: a
    re-evaluation of known candidates (after a change of the code, or on other missions)."""
    values: dict[Point, float] = {}
    candidates = [tuple(float(v) for v in start)] + [tuple(float(v) for v in p) for p in points]
    js = _memo(objective, values, candidates)
    k = int(np.argmin(js))
    return SearchResult(candidates[k], js[k], values, 1)


# ---------------------------------------------------------------------- one seed
def search_seed(cfg: Config, axes: Sequence[Sequence[float]], strategy: str, cache: Cache,
                max_rounds: int = 10, runner: Runner | None = None, allow_collisions: bool = False,
                points: Sequence[Sequence[float]] = ()) -> dict[str, Any]:
    """The oracle on one seed (``cfg.seed``): the search from the configuration's theta and
    its JSON-ready result (J_0 and J_star are the mean costs, also where a collision made the
    search's J infinite)."""
    t0 = time.perf_counter()
    objective = SeedObjective(cfg, cache, runner, allow_collisions)
    start = theta_point(objective.cfg)
    if strategy == "coordinate":
        res = coordinate_search(axes, start, objective, max_rounds=max_rounds)
    elif strategy == "grid":
        res = grid_search(axes, objective, start=start)
    elif strategy == "points":
        res = points_search(points, objective, start)
    else:
        raise ValueError(f"strategy must be 'coordinate', 'grid' or 'points', got {strategy!r}")
    j0_rows, js_rows = objective.rows(start), objective.rows(res.best)
    j0, js = [r["cost"] for r in j0_rows], [r["cost"] for r in js_rows]

    def point_entry(p: Point) -> dict[str, Any]:
        rows = objective.rows(p)
        return {**_theta_dict(p), "J_mean": float(np.mean([r["cost"] for r in rows])), "J": [r["cost"] for r in rows],
                "arrived": sum(bool(r["terminated"]) for r in rows),
                "collisions": sum(r["collisions"] for r in rows),
                "collisions_per_mission": [r["collisions"] for r in rows],
                "failed_solves": sum(r["solve_failures"] for r in rows),
                "min_clearance": min(r["min_clearance"] for r in rows)}

    return {
        "seed": objective.cfg.seed,
        "missions": len(objective.eval_seeds),
        "eval_seeds": objective.eval_seeds,
        "strategy": strategy,
        "rounds": res.rounds,
        "axes": dict(zip(AXES, [sorted(set(map(float, a)) | {s}) for a, s in zip(axes, start)])),
        "theta_0": _theta_dict(start),
        "J_0": float(np.mean(j0)),
        "J_0_per_mission": j0,
        "theta_star": _theta_dict(res.best),
        "J_star": float(np.mean(js)),
        "collisions_allowed": allow_collisions,
        "J_star_per_mission": js,
        "improvement_star": relative_improvement(j0, js),
        "improvement_star_ci": improvement_ci(j0, js),
        "points_evaluated": len(res.values),
        "points": sorted((point_entry(p) for p in res.values), key=lambda e: e["J_mean"]),
        "mission_evaluations": {"run": objective.ran, "from_cache": objective.cached},
        "wall_s": time.perf_counter() - t0,
    }


# ---------------------------------------------------------------------- the figure
def plot_landscape(result: Mapping[str, Any], path: str | Path) -> Path:
    """J over each obstacle's theta^h through theta* (one line per c) and a heat map of J
    over both theta^h at c* (blank where not evaluated)."""
    from torchship.plotting import new_figure, save_figure

    pts = {(e["theta_h"][0], e["theta_h"][1], e["c"]): e["J_mean"] for e in result["points"]}
    star = (*result["theta_star"]["theta_h"], result["theta_star"]["c"])
    zero = (*result["theta_0"]["theta_h"], result["theta_0"]["c"])
    cs = sorted({p[2] for p in pts})
    fig, axes = new_figure(15.0, 4.6, ncols=3)
    colors = [f"C{i}" for i in range(len(cs))]
    for d, ax in enumerate(axes[:2]):
        other = 1 - d
        for c, color in zip(cs, colors):
            line = sorted((p[d], j) for p, j in pts.items() if p[2] == c and p[other] == star[other])
            if line:
                x, y = zip(*line)
                ax.plot(x, y, "o-", color=color, label=f"c = {c:g}")
        bad = [(p[d], e["J_mean"]) for e in result["points"] if e["collisions"]
               for p in [(e["theta_h"][0], e["theta_h"][1], e["c"])] if p[other] == star[other]]
        if bad:
            ax.plot(*zip(*bad), "x", color="tab:red", markersize=11, mew=2, label="collision steps: not chosen", zorder=6)
        ax.plot([star[d]], [result["J_star"]], "*", color="k", markersize=14, label="theta*", zorder=5)
        if zero[other] == star[other]:
            ax.plot([zero[d]], [result["J_0"]], "s", mfc="none", color="k", markersize=10, label="theta_0", zorder=5)
        ax.set_xlabel(f"theta^h of obstacle {d + 1} (obstacle {other + 1}'s at theta*'s {star[other]:g})")
        ax.set_ylabel(f"J: mean over {result['missions']} evaluation missions")
        ax.grid(True, linewidth=0.3, alpha=0.6)
        ax.legend(fontsize=8)
    ax = axes[2]
    h1 = sorted({p[0] for p in pts if p[2] == star[2]})
    h2 = sorted({p[1] for p in pts if p[2] == star[2]})
    grid = np.full((len(h2), len(h1)), np.nan)
    for (a, b, c), j in pts.items():
        if c == star[2]:
            grid[h2.index(b), h1.index(a)] = j
    im = ax.imshow(grid, origin="lower", cmap="viridis", aspect="auto")
    for i in range(len(h2)):
        for k in range(len(h1)):
            if math.isfinite(grid[i, k]):
                ax.text(k, i, f"{grid[i, k]:.0f}", ha="center", va="center", fontsize=7, color="w")
    ax.set_xticks(range(len(h1)), [f"{v:g}" for v in h1])
    ax.set_yticks(range(len(h2)), [f"{v:g}" for v in h2])
    ax.set_xlabel("theta^h of obstacle 1")
    ax.set_ylabel("theta^h of obstacle 2")
    ax.set_title(f"J at c* = {star[2]:g} (blank: not evaluated)", fontsize=10)
    fig.colorbar(im, ax=ax, label="J")
    fig.suptitle(f"seed {result['seed']}: J(theta_0) = {result['J_0']:.0f}, J(theta*) = {result['J_star']:.0f} "
                 f"({100 * result['improvement_star']:+.1f} %), {result['points_evaluated']} points, "
                 f"{result['strategy']} search")
    return save_figure(fig, path)


# ---------------------------------------------------------------------- main
def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="\n".join(__doc__.splitlines()[-3:]))
    ap.add_argument("--config", type=Path, metavar="FILE",
                    help="YAML/TOML entries over the default configuration (its theta is theta_0, the start)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], metavar="S",
                    help="the runs' seeds whose evaluation missions the oracle searches on, one search each (default 0)")
    ap.add_argument("--missions", type=int, default=None, metavar="K",
                    help="evaluation missions per seed: torchship-train's first K of the seed (default: the "
                         "configuration's evaluation.missions)")
    ap.add_argument("--workers", type=int, default=2, metavar="N",
                    help="processes of the evaluation (default 2; results are the same in any number)")
    ap.add_argument("--theta-h", type=float, nargs="+", default=[0.5, 1.0, 1.5, 2.0, 3.0], metavar="V",
                    help="grid values of theta^h, for each obstacle (default 0.5 1 1.5 2 3)")
    ap.add_argument("--theta-h2", type=float, nargs="+", default=None, metavar="V",
                    help="other grid values for obstacle 2's theta^h (default: those of --theta-h)")
    ap.add_argument("--c", type=float, nargs="+", default=[5.0, 10.0, 20.0], metavar="V",
                    help="grid values of the nominal terminal distance weight (default 5 10 20)")
    ap.add_argument("--strategy", choices=("coordinate", "grid", "points"), default="coordinate",
                    help="coordinate: axis by axis from theta_0 until nothing moves (default); grid: every point; "
                         "points: theta_0 and the --point values only")
    ap.add_argument("--point", type=float, nargs=3, action="append", default=[], metavar=("H1", "H2", "C"),
                    help="with --strategy points: a candidate (theta^h of obstacles 1 and 2, c); repeatable")
    ap.add_argument("--max-rounds", type=int, default=10, metavar="R",
                    help="coordinate search: at most R rounds over the three axes (default 10)")
    ap.add_argument("--allow-collisions", action="store_true",
                    help="let a theta with collision steps be theta* (default: it is evaluated and listed, not chosen)")
    ap.add_argument("--out", type=Path, default=Path("runs/oracle"), metavar="DIR",
                    help="folder of oracle.json, the cache and the figures (default runs/oracle)")
    ap.add_argument("--cache", type=Path, default=None, metavar="FILE",
                    help="the cache of evaluated (point, mission) results (default OUT/cache.json)")
    args = ap.parse_args(argv)
    if (args.strategy == "points") != bool(args.point):
        ap.error("--point goes with --strategy points, which needs at least one --point")
    overrides = read_config_file(args.config) if args.config else {}
    args.out.mkdir(parents=True, exist_ok=True)
    cache = Cache(args.cache or args.out / "cache.json")
    axes = [args.theta_h, args.theta_h2 or args.theta_h, args.c]
    per_seed = []
    for seed in args.seeds:
        evaluation = {"workers": args.workers, **({} if args.missions is None else {"missions": args.missions})}
        cfg = validate_config(deep_merge(overrides, {"seed": seed, "evaluation": evaluation}))
        res = search_seed(cfg, axes, args.strategy, cache, max_rounds=args.max_rounds,
                          allow_collisions=args.allow_collisions, points=args.point)
        res["figure"] = str(plot_landscape(res, args.out / f"landscape_seed_{seed}.png"))
        per_seed.append(res)
        print(f"oracle: seed {seed}: J0 {res['J_0']:.1f} -> J* {res['J_star']:.1f} at {res['theta_star']} "
              f"({res['points_evaluated']} points, {res['mission_evaluations']['run']} missions run, "
              f"{res['wall_s']:.0f} s)", file=sys.stderr)
    emit_json({"config": str(args.config) if args.config else None, "cache": str(cache.path),
               "seeds": per_seed}, args.out / "oracle.json")


if __name__ == "__main__":
    main()
