"""Statistics of training runs' steps: TD errors, solver failures and where theta^h moved.

For each run folder (``metrics/steps.csv`` of ``torchship-train``), over the learning steps:
the median TD error of the applied updates, overall and in bands of distance to the target
(is the MPC's value drop per step matched to kappa L everywhere, or only on average?); the
share of failed V solves and the median SQP iterations per V solve; and the change of the
nominal scenario's theta^h on obstacle 1 summed by the ship's clearance at the step (does the
tightening move near the obstacles, or far from them?).  Prints one JSON object.

    python scripts/run_stats.py runs/sweep/default/default/seed_0 [.../seed_1 ...] [--json FILE]
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np

from _report import emit_json  # scripts/ is on sys.path when a script runs

DISTANCE_BANDS = ((35.0, 50.0), (25.0, 35.0), (15.0, 25.0), (5.0, 15.0))  # m to the target
CLEARANCE_BANDS = ((-np.inf, 0.5), (0.5, 1.0), (1.0, 1.5), (1.5, 2.5), (2.5, np.inf))  # m


def _column(rows: list[dict], name: str) -> np.ndarray:
    return np.array([float(r[name]) if r[name] not in ("", "nan") else np.nan for r in rows])


def run_stats(folder: Path, target: tuple[float, float]) -> dict:
    with open(folder / "metrics" / "steps.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    learn = np.array([r["phase"] == "learn" for r in rows])
    applied = np.array([r["update_applied"] in ("1", "True", "true") for r in rows])
    delta = _column(rows, "delta")
    dist = np.hypot(_column(rows, "s_x") - target[0], _column(rows, "s_y") - target[1])
    clearance = _column(rows, "clearance")
    theta = _column(rows, "theta_h_1_1")
    # theta^h before step k+1 minus before step k: step k's update (theta carries over missions)
    step_change = np.diff(theta, append=theta[-1])
    solved = np.array([r["v_status"] != "" for r in rows])
    ok = np.array([r["v_status"] == "converged" for r in rows])
    used = learn & applied

    def median(mask: np.ndarray) -> float | None:
        return float(np.median(delta[mask])) if mask.any() else None

    return {
        "run": str(folder),
        "td_error_median": median(used),
        "td_error_median_by_distance_m": {f"{lo:g}-{hi:g}": median(used & (dist >= lo) & (dist < hi))
                                          for lo, hi in DISTANCE_BANDS},
        "v_solves": int(solved.sum()),
        "v_failed_share": float(1.0 - ok[solved].mean()),
        "v_iterations_median": float(np.nanmedian(_column(rows, "v_iterations")[solved])),
        "theta_h_nominal_obstacle_1": {"first": float(theta[0]), "last": float(theta[-1])},
        "theta_h_change_by_clearance_m": {f"{lo:g}..{hi:g}": float(step_change[(clearance >= lo) & (clearance < hi)].sum())
                                          for lo, hi in CLEARANCE_BANDS},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", type=Path, nargs="+", help="torchship-train run folders")
    ap.add_argument("--target", type=float, nargs=2, default=(40.0, 10.0), help="the missions' target (m)")
    ap.add_argument("--json", type=Path, help="also write the result here")
    args = ap.parse_args()
    emit_json({"runs": [run_stats(f, tuple(args.target)) for f in args.runs]}, args.json)


if __name__ == "__main__":
    main()
