"""Record a warm closed loop's solves, or replay them and compare: a speed change must leave
the SQP's iterates alone.

K steps of ``Mission.paper(seed)`` in ``ShipEnv``: at each state V(s_t) (warm-started from the
previous step; its action is applied) and Q(s_t, a_t) on a second instance (warm-started from
its previous Q).  Per solve it keeps status, SQP iterations, QP solves, value, KKT residual,
action and the predicted states.  ``--compare`` replays the recorded states s_t and actions a_t
(the same sequence of solves: a closed loop would feed rounding differences of the actions back
into the states and compare different problems); only the warm starts chain, as they do in
use.  Record at one commit, compare at another:

    python scripts/same_iterates.py --record FILE [--steps 20] [--experiment]
    python scripts/same_iterates.py --compare FILE [--steps 20] [--experiment] [--tol 1e-10]

``--compare`` prints one JSON object (same iterations, statuses and QP solves; the largest
relative differences, max(1, |reference|) scaled) and exits 1 when a count differs or a
value, action or state differs by more than ``--tol``.  Timings (medians of the warm V and Q
solves) are printed too, but a shared machine makes them a rough guide only.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings

import numpy as np
import torch

import torchship as ts

from _report import emit_json  # scripts/ is on sys.path when a script runs


def run(steps: int, experiment: bool, seed: int, replay: list[dict] | None = None) -> list[dict]:
    warnings.simplefilter("ignore", ts.MPCSolveWarning)
    mission = ts.Mission.paper(seed)
    if experiment:
        from trainers.build import build_mpc
        from trainers.config import default_config  # the experiment's MPC

        policy = build_mpc(default_config(), mission)
        policy.restart_progress = None
    else:
        policy = ts.ScenarioTreeMPC.paper(mission)
    q_mpc = ts.ScenarioTreeMPC.paper(mission, theta=policy.theta, solver=policy.solver, qp_tol=policy.qp_tol,
                                     sqp=policy.settings)
    env = ts.ShipEnv(mission)
    env.reset(seed=seed)
    records = []
    for t in range(steps if replay is None else min(steps, len(replay))):
        s = env.state if replay is None else torch.tensor(replay[t]["state"], dtype=torch.float64)
        warm = "auto" if t else None
        t0 = time.perf_counter()
        v = policy.value(s, warm_start=warm)
        t1 = time.perf_counter()
        a = v.action.detach() if replay is None else torch.tensor(replay[t]["applied"], dtype=torch.float64)
        q = q_mpc.q_value(s, a, warm_start=warm)
        t2 = time.perf_counter()
        rec = {"t": t, "state": s.tolist(), "applied": a.tolist(), "ms": {"V": 1e3 * (t1 - t0), "Q": 1e3 * (t2 - t1)}}
        for kind, sol in (("V", v), ("Q", q)):
            rec[kind] = {
                "status": sol.status, "iterations": int(sol.iterations),
                "qp_solves": int(sol.stats.qp_solves), "value": float(sol.value.detach()),
                "kkt_residual": float(sol.kkt_residual), "action": sol.action.detach().tolist(),
                "states": sol.states.detach().numpy().ravel().tolist(),
            }
        records.append(rec)
        if replay is None:
            _, _, terminated, truncated, _ = env.step(a.numpy())
            if terminated or truncated:
                break
    return records


def compare(new: list[dict], ref: list[dict], tol: float) -> dict:
    counts_equal = len(new) == len(ref)
    worst = {"value": 0.0, "kkt_residual": 0.0, "action": 0.0, "states": 0.0}
    differing = []
    for a, b in zip(new, ref):
        for kind in ("V", "Q"):
            x, y = a[kind], b[kind]
            if not all(x[k] == y[k] for k in ("status", "iterations", "qp_solves")):
                counts_equal = False
                differing.append({"t": a["t"], "solve": kind, **{
                    k: [x[k], y[k]] for k in ("status", "iterations", "qp_solves", "value")}})
            for k in ("value", "action", "states"):
                u, w = np.asarray(x[k], dtype=float), np.asarray(y[k], dtype=float)
                worst[k] = max(worst[k], float((np.abs(u - w) / np.maximum(1.0, np.abs(w))).max()))
            worst["kkt_residual"] = max(worst["kkt_residual"], abs(x["kkt_residual"] - y["kkt_residual"]))
    ok = counts_equal and all(worst[k] <= tol for k in ("value", "action", "states"))
    return {"solves": 2 * len(new), "same_iterations_statuses_qp_solves": counts_equal,
            "differing_solves": differing, "max_rel_diff": worst, "tol": tol, "ok": ok}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = ap.add_mutually_exclusive_group(required=True)
    mode.add_argument("--record", metavar="FILE", help="write this commit's records here")
    mode.add_argument("--compare", metavar="FILE", help="compare this commit's records with FILE's")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--experiment", action="store_true", help="the experiment's MPC (torchship-train's defaults)")
    ap.add_argument("--tol", type=float, default=1e-10, help="largest relative difference of values, actions, states")
    args = ap.parse_args(argv)
    if args.steps < 2:
        ap.error("--steps must be >= 2 (step 0 is a cold solve)")
    ref = None
    if args.compare:
        with open(args.compare) as fh:
            ref = json.load(fh)
        if ref["experiment"] != args.experiment or ref["seed"] != args.seed:
            ap.error(f"{args.compare} was recorded with experiment={ref['experiment']}, seed={ref['seed']}")
    records = run(args.steps, args.experiment, args.seed, None if ref is None else ref["records"])
    warm = records[1:]
    timing = {f"{k}_warm_ms_median": float(np.median([r["ms"][k] for r in warm])) for k in ("V", "Q")}
    if args.record:
        with open(args.record, "w") as fh:
            json.dump({"experiment": args.experiment, "seed": args.seed, "records": records}, fh)
        emit_json({"recorded": args.record, "solves": 2 * len(records), **timing}, None)
        return 0
    out = compare(records, ref["records"][: len(records)], args.tol)
    out.update(timing, reference_timing={
        f"{k}_warm_ms_median": float(np.median([r["ms"][k] for r in ref["records"][1:]])) for k in ("V", "Q")})
    emit_json(out, None)
    return 0 if out["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
