"""Time the scenario-tree MPC in closed loop on the paper mission, against CasADi + IPOPT.

K closed-loop steps of ``Mission.paper(seed)`` in ``ShipEnv`` with ``ScenarioTreeMPC.paper``
(the policy: V(s_t) warm-started from the previous step), and at every step, at the same state
and theta: a cold solve, the gradient of V, one Q-learning TD step (Q(s_t, a_t), V(s_{t+1}),
loss 0.5 (L + V(s+).detach() - Q)^2, backward, SGD on the learnable theta, projection), and the
same NLP in CasADi + IPOPT (torchship.mpc.ipopt): warm (shifted primal-dual guess), cold, and
the TD step's Q, V and Lagrangian-jacobian gradients.  Then a batch of states through
``mpc.value`` and optionally a pyinstrument profile of the next warm solves.  Prints one JSON object
(times in ms: median, p10, p90).

    python scripts/bench_mpc.py --json FILE [--steps 40] [--batch 64] [--profile FILE] [--experiment]

``--experiment`` uses the experiment's MPC (``torchship-train``'s default configuration: its
theta with the distance-weighted terminal cost, omega = 100, its SQP tolerances) instead of the
library's ``ScenarioTreeMPC.paper`` defaults; the closed-loop logic of the trainer (the model of
the current, the cold restart of stalled solves) stays out: the benchmark times the NLP.

The MPC instances (policy, cold, TD, batch) share one theta, so each keeps its own warm start.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
import warnings

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import torchship as ts  # noqa: E402
from torchship.mpc.ipopt import IpoptNLP, theta_vector, torch_grad_vector, verify_model  # noqa: E402

from _report import emit_json  # noqa: E402

SAME_OPTIMUM = 1e-6  # |V - V_ipopt| / |V| above this: a different local optimum (or a failure)


# ---------------------------------------------------------------------------- helpers
def stats(values) -> dict | None:
    """median, p10, p90, n of the finite values (None when there are none)."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    if not v.size:
        return None
    p10, med, p90 = np.percentile(v, [10, 50, 90])
    return {"median": float(med), "p10": float(p10), "p90": float(p90), "n": int(v.size)}


def med(values) -> float | None:
    s = stats(values)
    return None if s is None else s["median"]


def ratio(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None or b == 0 else a / b


def timed(fn):
    """(fn(), wall ms); the process CPU ms of the call is left in timed.cpu_ms (the machine may
    be shared: CPU time is the figure that load does not inflate, wall time the one that counts)."""
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    timed.cpu_ms = 1e3 * (time.process_time() - c0)
    return out, 1e3 * (time.perf_counter() - t0)


def ok(sol) -> bool:
    return sol.status == "converged"


def rel_diff(ours: float, ipopt: float) -> float:
    return abs(ours - ipopt) / max(abs(ours), 1e-300)


def solve_record(sol, ms: float, cpu_ms: float | None = None) -> dict:
    t = sol.stats
    parts = {k: 1e3 * getattr(t, f"{k}_time") for k in ("linearise", "qp", "globalise")}
    return {
        "ms": ms, "cpu_ms": cpu_ms, "status": sol.status, "iterations": sol.iterations,
        "value": float(sol.value.detach()), "kkt_residual": sol.kkt_residual,
        "qp_solves": t.qp_solves, **{f"{k}_ms": v for k, v in parts.items()},
        "untimed_ms": 1e3 * t.total_time - sum(parts.values()),
    }


def ipopt_record(sol) -> dict:
    return {"ms": 1e3 * sol.seconds, "cpu_ms": 1e3 * sol.cpu_seconds, "status": sol.status, "ok": sol.success,
            "iterations": sol.iterations, "value": sol.value}


# ---------------------------------------------------------------------------- set-up
def build(args):
    mission = ts.Mission.paper(args.seed)
    if args.experiment:
        from trainers.build import build_mpc
        from trainers.config import default_config  # the experiment's MPC

        policy = build_mpc(default_config(), mission)
        policy.restart_progress = None
    else:
        policy = ts.ScenarioTreeMPC.paper(mission)
    theta = policy.theta
    theta.set_learnable(ts.MPCParameters.PARTS)  # all, for the gradient check against IPOPT
    learn = [p for n, p in theta.named_parameters() if _part(n) in args.learn]
    if not learn:
        raise SystemExit(f"--learn {args.learn}: no parameters")
    others = {name: ts.ScenarioTreeMPC.paper(mission, theta=theta, solver=policy.solver, qp_tol=policy.qp_tol,
                                             sqp=policy.settings) for name in ("cold", "td", "batch")}
    peer = IpoptNLP(policy.nlp, policy.theta.terminal_cost, tol=args.ipopt_tol, max_iter=args.ipopt_max_iter, warm_mu=args.ipopt_warm_mu)
    return mission, policy, others, peer, learn


def _part(name: str) -> str:
    return "terminal" if name.startswith("terminal_cost.") else name


def warm_up(mission, mpcs, peer):
    """Compile every instance's two subproblems and the solvers; returns the TD chains' start."""
    s0 = mission.start.clone()
    a0 = None
    for mpc in mpcs:
        v = mpc.value(s0, warm_start=None)
        a0 = v.action.detach()
        mpc.q_value(s0, a0, warm_start=None)
    td = mpcs[2]
    td.value(s0, warm_start=None)  # the TD chain starts from V(s_0)
    th = theta_vector(mpcs[0].theta)
    ip = peer.solve(s0.numpy(), th)
    peer.solve(s0.numpy(), th, a0.numpy(), warm=ip)
    return ip


def all_grads(theta, value) -> np.ndarray:
    names = [n for n, _ in theta.named_parameters()]
    g = torch.autograd.grad(value, [p for _, p in theta.named_parameters()], retain_graph=True)
    return torch_grad_vector(theta, dict(zip(names, g)))


def grad_rel(g: np.ndarray, g_ip: np.ndarray) -> float:
    return float(np.linalg.norm(g - g_ip) / max(np.linalg.norm(g_ip), 1e-300))


# ---------------------------------------------------------------------------- one step
def td_step_ours(mpc, opt, mission, s, a, s1, rec):
    """Q(s, a), V(s+), loss, backward, SGD step, projection; returns (Q, V+) solutions."""
    (q, v1), ms_solve = timed(lambda: (mpc.q_value(s, a), mpc.value(s1)))
    cpu_solve = timed.cpu_ms
    grads = {}
    if ok(q) and ok(v1):  # untimed: gradients for the check against IPOPT
        grads = {"Q": all_grads(mpc.theta, q.value), "V_next": all_grads(mpc.theta, v1.value)}

    def update():
        L = ts.stage_cost(s, a, mission).total.detach()
        loss = 0.5 * (L + v1.value.detach() - q.value) ** 2
        opt.zero_grad()
        if q.value.requires_grad:
            loss.backward(inputs=[p for g in opt.param_groups for p in g["params"]])
            opt.step()
            mpc.theta.project_()
        return float(loss)

    loss, ms_update = timed(update)
    rec["td"] = {"ms": ms_solve + ms_update, "cpu_ms": cpu_solve + timed.cpu_ms, "update_ms": ms_update, "loss": loss,
                 "Q": solve_record(q, float("nan")), "V_next": solve_record(v1, float("nan"))}
    return q, v1, grads


def td_step_ipopt(peer, th, s, a, s1, last):
    def run():
        q = peer.solve(s, th, a, warm=last)
        v1 = peer.solve(s1, th, warm=q)
        return q, v1, peer.gradient(q), peer.gradient(v1)

    (q, v1, gq, gv), ms = timed(run)
    return q, v1, {"Q": gq, "V_next": gv}, ms, timed.cpu_ms


def compare(rec, kind, ours, ip, g_ours=None, g_ip=None, peer=None):
    """Value (and gradient) agreement; where the values differ and ``peer`` is given (V only),
    the smallest reduced-Hessian eigenvalue at both points (< 0: a saddle point)."""
    if not (ok(ours) and ip.success):
        rec.setdefault("compare", {})[kind] = None
        return
    v = float(ours.value.detach())
    r = rel_diff(v, ip.value)
    entry = {"rel_diff": r, "ours_higher": v > ip.value}
    if g_ours is not None and g_ip is not None and r <= SAME_OPTIMUM:
        entry["grad_rel_diff"] = grad_rel(g_ours, g_ip)
    if peer is not None and r > SAME_OPTIMUM:
        w, lam = peer.from_mpc(ours)
        entry["ours_min_eig"] = peer.reduced_hessian_min_eig(w, ip.p, lam)
        entry["ipopt_min_eig"] = peer.reduced_hessian_min_eig(ip.w, ip.p, ip.lam_g)
    rec.setdefault("compare", {})[kind] = entry


def closed_loop(args, mission, policy, others, peer, learn, ip_td_last):
    env = ts.ShipEnv(mission)
    env.reset(seed=args.seed)
    opt = torch.optim.SGD(learn, lr=args.lr)
    records, ip_prev = [], None
    for t in range(args.steps):
        s = env.state
        th = theta_vector(policy.theta)
        rec = {"t": t, "state": s.tolist(), "theta": th.tolist()}
        sol, ms = timed(lambda: policy.value(s, warm_start="auto" if t else None))
        rec["warm"] = solve_record(sol, ms, timed.cpu_ms)
        g_v = None
        if ok(sol):
            _, rec["grad_ms"] = timed(lambda: torch.autograd.grad(sol.value, learn, retain_graph=True))
            g_v = all_grads(policy.theta, sol.value)
            rec["sensitivity_ms"] = sensitivity_ms(sol, learn)
        cold, ms = timed(lambda: others["cold"].value(s, warm_start=None))
        rec["cold"] = solve_record(cold, ms, timed.cpu_ms)
        ip_w = peer.solve(s.numpy(), th, warm=ip_prev)
        ip_c = peer.solve(s.numpy(), th)
        rec["ipopt_warm"], rec["ipopt_cold"] = ipopt_record(ip_w), ipopt_record(ip_c)
        ip_prev = ip_w if ip_w.success else None
        if args.sens_every and t % args.sens_every == 0:
            rec["sensitivity_check"] = sensitivity_check(peer, sol, ip_w, policy.theta)
        compare(rec, "V_warm", sol, ip_w, g_v, peer.gradient(ip_w) if ip_w.success else None, peer)
        compare(rec, "V_cold", cold, ip_c, peer=peer)
        rec["action_max_abs_diff_vs_ipopt"] = float(np.abs(sol.action.detach().numpy() - peer.first_input(ip_w)).max())
        a = sol.action.detach()
        _, _, terminated, truncated, info = env.step(a.numpy())
        s1 = env.state
        q, v1, g_td = td_step_ours(others["td"], opt, mission, s, a, s1, rec)
        ip_q, ip_v1, g_ip, ms, cpu = td_step_ipopt(peer, th, s.numpy(), a.numpy(), s1.numpy(), ip_td_last)
        rec["ipopt_td"] = {"ms": ms, "cpu_ms": cpu, "Q": ipopt_record(ip_q), "V_next": ipopt_record(ip_v1)}
        ip_td_last = ip_v1 if ip_v1.success else None
        compare(rec, "Q", q, ip_q, g_td.get("Q"), g_ip["Q"])
        compare(rec, "V_next", v1, ip_v1, g_td.get("V_next"), g_ip["V_next"])
        rec["collision"] = bool(info["collision"])
        records.append(rec)
        print(progress(rec), file=sys.stderr, flush=True)
        if terminated or truncated:
            break
    return records, env


def sensitivity_check(peer, sol, ip, theta) -> dict | None:
    """d action / d theta_h: torch autograd (3 VJPs through Solution.action) against central
    differences of IPOPT re-solves, where both found the same optimum."""
    if not (ok(sol) and ip.success and sol.action.requires_grad):
        return None
    if rel_diff(float(sol.value.detach()), ip.value) > SAME_OPTIMUM:
        return None
    rows, n = [], theta.theta_h.numel()
    for k in range(3):
        g = torch.autograd.grad(sol.action[k], theta.theta_h, retain_graph=True, allow_unused=True)[0]
        rows.append(np.zeros(n) if g is None else g.detach().numpy().ravel())
    ours, fd = np.stack(rows), peer.action_jacobian_fd(ip, range(n))
    norm = float(np.linalg.norm(fd))
    return {"fd_norm": norm, "abs_diff": float(np.abs(ours - fd).max()),
            "rel_diff": float(np.linalg.norm(ours - fd) / norm) if norm > 1e-6 else None}


def sensitivity_ms(sol, learn) -> float | None:
    if not sol.states.requires_grad:
        return None
    _, ms = timed(lambda: torch.autograd.grad(sol.states.sum(), learn, retain_graph=True, allow_unused=True))
    return ms


def progress(rec) -> str:
    w, iw = rec["warm"], rec["ipopt_warm"]
    c = rec["compare"].get("V_warm") or {}
    return (f"t={rec['t']:3d} ours {w['status']} it={w['iterations']} {w['ms']:.0f} ms"
            f" | cold it={rec['cold']['iterations']} {rec['cold']['ms']:.0f} ms | td {rec['td']['ms']:.0f} ms"
            f" | ipopt warm it={iw['iterations']} {iw['ms']:.0f} ms cold {rec['ipopt_cold']['ms']:.0f} ms"
            f" td {rec['ipopt_td']['ms']:.0f} ms | rel {c.get('rel_diff', float('nan')):.1e}")


# ---------------------------------------------------------------------------- batch, profile
def batch_states(records_states: list[torch.Tensor], n: int, seed: int) -> torch.Tensor:
    """n states near visited ones (a replay-buffer minibatch), in random order."""
    g = torch.Generator().manual_seed(seed)
    S = torch.stack(records_states)
    idx = torch.randint(0, S.shape[0], (n,), generator=g)
    noise = torch.tensor([0.5, 0.5, 0.05, 0.05, 0.02, 0.02], dtype=torch.float64)
    return S[idx] + noise * torch.randn(n, 6, generator=g, dtype=torch.float64)


def batched(mpc, peer, states: torch.Tensor) -> dict:
    n = states.shape[0]
    out = {"batch": n}
    for mode, ws in (("auto", "auto"), ("cold", None)):
        sol, ms = timed(lambda: mpc.value(states, warm_start=ws))
        out[f"{mode}_ms_per_state"] = ms / n
        out[f"{mode}_converged"] = sum(s == "converged" for s in sol.status)
        out[f"{mode}_iterations_median"] = float(np.median(sol.iterations))
    th = theta_vector(mpc.theta)
    sols, ms = timed(lambda: [peer.solve(s.numpy(), th) for s in states])
    out["ipopt_cold_ms_per_state"] = ms / n
    out["ipopt_cold_converged"] = sum(s.success for s in sols)
    return out


def profile_warm_solves(mpc, env, n: int, path: str) -> dict:
    """pyinstrument over the policy's next n warm solves (the closed loop goes on; one solve
    alone is ~100 samples); text report to ``path``."""
    try:
        from pyinstrument import Profiler
    except ImportError:
        return {"note": "pyinstrument not installed"}
    prof = Profiler(interval=0.0005)
    its = []
    for _ in range(n):
        s = env.state
        prof.start()
        sol = mpc.value(s)
        prof.stop()
        its.append(sol.iterations)
        _, _, terminated, truncated, _ = env.step(sol.action.detach().numpy())
        if terminated or truncated:
            break
    with open(path, "w") as fh:
        fh.write(prof.output_text(unicode=False, color=False, show_all=False))
    return {"file": path, "solves": len(its), "iterations": its}


# ---------------------------------------------------------------------------- summary
def summarise(records, model_check, batch, profile, args) -> dict:
    warm = [r for r in records if r["t"] > 0]  # step 0 has no previous solve: it is a cold one
    col = lambda rows, *keys: [_get(r, keys) for r in rows]  # noqa: E731
    out = {
        "steps": len(records),
        "statuses": {
            "ours_warm": _count(col(warm, "warm", "status")), "ours_cold": _count(col(records, "cold", "status")),
            "ours_td_Q": _count(col(records, "td", "Q", "status")),
            "ours_td_V_next": _count(col(records, "td", "V_next", "status")),
            "ipopt_warm": _count(col(warm, "ipopt_warm", "status")),
            "ipopt_cold": _count(col(records, "ipopt_cold", "status")),
            "ipopt_td_Q": _count(col(records, "ipopt_td", "Q", "status")),
            "ipopt_td_V_next": _count(col(records, "ipopt_td", "V_next", "status")),
        },
        "solve_warm_ms": stats(col(warm, "warm", "ms")),
        "solve_cold_ms": stats(col(records, "cold", "ms")),
        "sqp_iterations_warm": stats(col(warm, "warm", "iterations")),
        "sqp_iterations_cold": stats(col(records, "cold", "iterations")),
        "qp_solves_warm": stats(col(warm, "warm", "qp_solves")),
        "linearise_ms": stats(col(warm, "warm", "linearise_ms")),
        "qp_ms": stats(col(warm, "warm", "qp_ms")),
        "globalise_ms": stats(col(warm, "warm", "globalise_ms")),
        "untimed_ms": stats(col(warm, "warm", "untimed_ms")),
        "grad_ms": stats(col(records, "grad_ms")),
        "td_step_ms": stats(col(records, "td", "ms")),
        "td_update_ms": stats(col(records, "td", "update_ms")),
        "ipopt_warm_ms": stats(col(warm, "ipopt_warm", "ms")),
        "ipopt_cold_ms": stats(col(records, "ipopt_cold", "ms")),
        "ipopt_iterations_warm": stats(col(warm, "ipopt_warm", "iterations")),
        "ipopt_iterations_cold": stats(col(records, "ipopt_cold", "iterations")),
        "ipopt_td_step_ms": stats(col(records, "ipopt_td", "ms")),
        "cpu_ms": {  # process CPU time of the same calls (less inflated by other load on the machine)
            "solve_warm": stats(col(warm, "warm", "cpu_ms")), "solve_cold": stats(col(records, "cold", "cpu_ms")),
            "td_step": stats(col(records, "td", "cpu_ms")), "ipopt_warm": stats(col(warm, "ipopt_warm", "cpu_ms")),
            "ipopt_cold": stats(col(records, "ipopt_cold", "cpu_ms")),
            "ipopt_td_step": stats(col(records, "ipopt_td", "cpu_ms")),
        },
        "action_max_abs_diff_vs_ipopt": stats(col(records, "action_max_abs_diff_vs_ipopt")),
        "collisions": sum(r["collision"] for r in records),
    }
    checks = [r.get("sensitivity_check") for r in records if r.get("sensitivity_check")]
    rel = [c["rel_diff"] for c in checks if c["rel_diff"] is not None]
    out["action_sensitivity_vs_ipopt_fd"] = {
        "rel_diff": stats(rel), "max_abs_diff_where_fd_zero": max(
            (c["abs_diff"] for c in checks if c["rel_diff"] is None), default=None),
        "checked_steps": len(checks),
        "note": "d action/d theta_h: autograd through Solution.action vs central differences (h 1e-5) of "
                "IPOPT re-solves; rel_diff where |J_fd| > 1e-6, else the abs diff",
    }
    sens = col(records, "sensitivity_ms")
    out["sensitivity_ms_median"] = med(sens)
    if out["sensitivity_ms_median"] is None:
        out["sensitivity_note"] = "Solution.states carries no autograd (requires_grad False): not measured"
    else:
        out["sensitivity_note"] = "autograd.grad(sol.states.sum(), learnable theta): first backward of a fresh solve"
    for key in ("solve_warm_ms", "solve_cold_ms", "sqp_iterations_warm", "linearise_ms", "qp_ms", "grad_ms",
                "td_step_ms", "ipopt_warm_ms", "ipopt_cold_ms", "ipopt_iterations_warm", "ipopt_td_step_ms"):
        out[f"{key}_median"] = None if out[key] is None else out[key]["median"]
    out["sqp_iterations_median"] = out["sqp_iterations_warm_median"]
    out["ipopt_iterations_median"] = out["ipopt_iterations_warm_median"]
    cpu = out["cpu_ms"]
    out["ratios"] = {
        "ipopt_warm_over_ours_warm": ratio(out["ipopt_warm_ms_median"], out["solve_warm_ms_median"]),
        "ipopt_cold_over_ours_cold": ratio(out["ipopt_cold_ms_median"], out["solve_cold_ms_median"]),
        "ipopt_td_over_ours_td": ratio(out["ipopt_td_step_ms_median"], out["td_step_ms_median"]),
        "cpu_ipopt_warm_over_ours_warm": ratio(med_of(cpu["ipopt_warm"]), med_of(cpu["solve_warm"])),
        "cpu_ipopt_cold_over_ours_cold": ratio(med_of(cpu["ipopt_cold"]), med_of(cpu["solve_cold"])),
        "cpu_ipopt_td_over_ours_td": ratio(med_of(cpu["ipopt_td_step"]), med_of(cpu["td_step"])),
        "ours_warm_ms_per_sqp_iteration": ratio(out["solve_warm_ms_median"], out["sqp_iterations_warm_median"]),
        "ipopt_warm_ms_per_iteration": ratio(out["ipopt_warm_ms_median"], out["ipopt_iterations_warm_median"]),
    }
    out["value_rel_diff_vs_ipopt"] = value_diffs(records)
    out["grad_rel_diff_vs_ipopt"] = grad_diffs(records)
    out["batched"] = batch
    out["profile"] = profile
    out["model_check"] = model_check
    out["settings"] = {"steps": args.steps, "seed": args.seed, "lr": args.lr, "learn": args.learn,
                       "experiment": args.experiment, "ipopt_tol": args.ipopt_tol,
                       "ipopt_warm_mu_init": args.ipopt_warm_mu}
    out["machine"] = machine()
    return out


def med_of(s: dict | None) -> float | None:
    return None if s is None else s["median"]


def _get(r, keys):
    for k in keys:
        if r is None:
            return None
        r = r.get(k)
    return r


def _count(values) -> dict:
    out: dict = {}
    for v in values:
        out[str(v)] = out.get(str(v), 0) + 1
    return out


def value_diffs(records) -> dict:
    out = {}
    every = []
    for kind in ("V_warm", "V_cold", "Q", "V_next"):
        rows = [r["compare"][kind] for r in records if r["compare"].get(kind) is not None]
        every += rows
        out[kind] = _diff_summary(rows, len(records))
    out["all"] = _diff_summary(every, 4 * len(records))
    out["note"] = ("|V - V_ipopt| / |V| where both converged; differ_gt_1e-6: different local optima (or "
                   "saddle points), split by which solver found the lower value; *_saddle: of those, the points "
                   "whose reduced Hessian has a negative eigenvalue (V solves only)")
    return out


def _diff_summary(rows, total) -> dict:
    v = np.asarray([e["rel_diff"] for e in rows], dtype=float)
    far = [e for e in rows if e["rel_diff"] > SAME_OPTIMUM]
    out = {
        "median": float(np.median(v)) if v.size else None, "max": float(v.max()) if v.size else None,
        "both_converged": int(v.size), "pairs": total, "differ_gt_1e-6": len(far),
        "differ_ours_higher": sum(e["ours_higher"] for e in far),
    }
    if any("ours_min_eig" in e for e in far):
        out["differ_ours_saddle"] = sum(e.get("ours_min_eig", 1.0) < 0 for e in far)
        out["differ_ipopt_saddle"] = sum(e.get("ipopt_min_eig", 1.0) < 0 for e in far)
    return out


def grad_diffs(records) -> dict:
    out = {}
    for kind in ("V_warm", "Q", "V_next"):
        vals = [r["compare"][kind]["grad_rel_diff"] for r in records
                if r["compare"].get(kind) and "grad_rel_diff" in r["compare"][kind]]
        v = np.asarray(vals, dtype=float)
        out[kind] = {"median": float(np.median(v)) if v.size else None, "max": float(v.max()) if v.size else None,
                     "n": int(v.size)}
    out["note"] = "||grad_ours - grad_ipopt|| / ||grad_ipopt|| over all of theta, where the values agree to 1e-6"
    return out


def machine() -> dict:
    import casadi
    import cvxpy
    import piqp

    return {
        "platform": platform.platform(), "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(), "python": platform.python_version(), "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(), "casadi": casadi.__version__, "numpy": np.__version__,
        "cvxpy": cvxpy.__version__, "piqp": getattr(piqp, "__version__", "?"),
        "load_average_at_end": list(os.getloadavg()),
    }


def code_fingerprint() -> dict:
    """HEAD and a hash of the MPC/vessel sources as benchmarked (the tree may be dirty)."""
    import hashlib
    import subprocess

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    files = ["torchship/mpc/controller.py", "torchship/mpc/policy.py", "torchship/mpc/warmstart.py",
             "torchship/mpc/solution.py", "torchship/mpc/sqp.py", "torchship/mpc/sqp_problem.py",
             "torchship/mpc/subproblem.py", "torchship/mpc/parameters.py", "torchship/mpc/tree.py",
             "torchship/vessel/model.py"]
    h = hashlib.sha256()
    for f in files:
        with open(os.path.join(root, f), "rb") as fh:
            h.update(fh.read())
    git = lambda *a: subprocess.run(["git", *a], cwd=root, capture_output=True, text=True).stdout.strip()  # noqa: E731
    status = subprocess.run(["git", "status", "--short", "torchship"], cwd=root, capture_output=True, text=True)
    return {"head": git("rev-parse", "--short", "HEAD"), "dirty": [ln for ln in status.stdout.splitlines() if ln],
            "sources_sha256": h.hexdigest()[:16]}


# ---------------------------------------------------------------------------- main
def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", metavar="FILE", default=None, help="also write the JSON here")
    ap.add_argument("--steps", type=int, default=40, help="closed-loop steps K")
    ap.add_argument("--batch", type=int, default=64, help="states of the batched figure (0: skip it)")
    ap.add_argument("--seed", type=int, default=0, help="mission seed (current, wind)")
    ap.add_argument("--lr", type=float, default=1e-5, help="SGD step of the TD update")
    ap.add_argument("--learn", nargs="+", default=["theta_h"], choices=ts.MPCParameters.PARTS,
                    help="theta parts the TD step updates (gradients are checked on all of theta)")
    ap.add_argument("--ipopt-tol", type=float, default=1e-10)
    ap.add_argument("--ipopt-max-iter", type=int, default=1000)
    ap.add_argument("--ipopt-warm-mu", type=float, default=1e-8, help="IPOPT mu_init of the warm starts")
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    ap.add_argument("--profile", metavar="FILE", default=None, help="pyinstrument warm solves into FILE")
    ap.add_argument("--profile-solves", type=int, default=10, help="warm solves to profile (after the K steps)")
    ap.add_argument("--sens-every", type=int, default=3,
                    help="check d action/d theta_h against IPOPT finite differences every n steps (0: off)")
    ap.add_argument("--records", metavar="FILE", default=None, help="write the per-step records here")
    ap.add_argument("--experiment", action="store_true", help="the experiment's MPC (torchship-train's defaults)")
    args = ap.parse_args(argv)

    warnings.simplefilter("ignore", ts.MPCSolveWarning)  # failures are counted in "statuses"
    if args.threads:
        torch.set_num_threads(args.threads)
    load_start = list(os.getloadavg())
    code = code_fingerprint()  # now: the sources this process imports
    mission, policy, others, peer, learn = build(args)
    model_check = verify_model(policy.vessel, policy.dt)
    ip_td_last = warm_up(mission, [policy, others["cold"], others["td"], others["batch"]], peer)
    records, env = closed_loop(args, mission, policy, others, peer, learn, ip_td_last)
    profile = profile_warm_solves(policy, env, args.profile_solves, args.profile) if args.profile else None
    batch = None
    if args.batch > 0:
        visited = [torch.as_tensor(r["state"], dtype=torch.float64) for r in records]
        batch = batched(others["batch"], peer, batch_states(visited, args.batch, args.seed))
    out = summarise(records, model_check, batch, profile, args)
    out["machine"]["load_average_at_start"] = load_start
    out["code"] = code
    emit_json(out, args.json)
    if args.records:
        with open(args.records, "w") as fh:
            json.dump(records, fh, indent=1)
    return out


if __name__ == "__main__":
    main()
