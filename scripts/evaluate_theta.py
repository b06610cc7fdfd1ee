"""A configuration's initial theta on the evaluation missions of seeds, learning off.

The controller alone, without training: for each seed, ``torchship-train``'s evaluation
missions (same seeds, same terminal controller and observer, ``evaluation.workers``
processes) with the configuration's initial theta.  For A/B comparisons of MPC or cost
settings on the same missions (e.g. ``--config`` with other ``theta`` weights) before any
learning is run.  Prints one JSON object: per seed the missions' J, steps, failed solves,
collision steps and minimum clearance, and the means.

    python scripts/evaluate_theta.py [--config FILE] [--seeds 0 1] [--missions K] [--json FILE]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from trainers.build import build_trainer
from trainers.config import Config, deep_merge, read_config_file, validate_config
from trainers.evaluation import evaluate

from _report import emit_json  # scripts/ is on sys.path when a script runs


def evaluate_missions(cfg: Config, thetas: Mapping[str, Mapping[str, torch.Tensor]] | None = None,
                      indices: Sequence[int] | None = None) -> dict[str, list[dict[str, Any]]]:
    """Each theta on the configuration's evaluation missions, learning off (the evaluation
    ``torchship-train`` ends with, in ``evaluation.workers`` processes).

    Args:
        cfg: A validated configuration: its seed and ``evaluation.missions`` give the missions.
        thetas: Name -> theta state dict; default ``{"initial": the configuration's theta}``.
        indices: Which of the evaluation missions to run (default all), e.g. those not yet cached.

    Returns:
        Name -> one summary row per mission run (``MissionRecord.summary``: cost, steps, seed, ...).
    """
    trainer, evals = build_trainer(cfg)
    if thetas is None:
        thetas = {"initial": {k: v.detach().clone() for k, v in trainer.mpc.theta.state_dict().items()}}
    chosen = evals if indices is None else [evals[i] for i in indices]
    if not chosen:
        return {name: [] for name in thetas}
    records = evaluate(cfg, trainer, chosen, thetas, workers=cfg.evaluation.workers, progress=False)
    return {name: [r.summary() for r in recs] for name, recs in zip(thetas, records)}


def evaluate_seed(overrides: Mapping[str, Any], seed: int, missions: int | None = None) -> dict[str, Any]:
    """The configuration ``overrides`` (over the defaults) on ``missions`` evaluation missions
    of ``seed`` (None: the configuration's ``evaluation.missions``), its initial theta: per
    mission J, steps, failed solves, collisions, and the means."""
    count = {} if missions is None else {"evaluation": {"missions": missions}}
    cfg = validate_config(deep_merge(deep_merge(overrides, {"seed": seed}), count))
    t0 = time.perf_counter()
    rows = evaluate_missions(cfg)["initial"]
    return {
        "seed": seed,
        "J": [r["cost"] for r in rows],
        "steps": [r["steps"] for r in rows],
        "arrived": sum(bool(r["terminated"]) for r in rows),
        "failed_solves": [r["solve_failures"] for r in rows],
        "collisions": [r["collisions"] for r in rows],
        "min_clearance": min(r["min_clearance"] for r in rows),
        "J_mean": statistics.fmean(r["cost"] for r in rows),
        "J_median": statistics.median(r["cost"] for r in rows),
        "wall_s": time.perf_counter() - t0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, help="YAML/TOML entries overriding the default configuration")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1],
                    help="the runs' seeds whose evaluation missions are run (default 0 1)")
    ap.add_argument("--missions", type=int, default=None,
                    help="evaluation missions per seed (default: the configuration's evaluation.missions)")
    ap.add_argument("--json", type=Path, help="also write the result here")
    args = ap.parse_args()
    overrides = read_config_file(args.config) if args.config else {}
    per_seed = [evaluate_seed(overrides, s, args.missions) for s in args.seeds]
    out = {
        "config": str(args.config) if args.config else None,
        "seeds": per_seed,
        "J_mean": statistics.fmean(j for s in per_seed for j in s["J"]),
        "failed_solves": sum(sum(s["failed_solves"]) for s in per_seed),
        "collision_missions": sum(c > 0 for s in per_seed for c in s["collisions"]),
    }
    emit_json(out, args.json)


if __name__ == "__main__":
    main()
