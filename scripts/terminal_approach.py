"""The terminal controller's approach: steps to the target radius from states near the target.

The default MPC with its terminal weights raised (``terminal_weight_scale``) is run in
``ShipEnv`` from each start state until it reaches the target radius (or 120 s), for variants
of the terminal controller: the stage position weights (the learning MPC's, or the terminal
controller's ``trainer.terminal_position_weights``) and the model of the current
(``trainer.observer``: none, the additive d_hat, the estimated uniform current).  Start states:

- by default 5 states 3-8 m off the target on the paper missions of the default run's
  training seeds;
- with ``--run DIR``, the hand-over states of that run's evaluation missions (where the trainer
  switched to the terminal controller), each with its mission, its theta (initial, or the
  last checkpoint's for the learned theta) and the observer fed the mission's recorded
  transitions up to there, as the trainer's had been: the run's terminal phases, but for the
  wind, whose process restarts at the hand-over.

Prints one JSON object per variant: arrivals, median steps, mean J, failed solves.

    python scripts/terminal_approach.py [--missions 7] [--run DIR] [--json FILE]
"""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

import numpy as np
import torch

import torchship as ts
from torchship.mpc import MPCSolveWarning
from trainers.build import build_mpc, mission_seeds
from trainers.config import Config, default_config, load_config
from trainers.trainer import OBSERVERS, sync_terminal_controller

from _report import emit_json  # scripts/ is on sys.path when a script runs

STARTS = [  # x, y, psi, u, v, r: ahead of, beside and past the target (40, 10)
    [34.0, 7.0, 0.4, 0.7, 0.0, 0.0],
    [36.0, 14.0, -0.6, 0.5, 0.1, 0.0],
    [42.0, 15.0, -2.0, 0.4, 0.0, 0.0],
    [43.6, 13.7, -2.6, 0.43, 0.33, 0.0],
    [42.1, 15.6, -0.78, 0.47, 0.34, 0.0],
]
VARIANTS = [  # name, terminal position weights, observer
    ("plain", False, None),
    ("additive, terminal_position_weights", True, "additive"),
    ("current, terminal_position_weights", True, "current"),  # the default
]


def approach(cfg: Config, mission: ts.Mission, start: list[float], terminal_positions: bool, observer: str | None,
             theta: dict | None = None, history: tuple[np.ndarray, np.ndarray] | None = None) -> dict:
    """One approach from ``start``; ``history`` (states [k+1, 6], actions [k, 3]) is fed to the
    observer first."""
    learning = build_mpc(cfg, mission)
    if theta is not None:
        learning.theta.load_state_dict(theta)
    mpc = learning.clone()  # the trainer's terminal controller, made the trainer's way
    positions = torch.tensor(cfg.trainer.terminal_position_weights, dtype=torch.float64)
    sync_terminal_controller(mpc, learning, cfg.trainer.terminal_weight_scale,
                             positions.expand(learning.tree.num_scenarios) if terminal_positions else None)
    obs = None if observer is None else OBSERVERS[observer](mpc.vessel, mpc.dt, cfg.trainer.observer_gain)
    if obs is not None and history is not None:
        states, actions = (torch.from_numpy(np.asarray(x, dtype=float)) for x in history)
        for k in range(len(actions)):
            obs.update(states[k], actions[k], states[k + 1])
    env = ts.ShipEnv(mission)
    env.reset(options={"start": start})
    s, J, steps, fails, done = env.state, 0.0, 0, 0, False
    truncated = False
    while not (done or truncated):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", MPCSolveWarning)
            sol = mpc.value(s) if obs is None else mpc.value(obs.model_state(s), disturbance=obs.disturbance)
        fails += not sol.ok
        a = torch.minimum(torch.maximum(sol.action.detach(), mpc.vessel.a_min), mpc.vessel.a_max)
        _, _, done, truncated, info = env.step(a)
        if obs is not None:
            obs.update(s, a, env.state)
        s, J, steps = env.state, J + info["cost"]["total"], steps + 1
    return {"steps": steps, "arrived": bool(done), "J": J, "failed_solves": fails}


def default_cases(n_missions: int) -> tuple[dict, list[tuple]]:
    cfg = default_config()
    seeds, _ = mission_seeds(0, n_missions, 0)
    return cfg, [(ts.Mission.paper(int(sd), time_limit=120.0), st, None, None) for sd in seeds for st in STARTS]


def run_cases(run: Path) -> tuple[dict, list[tuple]]:
    """(config, [(mission, hand-over state, theta, (states, actions) before it)]) of a run
    folder's evaluation missions."""
    cfg = load_config(run / "config.yaml")
    _, seeds = mission_seeds(cfg.seed, cfg.missions, cfg.evaluation.missions)
    last = sorted((run / "checkpoints").glob("mission_*.pt"))[-1]
    learned = torch.load(last, weights_only=False)["theta"]
    cases = []
    for kind, theta in (("initial", None), ("final", learned)):
        for i, sd in enumerate(seeds):
            with np.load(run / "records" / f"eval_{kind}_{i + 1:03d}.npz") as rec:
                handed = np.flatnonzero(rec["phase"] == "terminal")
                if handed.size:
                    k = int(handed[0])
                    start = rec["states"][k].tolist()
                    history = (rec["states"][: k + 1], rec["actions"][:k])
                    mission = ts.Mission.paper(int(sd), **{**cfg.mission.model_dump(), "time_limit": 120.0})
                    cases.append((mission, start, theta, history))
    return cfg, cases


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--missions", type=int, default=7, help="training missions of seed 0 to use")
    ap.add_argument("--run", type=Path, default=None, help="a torchship-train run folder: its hand-over states")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    cfg, cases = run_cases(args.run) if args.run is not None else default_cases(args.missions)
    out = {}
    for name, positions, observer in VARIANTS:
        runs = [approach(cfg, m, st, positions, observer, theta, history) for m, st, theta, history in cases]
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
