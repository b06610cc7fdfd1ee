"""Statistics of training runs' steps: TD errors, solver failures and where theta^h moved.

For each run folder (``metrics/steps.csv`` of ``torchship-train``), over the learning steps:
the median TD error of the applied updates, overall and in bands of distance to the target
(is the MPC's value drop per step matched to kappa L everywhere, or only on average?); the
share of failed V solves and the median SQP iterations per V solve; and the change of the
nominal scenario's theta^h on obstacle 1 summed by the ship's clearance at the step (does the
tightening move near the obstacles, or far from them?); per mission, the TD errors' quartiles
and the share of learning steps with |delta| > 10 kappa L (kappa: the run's
``trainer.cost_scale`` for the Q-learning methods, whose delta is in the MPC's cost units; 1
for the pathwise learner's critic, whose delta is in L's).  Prints one JSON object;
``--figure FILE`` draws the first run's TD errors per mission.

    python scripts/run_stats.py runs/sweep/default/default/seed_0 [.../seed_1 ...] [--json FILE] [--figure FILE]
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np
import yaml

from torchship import plotting

from _report import emit_json  # scripts/ is on sys.path when a script runs

DISTANCE_BANDS = ((35.0, 50.0), (25.0, 35.0), (15.0, 25.0), (5.0, 15.0))  # m to the target
CLEARANCE_BANDS = ((-np.inf, 0.5), (0.5, 1.0), (1.0, 1.5), (1.5, 2.5), (2.5, np.inf))  # m


def _column(rows: list[dict], name: str) -> np.ndarray:
    return np.array([float(r[name]) if r[name] not in ("", "nan") else np.nan for r in rows])


def _cost_scale(folder: Path) -> float:
    """kappa of the run's TD errors: the MPC's cost units per unit of L (1: L's own)."""
    cfg = yaml.safe_load((folder / "config.yaml").read_text()) if (folder / "config.yaml").exists() else {}
    trainer = (cfg or {}).get("trainer", {})
    return 1.0 if trainer.get("method", "pathwise") == "pathwise" else float(trainer.get("cost_scale", 1.0))


def td_errors_by_mission(rows: list[dict], kappa: float) -> dict[str, dict[str, np.ndarray]]:
    """{mission label: {"delta": the learning steps' TD errors, "cost": kappa L of each}}."""
    out: dict[str, dict[str, list[float]]] = {}
    for r in rows:
        if r["phase"] == "learn" and r["delta"] not in ("", "nan"):
            m = out.setdefault(r["mission"], {"delta": [], "cost": []})  # the files number missions from 1
            m["delta"].append(float(r["delta"]))
            m["cost"].append(kappa * float(r["cost"]))
    return {k: {n: np.asarray(v) for n, v in m.items()} for k, m in out.items()}


def run_stats(folder: Path, target: tuple[float, float]) -> dict:
    with open(folder / "metrics" / "steps.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    per_mission = td_errors_by_mission(rows, _cost_scale(folder))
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
        "td_errors_by_mission": {k: {"quartiles": np.percentile(m["delta"], [25, 50, 75]).tolist(),
                                     "share_above_10_kappa_L": float(np.mean(np.abs(m["delta"]) > 10 * m["cost"]))}
                                 for k, m in per_mission.items()},
        "share_above_10_kappa_L": float(np.mean(np.abs(np.concatenate([m["delta"] for m in per_mission.values()]))
                                                > 10 * np.concatenate([m["cost"] for m in per_mission.values()])))
        if per_mission else None,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", type=Path, nargs="+", help="torchship-train run folders")
    ap.add_argument("--target", type=float, nargs=2, default=(40.0, 10.0), help="the missions' target (m)")
    ap.add_argument("--json", type=Path, help="also write the result here")
    ap.add_argument("--figure", type=Path, help="draw the first run's TD errors per mission into this PNG")
    args = ap.parse_args()
    emit_json({"runs": [run_stats(f, tuple(args.target)) for f in args.runs]}, args.json)
    if args.figure is not None:
        with open(args.runs[0] / "metrics" / "steps.csv", newline="") as f:
            per = td_errors_by_mission(list(csv.DictReader(f)), _cost_scale(args.runs[0]))
        unit = "L" if _cost_scale(args.runs[0]) == 1.0 else "kappa L"
        plotting.plot_td_errors({k: m["delta"] for k, m in per.items()}, {k: m["cost"] for k, m in per.items()},
                                args.figure, unit=unit)


if __name__ == "__main__":
    main()
