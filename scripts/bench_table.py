"""The markdown table of docs/benchmarks.md ("The MPC against CasADi + IPOPT") from the JSON of
``scripts/bench_mpc.py``: one run with the library theta, one with ``--experiment``.

    python scripts/bench_mpc.py --json lib.json && python scripts/bench_mpc.py --experiment --json exp.json
    python scripts/bench_table.py lib.json exp.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def _med(r: dict, key: str) -> float:
    return float(r[key]["median"])


def _count(statuses: dict, ok: str) -> int:
    return int(statuses.get(ok, 0))


def columns(r: dict) -> dict[str, tuple[str, str]]:
    """Row name -> (ours, IPOPT) cells of one benchmark run."""
    ra, st, val, b = r["ratios"], r["statuses"], r["value_rel_diff_vs_ipopt"]["all"], r["batched"]
    n_warm = int(r["solve_warm_ms"]["n"])
    return {
        "warm V solve, ms": (
            f"**{_med(r, 'solve_warm_ms'):.1f}** ({_med(r, 'sqp_iterations_warm'):.0f} SQP iterations, "
            f"{_med(r, 'qp_solves_warm'):.0f} QPs)",
            f"{_med(r, 'ipopt_warm_ms'):.1f} ({_med(r, 'ipopt_iterations_warm'):.0f} iterations)"),
        "ratio IPOPT / ours, warm (CPU time)": (
            f"**{ra['ipopt_warm_over_ours_warm']:.2f}x** ({ra['cpu_ipopt_warm_over_ours_warm']:.2f}x)", ""),
        "warm solves converged": (
            f"{_count(st['ours_warm'], 'converged')} of {n_warm}", f"{_count(st['ipopt_warm'], 'Solve_Succeeded')}"),
        "of a warm solve: QP, globalisation, linearisation, rest": (
            f"{_med(r, 'qp_ms'):.1f}, {_med(r, 'globalise_ms'):.1f}, {_med(r, 'linearise_ms'):.2f}, "
            f"{_med(r, 'untimed_ms'):.1f}", ""),
        "cold V solve, ms": (
            f"{_med(r, 'solve_cold_ms'):.1f} ({_med(r, 'sqp_iterations_cold'):.0f} iterations)",
            f"{_med(r, 'ipopt_cold_ms'):.1f} ({_med(r, 'ipopt_iterations_cold'):.0f}) "
            f"(**{ra['ipopt_cold_over_ours_cold']:.2f}x**)"),
        "TD step (Q(s, a), V(s+), gradient, SGD), ms": (
            f"**{_med(r, 'td_step_ms'):.1f}**",
            f"{_med(r, 'ipopt_td_step_ms'):.1f} (**{ra['ipopt_td_over_ours_td']:.2f}x**)"),
        "value gradient (envelope), ms": (f"{_med(r, 'grad_ms'):.2f}", ""),
        "d x*/d theta, first backward, ms": (f"{r['sensitivity_ms_median']:.1f}", ""),
        f"\\|V - V_ipopt\\| / \\|V\\|, median over the {val['pairs']} V/Q solves": (f"{val['median']:.1e}", ""),
        "solves where the two reach different local optima (ours higher)": (
            f"{val['differ_gt_1e-6']} of {val['pairs']} ({val['differ_ours_higher']})", ""),
        "\\|grad V - grad V_ipopt\\| / \\|grad V_ipopt\\| at the same optimum, median (warm V)": (
            f"{r['grad_rel_diff_vs_ipopt']['V_warm']['median']:.1e}", ""),
        f"batch of {b['batch']} random cold states, ms per state / converged": (
            f"{b['cold_ms_per_state']:.0f} / {b['cold_converged']} of {b['batch']}",
            f"{b['ipopt_cold_ms_per_state']:.0f} / {b['ipopt_cold_converged']}"),
    }


def table(library: dict, experiment: dict) -> str:
    lib, exp = columns(library), columns(experiment)
    lines = ["| | library theta: ours | CasADi + IPOPT | experiment: ours | CasADi + IPOPT |",
             "|---|---|---|---|---|"]
    for (name, (a, b)), (name_e, (c, d)) in zip(lib.items(), exp.items()):
        lines.append(f"| {name if name == name_e else name + ' / ' + name_e} | {a} | {b} | {c} | {d} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("library", type=Path, help="bench_mpc.py JSON of the library theta")
    ap.add_argument("experiment", type=Path, help="bench_mpc.py JSON of --experiment")
    args = ap.parse_args(argv)
    print(table(json.loads(args.library.read_text()), json.loads(args.experiment.read_text())))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
