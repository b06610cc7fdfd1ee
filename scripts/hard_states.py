"""Robustness of the MPC's solver at states a learning agent's exploration reaches, against IPOPT.

For each mission (``Mission.paper(0)`` and ``Mission.random(seed)``) the suite builds states of
these kinds (:func:`suite_states`):

* ``approach``: 0.5-3 m outside an obstacle's inflated ellipse, heading at its centre at
  0.3-1.3 m/s, on the ray from the start and on two rays 45 degrees off it;
* ``inside_tightened`` / ``inside_inflated``: between the tightened and the inflated ellipse,
  and inside the inflated one (a collision the MPC must recover from);
* ``yaw``: near an obstacle with a high yaw rate (+-0.5 rad/s);
* ``dead_thruster``: 1 m outside an obstacle at full speed (1.3 m/s), where the failure
  scenarios are at their limit;
* ``far``: 60-70 m from the target; ``random``: uniform in the mission's box.

At every state: a cold V solve of ``ScenarioTreeMPC.paper`` (the SQP alone -- no fallback, no
stall test, up to its 100 iterations -- and the MPC as shipped, SQP then IPOPT fallback) and of
CasADi + IPOPT on the same NLP; then one prediction step ahead (the cold
solution's action, plus a small position/heading offset standing in for the current), a warm V
solve of each, warm-started from the cold one.  Prints one JSON object: per kind and in total,
how often each converged, the median times, and how close the values are where both found
the same KKT point (predicted states within ``SAME_POINT``; elsewhere the two found different
local optima, and ``different_optimum_ours_lower`` counts where ours is the lower).

    python scripts/hard_states.py --json FILE [--missions 4] [--quick] [--solver piqp] [--stall-iter N]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time
import warnings

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import torchship as ts  # noqa: E402
from torchship.mpc.ipopt import IpoptNLP, theta_vector  # noqa: E402

from _report import emit_json  # noqa: E402

# Predicted states farther apart than this (max-norm: m, rad, m/s, rad/s): another KKT point.
# Measured on the suite: pairs are either <= 1e-5 apart (one KKT point to the solvers'
# tolerances) or >= 2e-2 (distinct local optima, some with values 2.5e-7 apart)
SAME_POINT = 1e-3
# Where the values at one KKT point differ by more than this, IPOPT solves again at tol 1e-12
# (a referee: the peer's default 1e-10 leaves values ~1e-8 off at some states)
REFEREE_ABOVE = 1e-8


def _ellipse_point(centre: np.ndarray, radii: np.ndarray, direction: np.ndarray, offset: float) -> np.ndarray:
    """The point ``offset`` m outside the ellipse on the ray from its centre along ``direction``."""
    d = direction / np.linalg.norm(direction)
    t = 1.0 / math.sqrt((d[0] / radii[0]) ** 2 + (d[1] / radii[1]) ** 2)  # boundary distance on the ray
    return centre + (t + offset) * d


def _state(p: np.ndarray, psi: float, speed: float, r: float = 0.0) -> np.ndarray:
    return np.array([p[0], p[1], psi, speed, 0.0, r])


def suite_states(mission, mpc, rng: np.random.Generator, quick: bool = False) -> list[tuple[str, np.ndarray]]:
    """(kind, state) pairs for one mission; see the module docstring."""
    out: list[tuple[str, np.ndarray]] = []
    start = mission.start.numpy()[:2]
    theta_h = mpc.theta.theta_h.detach().numpy()[0]  # the nominal scenario's tightening
    offsets, speeds = ((1.0, 2.0), (0.8,)) if quick else ((0.5, 1.0, 2.0, 3.0), (0.3, 0.8, 1.3))
    for j, ob in enumerate(mission.obstacles):
        c, R = ob.center.numpy(), ob.inflated_radii.numpy()
        ray = c - start
        base = math.atan2(ray[1], ray[0])
        angles = [(0.0, offsets, speeds)] + ([] if quick else [(a, (1.0, 2.0), (0.8,)) for a in (-math.pi / 4, math.pi / 4)])
        for delta, offs, spds in angles:
            direction = -np.array([math.cos(base + delta), math.sin(base + delta)])  # centre -> ship
            for off in offs:
                p = _ellipse_point(c, R, direction, off)
                heading = math.atan2(c[1] - p[1], c[0] - p[0])
                out += [("approach", _state(p, heading, v)) for v in spds]
        direction = -np.array([math.cos(base), math.sin(base)])
        # h = 1 - |z|^2 in (-theta^h, 0): |z| = sqrt(1 + theta^h / 2) is halfway into the tightened band
        zt = math.sqrt(1.0 + 0.5 * theta_h[j])
        p_t = c + direction / np.linalg.norm(direction) * zt / math.sqrt(
            (direction[0] / np.linalg.norm(direction) / R[0]) ** 2 + (direction[1] / np.linalg.norm(direction) / R[1]) ** 2)
        tangent = math.atan2(direction[0], -direction[1])
        out.append(("inside_tightened", _state(p_t, tangent, 0.6)))
        p_in = _ellipse_point(c, R, direction, -0.3)
        out.append(("inside_inflated", _state(p_in, tangent, 0.5)))
        p_y = _ellipse_point(c, R, direction, 1.5)
        head = math.atan2(c[1] - p_y[1], c[0] - p_y[0])
        out += [("yaw", _state(p_y, head, 0.8, r)) for r in ((0.5,) if quick else (0.5, -0.5))]
        out.append(("dead_thruster", _state(_ellipse_point(c, R, direction, 1.0), head, 1.3)))
    target = mission.target.numpy()
    for _ in range(1 if quick else 2):
        ang = rng.uniform(-math.pi, math.pi)
        p = target + rng.uniform(60.0, 70.0) * np.array([math.cos(ang), math.sin(ang)])
        out.append(("far", _state(p, rng.uniform(-math.pi, math.pi), rng.uniform(0.0, 1.0))))
    lo = np.minimum(start, target) - 5.0
    hi = np.maximum(start, target) + 5.0
    while sum(k == "random" for k, _ in out) < (1 if quick else 3):
        p = rng.uniform(lo, hi)
        if float(mission.h(torch.as_tensor(p)).max()) > 0.0:
            continue  # inside an obstacle: those have their own kind
        s = np.array([p[0], p[1], rng.uniform(-math.pi, math.pi), rng.uniform(0.0, 1.3),
                      rng.uniform(-0.2, 0.2), rng.uniform(-0.3, 0.3)])
        out.append(("random", s))
    return out


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, 1e3 * (time.perf_counter() - t0)


def run_state(mpc_sqp, mpc, peer, kind: str, s: np.ndarray, rng: np.random.Generator, referee=None) -> list[dict]:
    """Cold then warm V solves at s of the SQP alone, the MPC (SQP + fallback) and IPOPT
    (and the ``referee``, a tighter IPOPT started from the peer's solution, where the values
    at one KKT point differ by more than REFEREE_ABOVE)."""
    th = theta_vector(mpc.theta)
    st = torch.as_tensor(s)
    rows = []
    for m in (mpc_sqp, mpc):
        m.reset()
    alone, t_alone = _timed(lambda: mpc_sqp.value(st, warm_start=None))
    ours, t_ours = _timed(lambda: mpc.value(st, warm_start=None))
    ip = peer.solve(s, th)
    rows.append(_refereed(_row(kind, "cold", s, alone, t_alone, ours, t_ours, ip, ip.w[peer.iX]), ip, th, referee))
    # one step ahead on the prediction model, with an offset the model does not know
    a = ours.action.detach().numpy()
    nxt = mpc.vessel.step_np(s[None], a[None], mpc.dt)[0]
    nxt[:2] += rng.normal(0.0, 0.05, 2)
    nxt[2] += rng.normal(0.0, 0.02)
    sn = torch.as_tensor(nxt)
    alone_w, t_alone_w = _timed(lambda: mpc_sqp.value(sn))  # "auto": warm from its cold solve
    ours_w, t_ours_w = _timed(lambda: mpc.value(sn))
    ip_w = peer.solve(nxt, th, warm=ip) if ip.success else peer.solve(nxt, th)
    rows.append(_refereed(_row(kind, "warm", nxt, alone_w, t_alone_w, ours_w, t_ours_w, ip_w, ip_w.w[peer.iX]),
                          ip_w, th, referee))
    return rows


def _refereed(row: dict, ip, theta: np.ndarray, referee) -> dict:
    """``row`` with ``referee_rel_value_diff`` where its values differ at one KKT point."""
    if referee is not None and row["same_optimum"] and row["rel_value_diff"] > REFEREE_ABOVE:
        ref = referee.solve(ip.state, theta, guess=(ip.w, ip.lam_g, ip.lam_x))
        row["referee_rel_value_diff"] = abs(row["ours_value"] - ref.value) / abs(ref.value) if ref.success else None
    return row


def _row(kind, mode, s, alone, t_alone, ours, t_ours, ip, ip_states) -> dict:
    v_ours, v_ip = float(ours.value.detach()), ip.value
    both = ours.status == "converged" and ip.success
    rel = abs(v_ours - v_ip) / max(abs(v_ip), 1e-300) if both else None
    # the largest difference of the predicted states (m, rad, m/s, rad/s): ~0 at one KKT point
    dist = float(np.abs(ours.states.detach().numpy() - ip_states).max()) if both else None
    return {
        "kind": kind, "mode": mode, "state": [float(x) for x in s],
        "sqp_alone": alone.status, "sqp_alone_ms": t_alone, "sqp_alone_iterations": alone.iterations,
        "ours": ours.status, "ours_solver": ours.solver, "ours_ms": t_ours, "ours_value": v_ours,
        "ipopt": ip.status, "ipopt_ok": ip.success, "ipopt_ms": 1e3 * ip.seconds, "ipopt_iterations": ip.iterations,
        "ipopt_value": v_ip, "rel_value_diff": rel, "max_state_diff": dist,
        "same_optimum": None if dist is None else dist <= SAME_POINT,
        "ours_lower": None if dist is None or dist <= SAME_POINT else v_ours < v_ip,
    }


def summarise(rows: list[dict]) -> dict:
    def med(xs):
        xs = [x for x in xs if x is not None]
        return float(np.median(xs)) if xs else None

    n = len(rows)
    ip_ok = [r for r in rows if r["ipopt_ok"]]
    same = [r["rel_value_diff"] for r in rows if r["same_optimum"]]
    return {
        "solves": n,
        "ipopt_converged": len(ip_ok),
        "ours_converged": sum(r["ours"] == "converged" for r in rows),
        "ours_converged_where_ipopt_did": sum(r["ours"] == "converged" for r in ip_ok),
        "sqp_alone_converged": sum(r["sqp_alone"] == "converged" for r in rows),
        "sqp_alone_share": sum(r["sqp_alone"] == "converged" for r in rows) / max(n, 1),
        "fallback_used": sum(r["ours_solver"] == "ipopt" for r in rows),
        "median_ms": {"sqp_alone": med([r["sqp_alone_ms"] for r in rows]), "ours": med([r["ours_ms"] for r in rows]),
                      "ipopt": med([r["ipopt_ms"] for r in rows])},
        "median_ms_converged": {
            "ours": med([r["ours_ms"] for r in rows if r["ours"] == "converged"]),
            "ipopt": med([r["ipopt_ms"] for r in rows if r["ipopt_ok"]])},
        "same_optimum": len(same),
        "max_rel_value_diff_same_optimum": max(same) if same else None,
        "same_optimum_within_1e-8": sum(v <= 1e-8 for v in same),
        # the same maximum with the referee's value (IPOPT at tol 1e-12) where one was solved
        "max_rel_value_diff_same_optimum_refereed": max(
            (r.get("referee_rel_value_diff", r["rel_value_diff"]) for r in rows if r["same_optimum"]), default=None),
        "different_optimum": sum(r["same_optimum"] is False for r in rows),
        "different_optimum_ours_lower": sum(bool(r["ours_lower"]) for r in rows),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", help="write the JSON result here too")
    ap.add_argument("--missions", type=int, default=4, help="Mission.paper(0) and Mission.random(1..n-1)")
    ap.add_argument("--quick", action="store_true", help="a few states per mission (a smoke run)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the random states and offsets")
    ap.add_argument("--rows", action="store_true", help="include every solve's row in the JSON")
    ap.add_argument("--solver", default=None, choices=("riccati", "piqp", "clarabel"),
                    help="the QP solver (default: the MPC's default, riccati for these trees)")
    ap.add_argument("--stall-iter", type=int, default=None,
                    help="the shipped MPC's SQPSettings.stall_iter (default: the library's)")
    ap.add_argument("--kkt-tol", type=float, default=None,
                    help="the SQP's SQPSettings.kkt_tol (default: the library's 1e-6); the values "
                         "at the same optimum agree to about this")
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore")
    torch.set_num_threads(1)
    rng = np.random.default_rng(args.seed)
    rows: list[dict] = []
    t0 = time.perf_counter()
    for k in range(args.missions):
        mission = ts.Mission.paper(0) if k == 0 else ts.Mission.random(k)
        options = {k: v for k, v in (("stall_iter", args.stall_iter), ("kkt_tol", args.kkt_tol)) if v is not None}
        shipped = ts.SQPSettings(**options)
        mpc = ts.ScenarioTreeMPC.paper(mission, solver=args.solver, sqp=shipped)
        # the SQP on its own: no fallback, no stall or divergence test, up to its iteration limit
        alone = dataclasses.replace(mpc.settings, stall_iter=None, diverge_factor=None)
        mpc_sqp = ts.ScenarioTreeMPC.paper(mission, theta=mpc.theta, fallback=None, sqp=alone, solver=args.solver)
        peer = IpoptNLP(mpc.nlp, mpc.theta.terminal_cost)
        referee = IpoptNLP(mpc.nlp, mpc.theta.terminal_cost, tol=1e-12)
        for kind, s in suite_states(mission, mpc, rng, args.quick):
            rows += [dict(r, mission=k) for r in run_state(mpc_sqp, mpc, peer, kind, s, rng, referee)]
    kinds = sorted({r["kind"] for r in rows})
    result = {
        "script": "hard_states.py", "args": vars(args), "wall_s": time.perf_counter() - t0,
        "total": summarise(rows),
        "cold": summarise([r for r in rows if r["mode"] == "cold"]),
        "warm": summarise([r for r in rows if r["mode"] == "warm"]),
        "by_kind": {k: summarise([r for r in rows if r["kind"] == k]) for k in kinds},
    }
    if args.rows:
        result["rows"] = rows
    emit_json(result, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
