"""Solver robustness on recorded closed loops: the training missions' states and actions of a
run, replayed through the MPC's V and Q solves in the trainer's order, at the run's *initial*
theta.

A closed-loop comparison of two solver settings is a comparison of two different trajectories
(one failed solve changes every later state).  Replaying the same recorded states and actions
through both settings compares them on the same solves: V(s_0) cold, then Q(s_k, a_k) and
V(s_{k+1}) warm-started exactly as the trainer does, with the trainer's model of the current
(``trainer.observer`` fed the recorded transitions, when ``observe_in_learning``).  Run it at
two commits, or with
``--config FILE``, whose entries override the run's configuration (e.g. other MPC weights or
solver settings), and compare.  Prints one JSON object: per mission segment the solves, failures by
status, SQP iterations and wall time, and the totals.

    python scripts/replay_solves.py RUN_DIR [--missions 1 4] [--steps 150] [--config FILE] [--json FILE]
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings
from collections import Counter
from pathlib import Path

import numpy as np
import torch

from torchship.mpc import MPCSolveWarning
from trainers.build import build_missions, build_mpc
from trainers.config import Config, deep_merge, read_config_file, validate_config
from trainers.run_folder import RunFolder
from trainers.trainer import OBSERVERS

from _report import emit_json  # scripts/ is on sys.path when a script runs


def recorded(run: RunFolder, mission: int, steps: int) -> tuple[torch.Tensor, torch.Tensor]:
    """States s_k and applied actions a_k of the learning phase of one training mission
    (numbered from 1, as in the run folder), from its records file."""
    arr = run.read_mission_arrays(mission)
    learn = np.flatnonzero(arr["phase"] == "learn")[:steps]
    if not learn.size:
        raise SystemExit(f"{run.root}: no learning steps recorded for mission {mission}")
    return torch.from_numpy(arr["states"][learn]), torch.from_numpy(arr["actions"][learn])


def replay(cfg: Config, mission: int, S: torch.Tensor, A: torch.Tensor) -> dict:
    train, _ = build_missions(cfg)
    mpc = build_mpc(cfg, train[mission - 1])
    statuses, iterations = Counter(), []
    t = cfg.trainer
    obs = (OBSERVERS[t.observer](mpc.vessel, mpc.dt, t.observer_gain)
           if t.observer != "none" and t.observe_in_learning else None)

    def model(s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        return (s, None) if obs is None else (obs.model_state(s), obs.disturbance)

    def count(sol) -> None:
        statuses[sol.status] += 1
        iterations.append(sol.iterations)

    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MPCSolveWarning)
        s0, d0 = model(S[0])
        count(mpc.value(s0, warm_start=None, disturbance=d0))
        for k in range(len(S)):
            sk, dk = model(S[k])
            count(mpc.q_value(sk, A[k], disturbance=dk))
            if k + 1 < len(S):
                if obs is not None:
                    obs.update(S[k], A[k], S[k + 1])
                s1, d1 = model(S[k + 1])
                count(mpc.value(s1, disturbance=d1))
    solves = sum(statuses.values())
    return {
        "mission": mission, "solves": solves, "failed": solves - statuses["converged"],
        "statuses": dict(statuses), "iterations_total": sum(iterations),
        "iterations_median": statistics.median(iterations), "wall_time_s": time.perf_counter() - t0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="a torchship-train run folder (config.yaml, records/)")
    ap.add_argument("--missions", type=int, nargs="+", default=[1],
                    help="training missions, numbered from 1 as in the run folder")
    ap.add_argument("--steps", type=int, default=150, help="learning steps replayed per mission")
    ap.add_argument("--config", type=Path, help="YAML/TOML entries overriding the run's configuration")
    ap.add_argument("--json", type=Path, help="also write the result here")
    args = ap.parse_args()
    run = RunFolder(args.run)
    raw = read_config_file(run.config)
    if args.config:
        raw = deep_merge(raw, read_config_file(args.config))
    cfg = validate_config(raw)
    bad = [m for m in args.missions if not 1 <= m <= cfg.missions]
    if bad:
        raise SystemExit(f"--missions {bad}: training missions are numbered 1..{cfg.missions} in {args.run}")
    segments = [replay(cfg, m, *recorded(run, m, args.steps)) for m in args.missions]
    out = {
        "run": str(args.run), "config_override": None if args.config is None else str(args.config),
        "steps": args.steps, "segments": segments,
        "solves": sum(s["solves"] for s in segments), "failed": sum(s["failed"] for s in segments),
        "iterations_total": sum(s["iterations_total"] for s in segments),
        "wall_time_s": sum(s["wall_time_s"] for s in segments),
    }
    emit_json(out, args.json)


if __name__ == "__main__":
    main()
