"""The Riccati QP backend against PIQP on the SQP's own QPs, and both inside the SQP.

1. Records every QP (values, curvature, tolerance and the SQP's guess: its linearisation point
   and multipliers) of a warm-started closed loop of ``ScenarioTreeMPC.paper(Mission.paper(0))``
   (V(s_t), and Q(s_t, a) with exploration noise on a), and of cold solves from states 1.0 /
   1.5 / 2.0 m outside each obstacle's largest semi-axis, heading at it at 0.8 m/s (12 SQP
   iterations each).
2. Solves each recorded QP with PIQP and with the Riccati backend (from the SQP's guess, no
   fallback) at ``--tol``: same KKT point (objective to 1e-6 relative and primal within 1e-2),
   a different KKT point (then: which one is nearer the SQP's linearisation point), or a
   failure status; the KKT residual of every returned point in cvxpy's canonical data; ms per
   QP as the minimum of ``--repeats`` interleaved solves.
3. The closed loop again with ``solver="piqp"`` and ``solver="riccati"`` side by side: SQP
   iterations, QP solves, values, wall times.

    python scripts/compare_qp_backends.py [--steps 20] [--tol 1e-10] [--repeats 5] [--json FILE]
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import sys
import time
import warnings

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))

import torchship as ts  # noqa: E402
from torchship.mpc.backends.riccati import RiccatiSettings, RiccatiSubproblem  # noqa: E402
from torchship.mpc.subproblem import QPSubproblem  # noqa: E402

from test_riccati_qp import canonical_kkt, objective  # noqa: E402


def hard_states(mission) -> list[torch.Tensor]:
    states = []
    for ob in mission.obstacles:
        c, r = ob.center.numpy(), float(ob.radii.max())
        d = c - mission.start[:2].numpy()
        d /= np.linalg.norm(d)
        for off in (1.0, 1.5, 2.0):
            p = c - d * (r + off)
            states.append(torch.tensor([p[0], p[1], math.atan2(d[1], d[0]), 0.8, 0.0, 0.0], dtype=torch.float64))
    return states


def record(steps: int) -> list[dict]:
    """Every QPSubproblem.solve of the PIQP-run SQP, with the guess the SQP holds."""
    recorded, tag = [], ["V"]
    original = QPSubproblem.solve

    def rec(self, values, hessian=None, pos_diag=None, tol=None, guess=None):
        recorded.append({"fix": self._fix_rows is not None, "values": {k: np.array(v) for k, v in values.items()},
                         "hessian": None if hessian is None else hessian.copy(),
                         "pos_diag": None if pos_diag is None else pos_diag.copy(),
                         "guess": (guess[0].copy(), guess[1].copy(), guess[2]), "tag": tag[0]})
        return original(self, values, hessian, pos_diag, tol)

    mission = ts.Mission.paper(0)
    mpc = ts.ScenarioTreeMPC.paper(mission, solver="piqp")  # the PIQP-run SQP records its QPs
    accepts_guess = QPSubproblem.accepts_guess  # the property (restored below)
    QPSubproblem.solve, QPSubproblem.accepts_guess = rec, True  # the SQP hands its guess over
    try:
        env = ts.ShipEnv(mission)
        env.reset(seed=0)
        rng = np.random.default_rng(0)
        lo, hi = mpc.vessel.a_min, mpc.vessel.a_max
        for t in range(steps):
            s = env.state
            tag[0] = "closed loop"
            sol = mpc.value(s, warm_start="auto" if t else None)
            a = sol.action.detach()
            mpc.q_value(s, torch.clamp(a + 0.1 * (hi - lo) * torch.as_tensor(rng.standard_normal(3)), lo, hi), warm_start=sol)
            env.step(a.numpy())
        cold = ts.ScenarioTreeMPC.paper(mission, solver="piqp", sqp=ts.SQPSettings(max_iter=12))
        tag[0] = "hard cold"
        for s in hard_states(mission):
            cold.value(s, warm_start=None)
    finally:
        QPSubproblem.solve, QPSubproblem.accepts_guess = original, accepts_guess
    return recorded


def compare_qps(recorded: list[dict], tol: float, repeats: int) -> dict:
    mpc = ts.ScenarioTreeMPC.paper(ts.Mission.paper(0))
    args = (mpc.tree, len(mpc.obstacles), mpc.vessel.a_min.numpy(), mpc.vessel.a_max.numpy())
    subs = {fix: (QPSubproblem(*args, fix_first_input=fix, dead_inputs=mpc.nlp.dead_inputs(), tol=tol),
                  RiccatiSubproblem(*args, fix_first_input=fix, dead_inputs=mpc.nlp.dead_inputs(), tol=tol,
                                    settings=RiccatiSettings(rescue=False, max_iter=200))) for fix in (False, True)}
    r0 = recorded[0]
    subs[False][1].solve(r0["values"], r0["hessian"], r0["pos_diag"])  # numba: load or compile
    outcome: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    rows = []
    for r in recorded:
        ref, ric = subs[r["fix"]]
        v, H, pd, g = r["values"], r["hessian"], r["pos_diag"], r["guess"]
        best = [math.inf, math.inf]
        for _ in range(repeats):
            t0 = time.perf_counter()
            a = ref.solve(v, H, pd, tol)
            t1 = time.perf_counter()
            b = ric.solve(v, H, pd, tol, guess=g)
            t2 = time.perf_counter()
            best = [min(best[0], t1 - t0), min(best[1], t2 - t1)]
        far = lambda q: max(float(np.abs(q.X - g[0]).max()), float(np.abs(q.U - g[1]).max()))  # noqa: E731
        fa, fb = objective(ref, v, H, pd, a), objective(ref, v, H, pd, b)
        same = abs(fa - fb) <= 1e-6 * max(1.0, abs(fa)) and max(np.abs(a.X - b.X).max(), np.abs(a.U - b.U).max()) <= 1e-2
        if a.status != "solved":
            kind = f"PIQP {a.status}, Riccati {b.status}"
        elif b.status != "solved":
            kind = f"Riccati reports {b.status}"
        elif same:
            kind = "same KKT point"
        elif far(b) < far(a):
            kind = "other KKT point, nearer the linearisation point than PIQP's"
        else:
            kind = "other KKT point, not nearer (wrong)"
        outcome[r["tag"]][kind] += 1
        kb = canonical_kkt(ref, v, H, pd, b)
        ka = canonical_kkt(ref, v, H, pd, a)
        rows.append({"set": r["tag"], "kind": kind, "ms_piqp": 1e3 * best[0], "ms_riccati": 1e3 * best[1],
                     "it_piqp": a.iterations, "it_riccati": b.iterations, "solved": b.status == "solved",
                     "piqp_solved": a.status == "solved",
                     "kkt_riccati": max(kb["stationarity"], kb["primal"], kb["complementarity"]),
                     "kkt_piqp": max(ka["stationarity"], ka["primal"], ka["complementarity"]),
                     "far_piqp": far(a), "far_riccati": far(b), "negative_curvature": b.info["negative_curvature_iterations"] > 0})
    ok = [x for x in rows if x["solved"]]
    med = lambda key, xs: float(np.median([x[key] for x in xs]))  # noqa: E731
    return {
        "n": len(rows), "tol": tol, "outcomes": {k: dict(v) for k, v in outcome.items()},
        "ms_per_qp_median": {"piqp": med("ms_piqp", rows), "riccati_solved": med("ms_riccati", ok), "riccati_all": med("ms_riccati", rows)},
        "iterations_median": {"piqp": med("it_piqp", rows), "riccati_solved": med("it_riccati", ok)},
        "kkt_residual_riccati_solved": {"median": med("kkt_riccati", ok), "max": max(x["kkt_riccati"] for x in ok)},
        "kkt_residual_piqp_solved": {"median": med("kkt_piqp", [x for x in rows if x["piqp_solved"]]),
                                     "max": max(x["kkt_piqp"] for x in rows if x["piqp_solved"])},
        "qps_with_negative_curvature": sum(x["negative_curvature"] for x in rows),
        "farther_than_5m_from_linearisation": {"piqp_solved": sum(x["far_piqp"] > 5 for x in rows if x["piqp_solved"]),
                                               "riccati_solved": sum(x["far_riccati"] > 5 for x in ok)},
    }


def closed_loop(steps: int) -> dict:
    mission = ts.Mission.paper(0)
    mpcs = {name: ts.ScenarioTreeMPC.paper(mission, solver=name) for name in ("piqp", "riccati")}
    for m in mpcs.values():  # compile / set up, then forget
        m.value(mission.start, warm_start=None)
        m.reset()
    env = ts.ShipEnv(mission)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    out = {name: collections.defaultdict(list) for name in mpcs}
    for t in range(steps):
        s = env.state
        a_exp = None
        for name, m in mpcs.items():
            t0 = time.perf_counter()
            v = m.value(s, warm_start="auto" if t else None)
            ms = 1e3 * (time.perf_counter() - t0)
            lo, hi = m.vessel.a_min, m.vessel.a_max
            if a_exp is None:
                a = v.action.detach()
                a_exp = torch.clamp(a + 0.1 * (hi - lo) * torch.as_tensor(rng.standard_normal(3)), lo, hi)
            t0 = time.perf_counter()
            q = m.q_value(s, a_exp)
            msq = 1e3 * (time.perf_counter() - t0)
            for key, val in (("V_ms", ms), ("Q_ms", msq), ("V", float(v.value.detach())), ("Q", float(q.value.detach())),
                             ("V_iterations", v.iterations), ("Q_iterations", q.iterations),
                             ("qp_solves", v.stats.qp_solves + q.stats.qp_solves),
                             ("failed", int(v.status != "converged") + int(q.status != "converged"))):
                out[name][key].append(val)
        env.step(a.numpy())
    summary = {}
    for name, o in out.items():
        summary[name] = {"V_ms_median": float(np.median(o["V_ms"])), "Q_ms_median": float(np.median(o["Q_ms"])),
                         "total_ms": float(sum(o["V_ms"]) + sum(o["Q_ms"])), "sqp_iterations": int(sum(o["V_iterations"]) + sum(o["Q_iterations"])),
                         "qp_solves": int(sum(o["qp_solves"])), "failed": int(sum(o["failed"]))}
    ref = out["piqp"]
    summary["riccati"]["max_rel_diff_V"] = float(max(abs(a - b) / max(1.0, abs(a)) for a, b in zip(ref["V"], out["riccati"]["V"])))
    summary["riccati"]["max_rel_diff_Q"] = float(max(abs(a - b) / max(1.0, abs(a)) for a, b in zip(ref["Q"], out["riccati"]["Q"])))
    hard = []
    for s in hard_states(mission):
        row = {}
        for name in mpcs:
            m = ts.ScenarioTreeMPC.paper(mission, solver=name)
            t0 = time.perf_counter()
            sol = m.value(s, warm_start=None)
            row[name] = {"status": sol.status, "iterations": sol.iterations, "V": float(sol.value.detach()),
                         "ms": 1e3 * (time.perf_counter() - t0)}
        hard.append(row)
    summary["hard_cold"] = hard
    return summary


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--tol", type=float, default=1e-10)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    warnings.simplefilter("ignore")
    recorded = record(args.steps)
    result = {"qps": compare_qps(recorded, args.tol, args.repeats), "closed_loop": closed_loop(args.steps)}
    text = json.dumps(result, indent=1, default=float)
    print(text)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")
    return result


if __name__ == "__main__":
    main()
