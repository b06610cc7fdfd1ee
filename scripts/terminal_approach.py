"""The terminal controller's approach: steps to the target radius from states near the target.

From 5 start states 3-8 m off the target, on the paper missions of the default run's training
seeds, the default MPC with its terminal weights raised (``terminal_weight_scale``) is run in
``ShipEnv`` until it reaches the target radius (or 120 s), for variants of the terminal
controller: the stage position weights (the learning MPC's, or the terminal controller's
``trainer.terminal_position_weights``) and the disturbance observer on or off.  Prints one
JSON object per variant: arrivals, median steps, mean J, failed solves.

    python scripts/terminal_approach.py [--missions 7] [--json FILE]
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np
import torch

import torchship as ts
from torchship.mpc import MPCSolveWarning, PredictionErrorObserver
from trainers.config import build_mpc, default_config, mission_seeds
from trainers.trainer import clone_mpc, sync_terminal_controller
from _report import emit_json  # scripts/ is on sys.path when a script runs

STARTS = [  # x, y, psi, u, v, r: ahead of, beside and past the target (40, 10)
    [34.0, 7.0, 0.4, 0.7, 0.0, 0.0],
    [36.0, 14.0, -0.6, 0.5, 0.1, 0.0],
    [42.0, 15.0, -2.0, 0.4, 0.0, 0.0],
    [43.6, 13.7, -2.6, 0.43, 0.33, 0.0],
    [42.1, 15.6, -0.78, 0.47, 0.34, 0.0],
]


def approach(mission: ts.Mission, start: list[float], terminal_positions: bool, observer: bool) -> dict:
    cfg = default_config()
    learning = build_mpc(cfg, mission)
    mpc = clone_mpc(learning)  # the trainer's terminal controller, made the trainer's way
    positions = torch.tensor(cfg["trainer"]["terminal_position_weights"], dtype=torch.float64)
    sync_terminal_controller(mpc, learning, cfg["trainer"]["terminal_weight_scale"],
                             positions.expand(learning.tree.num_scenarios) if terminal_positions else None)
    obs = PredictionErrorObserver(mpc.vessel, mpc.dt, cfg["trainer"]["observer_gain"]) if observer else None
    env = ts.ShipEnv(mission)
    env.reset(options={"start": start})
    s, J, steps, fails, done = env.state, 0.0, 0, 0, False
    truncated = False
    while not (done or truncated):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", MPCSolveWarning)
            sol = mpc.value(s, disturbance=None if obs is None else obs.estimate)
        fails += not sol.ok
        a = torch.minimum(torch.maximum(sol.action.detach(), mpc.vessel.a_min), mpc.vessel.a_max)
        _, _, done, truncated, info = env.step(a)
        if obs is not None:
            obs.update(s, a, env.state)
        s, J, steps = env.state, J + info["cost"]["total"], steps + 1
    return {"steps": steps, "arrived": bool(done), "J": J, "failed_solves": fails}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--missions", type=int, default=7, help="training missions of seed 0 to use")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    seeds, _ = mission_seeds(0, args.missions, 0)
    missions = [ts.Mission.paper(int(sd), time_limit=120.0) for sd in seeds]
    out = {}
    for name, positions, observer in [("plain", False, False), ("observer", False, True),
                                      ("observer, terminal_position_weights", True, True)]:
        runs = [approach(m, st, positions, observer) for m in missions for st in STARTS]
        out[name] = {
            "arrived": sum(r["arrived"] for r in runs), "runs": len(runs),
            "steps_median": float(np.median([r["steps"] for r in runs])),
            "J_mean": float(np.mean([r["J"] for r in runs])),
            "failed_solves": sum(r["failed_solves"] for r in runs),
            "steps": [r["steps"] for r in runs],
        }
    emit_json(out, args.json)


if __name__ == "__main__":
    main()
