"""Command-line entry points: ``torchship-train`` and ``torchship-plot``.

Until the Q-learning trainer lands (issue 4), ``torchship-train`` rolls out the paper's mission
(``Mission.paper(seed)``) in :class:`~torchship.environment.ShipEnv` with a simple
line-of-sight heading controller and writes ``mission.png`` and ``rollout.json`` to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Sequence

import numpy as np

from torchship.environment import Mission, ShipEnv
from torchship.plotting import plot_mission


def line_of_sight_thrust(state: np.ndarray, target: np.ndarray, a_min: np.ndarray, a_max: np.ndarray) -> np.ndarray:
    """Heading P-D towards the target by differential main thrust (N = l_y (f3 - f2)).

    The tunnel thruster is left idle: at speed its sway force induces a Munk moment
    (X_udot - Y_vdot) u v that outweighs its own yaw moment l_x f1 on Cybership II.
    """
    dx, dy = target[0] - state[0], target[1] - state[1]
    err = math.atan2(dy, dx) - state[2]
    err = math.atan2(math.sin(err), math.cos(err))
    mean = 0.5 * (a_min + a_max)
    diff = float(np.clip(4.0 * err - 4.0 * state[5], -mean[1], mean[1]))
    return np.clip(np.array([0.0, mean[1] - 0.5 * diff, mean[2] + 0.5 * diff]), a_min, a_max)


def rollout(mission: Mission, seed: int) -> dict:
    env = ShipEnv(mission)
    obs, _ = env.reset(seed=seed)
    lo, hi = env.action_space.low, env.action_space.high
    target = np.asarray(mission.target, dtype=float)
    states, cost, collisions, clearance = [obs.tolist()], 0.0, 0, float("inf")
    terminated = truncated = False
    while not (terminated or truncated):
        obs, reward, terminated, truncated, info = env.step(line_of_sight_thrust(obs, target, lo, hi))
        states.append(obs.tolist())
        cost -= reward
        collisions += int(info["collision"])
        clearance = min(clearance, float(info["clearance"]))
    return {
        "seed": seed, "steps": len(states) - 1, "closed_loop_cost": cost, "reached_target": bool(terminated),
        "collisions": collisions, "min_clearance": clearance, "states": states,
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="torchship-train", description=__doc__)
    parser.add_argument("--seed", type=int, default=0, help="mission seed (current and wind)")
    parser.add_argument("--out", type=Path, default=Path("runs/paper"), help="output folder")
    args = parser.parse_args(argv)
    mission = Mission.paper(args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    result = rollout(mission, args.seed)
    (args.out / "rollout.json").write_text(json.dumps({"mission": mission.to_dict(), **result}, indent=2))
    plot_mission(mission, trajectories={"line of sight": np.asarray(result["states"])},
                 path=args.out / "mission.png", title=f"Mission.paper(seed={args.seed})")
    summary = {k: v for k, v in result.items() if k != "states"}
    print(json.dumps(summary))
    return 0


def plot_main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="torchship-plot", description="Redraw a run folder's mission map.")
    parser.add_argument("run_dir", type=Path)
    args = parser.parse_args(argv)
    data = json.loads((args.run_dir / "rollout.json").read_text())
    mission = Mission.from_dict(data["mission"])
    plot_mission(mission, trajectories={"line of sight": np.asarray(data["states"])},
                 path=args.run_dir / "mission.png")
    return 0
