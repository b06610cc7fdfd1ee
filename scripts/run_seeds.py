"""The paper's experiment over several seeds: one ``torchship-train`` run per seed, then a table.

Each seed is a full run (7 training missions, then the initial and the learned theta on the
same evaluation missions, their own seeds drawn from the run's seed) into ``OUT/seed_S``.
Runs that already hold a ``summary.json`` are read, not re-run.  Prints one JSON object: per
seed ``improvement_eval`` (and its paired median), the evaluation costs, collisions, minimum clearance, failed solves
and wall time, and the mean improvement over the seeds.

    python scripts/run_seeds.py --out runs/seeds [--seeds 0 1 2 3 4] [--jobs 2] [--config FILE]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from _report import emit_json  # scripts/ is on sys.path when a script runs


def run_one(seed: int, out: Path, config: str | None) -> dict:
    folder = out / f"seed_{seed}"
    summary = folder / "summary.json"
    if not summary.exists():
        cmd = [sys.executable, "-m", "trainers", "--seed", str(seed), "--out", str(folder)]
        if config:
            cmd += ["--config", config]
        t0 = time.perf_counter()
        with open(out / f"seed_{seed}.log", "w") as log:
            subprocess.run(cmd, check=True, stdout=log, stderr=subprocess.STDOUT)
        print(f"seed {seed}: {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    s = json.loads(summary.read_text())
    return {
        "seed": seed,
        "improvement_eval": s["improvement_eval"],
        "improvement_eval_median": s.get("improvement_eval_median"),
        "improvement_paper": s["improvement_paper"],
        "eval_cost_initial_mean": s["eval_cost_initial_mean"],
        "eval_cost_final_mean": s["eval_cost_final_mean"],
        "eval_cost_initial": s["eval_cost_initial"],
        "eval_cost_final": s["eval_cost_final"],
        "collisions": s["collisions"] + s["eval_collisions"]["initial"] + s["eval_collisions"]["final"],
        "min_clearance": min(s["min_clearance"], s["eval_min_clearance"]["initial"], s["eval_min_clearance"]["final"]),
        "solve_failures": s["solve_failures"],
        "wall_time_s": s["wall_time"]["this_invocation_s"],
        "theta_h_final_nominal": s["theta_h_final"][0],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True, help="folder of the runs (OUT/seed_S)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--jobs", type=int, default=1, help="runs at once (each evaluates in its own workers)")
    ap.add_argument("--config", default=None, help="a torchship-train --config file for every run")
    ap.add_argument("--json", default=None, help="also write the JSON here")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        rows = list(pool.map(lambda s: run_one(s, out, args.config), args.seeds))
    imps = [r["improvement_eval"] for r in rows]
    result = {
        "seeds": rows,
        "improvement_eval_mean": statistics.fmean(imps),
        "improvement_eval_min": min(imps),
        "improvement_eval_max": max(imps),
        # runs made before summary.json had the paired median have None there
        "improvement_eval_median_mean": (statistics.fmean(meds) if (meds := [
            r["improvement_eval_median"] for r in rows if r["improvement_eval_median"] is not None]) else None),
        "collisions": sum(r["collisions"] for r in rows),
        "min_clearance": min(r["min_clearance"] for r in rows),
        "config": args.config,
    }
    emit_json(result, args.json)


if __name__ == "__main__":
    main()
