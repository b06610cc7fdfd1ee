"""IPOPT on the experiment's NLP in its two CasADi graphs: memory, build time and solve time.

``IpoptNLP(graph="sx")`` writes every stage's RK4 step into one SX expression;
``graph="mx"`` calls the one SX step function per stage from an MX graph.  The same NLP: this
script checks that both reach the same optimum (value, iterations) and measures, each graph in
its own fresh process (resident memory is per process):

* ``rss_mb``: the process's resident memory added by building the NLP and its two IPOPT
  solvers (cold and warm) and solving with them;
* ``first_solve_ms``: the first cold solve, the solver's construction included (what a
  fallback pays the first time);
* ``cold_ms`` / ``warm_ms``: medians of the later cold solves and of the warm solves (from
  the previous state's solution, shifted) at the states of a closed loop of the experiment's
  MPC.

    python scripts/bench_ipopt_graph.py [--steps 20] [--repeats 2] [--out FILE]

Each graph runs ``--repeats`` times, alternating, and the medians over repeats are reported
with the ratios mx / sx; a shared machine moves single timings by tens of percent.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
import warnings

import numpy as np
import torch

from _report import emit_json  # scripts/ is on sys.path when a script runs


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def closed_loop_states(steps: int, seed: int) -> list[list[float]]:
    """The states of ``steps`` steps of the experiment's MPC on ``Mission.paper(seed)``."""
    import torchship as ts
    from trainers.build import build_mpc
    from trainers.config import default_config

    mission = ts.Mission.paper(seed)
    mpc = build_mpc(default_config(), mission)
    env = ts.ShipEnv(mission)
    env.reset(seed=seed)
    states = []
    with torch.no_grad():
        for _ in range(steps):
            states.append(env.state.tolist())
            _, _, terminated, truncated, _ = env.step(mpc.policy(env.state).numpy())
            if terminated or truncated:
                break
    return states


def one_graph(graph: str, states: list[list[float]], seed: int) -> dict:
    """Build and solve in this process; what it added to the resident memory."""
    import torchship as ts
    from torchship.mpc.ipopt import IpoptNLP, theta_vector
    from trainers.build import build_mpc
    from trainers.config import default_config

    warnings.simplefilter("ignore")
    mission = ts.Mission.paper(seed)
    mpc = build_mpc(default_config(), mission)
    theta = theta_vector(mpc.theta)
    before = _rss_mb()
    t0 = time.perf_counter()
    nlp = IpoptNLP(mpc.nlp, mpc.theta.terminal_cost, max_iter=500, graph=graph)
    first = nlp.solve(np.asarray(states[0]), theta)
    first_ms = 1e3 * (time.perf_counter() - t0)
    cold, warm, previous = [], [], first
    for s in states[1:]:
        c = nlp.solve(np.asarray(s), theta)
        w = nlp.solve(np.asarray(s), theta, warm=previous)
        cold.append(c)
        warm.append(w)
        previous = w
    return {
        "graph": graph, "rss_mb": _rss_mb() - before, "first_solve_ms": first_ms,
        "cold_ms": float(np.median([1e3 * c.seconds for c in cold])),
        "warm_ms": float(np.median([1e3 * w.seconds for w in warm])),
        "values": [first.value] + [c.value for c in cold], "warm_values": [w.value for w in warm],
        "iterations": [first.iterations] + [c.iterations for c in cold],
        "success": all(x.success for x in [first, *cold, *warm]),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--out", default=None)
    parser.add_argument("--one", choices=("sx", "mx"), help=argparse.SUPPRESS)  # a child process's graph
    parser.add_argument("--states", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(one_graph(args.one, json.loads(args.states), args.seed)))
        return
    states = closed_loop_states(args.steps, args.seed)
    runs: dict[str, list[dict]] = {"sx": [], "mx": []}
    for _ in range(args.repeats):
        for graph in ("sx", "mx"):
            out = subprocess.run([sys.executable, __file__, "--one", graph, "--states", json.dumps(states),
                                  "--seed", str(args.seed)], capture_output=True, text=True, check=True)
            runs[graph].append(json.loads(out.stdout.strip().splitlines()[-1]))
    keys = ("rss_mb", "first_solve_ms", "cold_ms", "warm_ms")
    medians = {g: {k: float(np.median([r[k] for r in rs])) for k in keys} for g, rs in runs.items()}
    sx, mx = runs["sx"][0], runs["mx"][0]
    emit_json({
        "states": len(states), "repeats": args.repeats, **medians,
        "mx_over_sx": {k: medians["mx"][k] / medians["sx"][k] for k in keys},
        "same_iterations": sx["iterations"] == mx["iterations"],
        "max_rel_value_diff": float(max(abs(a - b) / max(abs(b), 1.0) for a, b in
                                        zip(mx["values"] + mx["warm_values"], sx["values"] + sx["warm_values"]))),
        "all_succeeded": all(r["success"] for rs in runs.values() for r in rs),
    }, args.out)


if __name__ == "__main__":
    main()
