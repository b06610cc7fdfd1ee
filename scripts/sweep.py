"""The experiment over seeds x configurations x methods, one run each (on Ray), then the statistics.

Every run is ``torchship-train``'s: ``trainers.run.run_experiment`` (training missions, then the
initial and the learned theta on the same evaluation missions of the run's seed) into
``OUT/<config>/<method>/seed_S``.  A run folder that already holds ``summary.json`` is read,
not re-run; one with checkpoints but no summary (an interrupted sweep) continues from its last
mission, bit-identically.  With Ray (the default) each run is one task of one CPU; its
evaluation runs in the task's process (``evaluation.workers: 1``, forced for every run, also
``--serial``: a run's configuration, and so its summary, is the same either way).

A configuration is ``default`` (the embedded defaults) or a YAML/TOML file (named by its
stem); a method is a set of overrides on it: ``--methods q`` is ``trainer.method=q`` (the
learning method's name), ``--variant NAME KEY=VALUE ...`` any overrides, ``--set KEY=VALUE``
applies to every run.  Without methods or variants each configuration runs as it is
(``default``).

The statistics (``trainers.report``), per (config, method): the mean over the seeds of
``improvement_eval`` (1 - mean J_learned / mean J_initial on the run's evaluation missions),
each seed's, and two paired bootstrap 95 % intervals of that mean: missions resampled within
each seed (the evaluation's uncertainty about these learned thetas), and seeds, then their
missions (adds the spread between training runs; with a handful of seeds a rough interval);
with ``--oracle`` the gap closed (J0 - J_learned) / (J0 - J*) per seed, J* the oracle's best
on the run's missions (``scripts/oracle.py`` on the same configuration: its J(theta_0) must be
the run's, mission by mission, else the gap is not given); collisions, minimum clearance,
failed solves and wall time.  Writes ``OUT/sweep.json`` (also printed), ``OUT/sweep.md`` (the
table, also on stderr), ``OUT/learning_curves.png`` (training J and nominal theta^h per
mission, mean and min-max band over the seeds) and ``OUT/paired_differences.png`` (per seed the
missions' 1 - J_learned / J_initial and the seed's improvement).

    python scripts/sweep.py --out runs/sweep --seeds 0 1 2 3 4 [--configs default configs/x.yaml]
                            [--methods q ...] [--variant NAME KEY=VALUE ...] [--set KEY=VALUE]
                            [--num-cpus 2 | --address ADDR | --serial] [--oracle runs/oracle/oracle.json]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from trainers.config import Config, ConfigError, deep_merge, parse_override, read_config_file, validate_config
from trainers.report import gap_closed, pooled_improvement_ci

from _report import emit_json  # scripts/ is on sys.path when a script runs

ROOT = Path(__file__).resolve().parents[1]
RAY_HINT = ('Ray is not installed: pip install -e ".[sweep]" (or pip install "ray>=2.9"); '
            "--serial runs the sweep without it, one run at a time")


# ---------------------------------------------------------------------- the runs
@dataclass(frozen=True)
class Run:
    """One run of the sweep: a configuration, a method (named overrides) and a seed."""

    config: str
    method: str
    seed: int
    cfg: Config = field(hash=False, compare=False)

    def folder(self, out: Path) -> Path:
        return out / self.config / self.method / f"seed_{self.seed}"


def config_name(spec: str) -> str:
    return "default" if spec == "default" else Path(spec).stem


def plan_runs(configs: Sequence[str], methods: Mapping[str, Sequence[str]], seeds: Sequence[int],
              common: Sequence[str] = ()) -> list[Run]:
    """Every (configuration, method, seed), its configuration validated (an invalid one stops
    the sweep before any run starts).

    Args:
        configs: ``"default"`` or configuration files.
        methods: Method name -> its ``KEY=VALUE`` overrides.
        seeds: The runs' seeds.
        common: ``KEY=VALUE`` overrides of every run (after the method's).
    """
    names = [config_name(c) for c in configs]
    if len(set(names)) != len(names):
        raise ConfigError(f"configurations {list(configs)}: two share the name (file stem) of their folder")
    runs = []
    for spec, name in zip(configs, names):
        try:  # the file over the defaults, as torchship-train --config; the overrides over that
            base = validate_config({} if spec == "default" else read_config_file(spec))
        except ConfigError as err:
            raise ConfigError(f"{spec}: {err}") from None
        for method, overrides in methods.items():
            raw = base
            for text in [*overrides, *common]:
                raw = deep_merge(raw, parse_override(text))
            for seed in seeds:
                # one process per run: its evaluation in it (parallelism comes from the runs)
                cfg = deep_merge(raw, {"seed": seed, "evaluation": {"workers": 1}})
                try:
                    runs.append(Run(name, method, seed, validate_config(cfg)))
                except ConfigError as err:
                    raise ConfigError(f"{name}/{method}: {err}") from None
    return runs


def execute(cfg: Config | Mapping[str, Any], folder: str) -> dict[str, Any]:
    """One run (a Ray task, or a step of the serial loop): ``run_experiment`` into ``folder``,
    its messages into ``folder``.log; returns its wall time and the process's id."""
    import torch

    from trainers.run import run_experiment

    torch.set_num_threads(1)  # one CPU per run: no intra-op threads competing with the other runs
    path = Path(folder)
    path.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    # a run an earlier sweep left half-done continues from its last checkpoint
    resume = (path / "config.yaml").exists()
    with open(path.with_suffix(".log"), "a") as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        run_experiment(cfg, path, resume=resume, progress=False, log=lambda m: print(m, flush=True))
    return {"wall_s": time.perf_counter() - t0, "pid": os.getpid()}


def run_all(runs: Sequence[Run], out: Path, *, serial: bool = False, address: str | None = None,
            num_cpus: int | None = None) -> dict[Run, str | None]:
    """Run those without a ``summary.json``; returns each run's error (None: done)."""
    todo = [r for r in runs if not (r.folder(out) / "summary.json").exists()]
    errors: dict[Run, str | None] = {r: None for r in runs}
    say = lambda m: print(f"sweep: {m}", file=sys.stderr, flush=True)  # noqa: E731
    say(f"{len(runs)} runs, {len(runs) - len(todo)} already done, {len(todo)} to run"
        + (" (serial)" if serial else ""))
    if not todo:
        return errors
    if serial:
        for i, r in enumerate(todo, 1):
            try:
                info = execute(r.cfg, str(r.folder(out)))
                say(f"[{i}/{len(todo)}] {r.config}/{r.method}/seed_{r.seed}: {info['wall_s']:.0f} s")
            except Exception as err:  # noqa: BLE001 - one failed run does not stop the others
                errors[r] = f"{type(err).__name__}: {err}"
                say(f"[{i}/{len(todo)}] {r.config}/{r.method}/seed_{r.seed} failed: {errors[r]}")
        return errors
    try:
        import ray
    except ImportError:
        raise SystemExit(f"sweep: {RAY_HINT}") from None
    if address is None:
        # a local Ray: its workers import this checkout (and this folder's modules) as the driver does
        path = os.pathsep.join([str(ROOT), str(ROOT / "scripts"), *filter(None, [os.environ.get("PYTHONPATH")])])
        # the runs are the sweep's work: at Ray's default worker niceness (15) any other job on
        # the machine takes their cores (measured: a fifth of a core each beside one niced job)
        os.environ.setdefault("RAY_worker_niceness", "0")
        ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False,
                 runtime_env={"env_vars": {"PYTHONPATH": path}})
    else:
        ray.init(address=address, log_to_driver=False)
    task = ray.remote(num_cpus=1, max_retries=0)(execute)
    refs = {task.remote(r.cfg.model_dump(), str(r.folder(out))): r for r in todo}
    done = 0
    try:
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            r = refs[ready[0]]
            done += 1
            try:
                info = ray.get(ready[0])
                say(f"[{done}/{len(todo)}] {r.config}/{r.method}/seed_{r.seed}: {info['wall_s']:.0f} s")
            except Exception as err:  # noqa: BLE001 - one failed run does not stop the others
                errors[r] = f"{type(err).__name__}: {str(err).splitlines()[-1] if str(err) else ''}"
                say(f"[{done}/{len(todo)}] {r.config}/{r.method}/seed_{r.seed} failed: {errors[r]}")
    except KeyboardInterrupt:
        # the runs keep their completed missions; the next sweep continues them
        for ref in refs:
            ray.cancel(ref)
        raise
    finally:
        ray.shutdown()
    return errors


# ---------------------------------------------------------------------- reading the runs
def run_row(summary: Mapping[str, Any], seed: int) -> dict[str, Any]:
    """A run's numbers for the table, from its ``summary.json``."""
    s = summary
    ec, em = s["eval_collisions"], s["eval_min_clearance"]
    wall = s["wall_time"]
    return {
        "seed": seed,
        "improvement_eval": s["improvement_eval"],
        "improvement_eval_median": s.get("improvement_eval_median"),
        "eval_seeds": s["eval_seeds"],
        "eval_cost_initial": s["eval_cost_initial"],
        "eval_cost_final": s["eval_cost_final"],
        "eval_cost_initial_mean": s["eval_cost_initial_mean"],
        "eval_cost_final_mean": s["eval_cost_final_mean"],
        "collisions": {"training": s["collisions"], "eval_initial": ec["initial"], "eval_learned": ec["final"]},
        "min_clearance": {"training": s["min_clearance"], "eval_initial": em["initial"], "eval_learned": em["final"]},
        "failed_solves": {"training": s["solve_failures"], "evaluation": s["eval_solve_failures"]},
        # training accumulates over resumed invocations; the evaluation is the last one's
        "wall_s": wall.get("train_s", 0.0) + wall.get("eval_s", 0.0),
        "mission_costs": s["mission_costs"],
        "theta_h_initial": s["theta_h_initial"],
    }


def theta_h_path(folder: Path, summary: Mapping[str, Any]) -> list[list[list[float]]]:
    """theta^h before training and after each training mission ([missions + 1][scenario][obstacle])."""
    missions = json.loads((folder / "metrics" / "missions.json").read_text())
    return [summary["theta_h_initial"], *(m["theta_end"]["theta_h"] for m in missions)]


def oracle_for(row: Mapping[str, Any], oracles: Sequence[Mapping[str, Any]]) -> dict[str, Any] | None:
    """J0 and J* of the oracle run on this run's evaluation missions, or None: no oracle of
    the seed holds all of them, or its J(theta_0) differs from the run's initial J (another
    configuration).  J* is the best evaluated point's mean over the run's missions, among the
    points without a collision step in them (as the oracle chose, unless it allowed collisions)
    and theta_0 (so J* <= J0)."""
    for o in oracles:
        for entry in o.get("seeds", []):
            if entry["seed"] != row["seed"] or not set(row["eval_seeds"]) <= set(entry["eval_seeds"]):
                continue
            at = [entry["eval_seeds"].index(s) for s in row["eval_seeds"]]
            if [entry["J_0_per_mission"][i] for i in at] != list(row["eval_cost_initial"]):
                continue
            zero = entry["theta_0"]
            eligible = [p for p in entry["points"]
                        if entry.get("collisions_allowed") or {"theta_h": p["theta_h"], "c": p["c"]} == zero
                        or not any(p["collisions_per_mission"][i] for i in at)]
            best = min(eligible, key=lambda p: np.mean([p["J"][i] for i in at]))
            return {"J_0": float(np.mean([entry["J_0_per_mission"][i] for i in at])),
                    "J_star": float(np.mean([best["J"][i] for i in at])),
                    "theta_star": {"theta_h": best["theta_h"], "c": best["c"]}}
    return None


def aggregate(rows: Sequence[Mapping[str, Any]], oracles: Sequence[Mapping[str, Any]] = ()) -> dict[str, Any]:
    """The table's entry of one (config, method) from its runs' rows."""
    imps = [r["improvement_eval"] for r in rows]
    ji = [r["eval_cost_initial"] for r in rows]
    jl = [r["eval_cost_final"] for r in rows]
    same_k = len({len(x) for x in ji}) == 1
    gaps = []
    for r in rows:
        o = oracle_for(r, oracles)
        g = None if o is None else gap_closed(o["J_0"], r["eval_cost_final_mean"], o["J_star"])
        gaps.append({"seed": r["seed"], "gap_closed": g, **(o or {})})
    defined = [g["gap_closed"] for g in gaps if g["gap_closed"] is not None]
    clear = [min(v for v in r["min_clearance"].values() if v is not None) for r in rows]
    return {
        "seeds": [r["seed"] for r in rows],
        "improvement_eval_mean": float(np.mean(imps)),
        "improvement_eval": imps,
        "improvement_eval_median": [r["improvement_eval_median"] for r in rows],
        "ci95_missions": pooled_improvement_ci(ji, jl, resample="missions"),
        "ci95_seeds": pooled_improvement_ci(ji, jl, resample="seeds") if same_k else None,
        "gap_closed_mean": float(np.mean(defined)) if defined else None,
        "gap_closed": gaps,
        "collisions": {k: sum(r["collisions"][k] for r in rows) for k in rows[0]["collisions"]},
        "min_clearance": min(clear),
        "failed_solves": {k: sum(r["failed_solves"][k] for r in rows) for k in rows[0]["failed_solves"]},
        "wall_s_per_run": float(np.mean([r["wall_s"] for r in rows])),
        "wall_s_total": float(sum(r["wall_s"] for r in rows)),
    }


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:+.1f} %"


def _ci(ci: Sequence[float] | None) -> str:
    return "n/a" if ci is None else f"[{100 * ci[0]:+.1f}, {100 * ci[1]:+.1f}] %"


def markdown_table(table: Mapping[str, Mapping[str, Any]]) -> str:
    """The sweep's table: one row per (config, method)."""
    head = ("| config / method | seeds | `improvement_eval`, mean | per seed | 95 % CI, missions | 95 % CI, seeds "
            "| gap closed (mean; per seed) | collisions: training / eval initial / learned | min clearance [m] "
            "| failed solves: training / eval | wall per run [s] |")
    lines = [head, "|" + "---|" * head.count(" |")]
    for name, e in table.items():
        per_gap = ", ".join("n/a" if g["gap_closed"] is None else f"{g['gap_closed']:.2f}" for g in e["gap_closed"])
        gap = "n/a" if e["gap_closed_mean"] is None else f"{e['gap_closed_mean']:.2f}"
        c, f = e["collisions"], e["failed_solves"]
        lines.append(
            f"| {name} | {len(e['seeds'])} | {_pct(e['improvement_eval_mean'])} "
            f"| {', '.join(_pct(x) for x in e['improvement_eval'])} | {_ci(e['ci95_missions'])} "
            f"| {_ci(e['ci95_seeds'])} | {gap} ({per_gap}) "
            f"| {c['training']} / {c['eval_initial']} / {c['eval_learned']} | {e['min_clearance']:.2f} "
            f"| {f['training']} / {f['evaluation']} | {e['wall_s_per_run']:.0f} |")
    return "\n".join(lines)


# ---------------------------------------------------------------------- figures
def plot_learning_curves(curves: Mapping[str, Sequence[Mapping[str, Any]]], path: Path) -> Path:
    """Per (config, method): training J per mission and the nominal scenario's theta^h of each
    obstacle after each mission, the mean over the seeds (line) and their range (band)."""
    from torchship.plotting import new_figure, save_figure

    fig, axes = new_figure(15.0, 4.4, ncols=3)
    for i, (name, runs) in enumerate(curves.items()):
        color = f"C{i}"
        n = min(len(r["mission_costs"]) for r in runs)
        J = np.array([r["mission_costs"][:n] for r in runs])
        x = np.arange(1, n + 1)
        axes[0].plot(x, J.mean(axis=0), "o-", color=color, label=f"{name} ({len(runs)} seeds)")
        axes[0].fill_between(x, J.min(axis=0), J.max(axis=0), color=color, alpha=0.2)
        th = np.array([np.asarray(r["theta_h"], dtype=float)[: n + 1, 0, :] for r in runs])  # [seed, mission, obstacle]
        for j, ax in enumerate(axes[1:]):
            xs = np.arange(0, n + 1)
            ax.plot(xs, th[:, :, j].mean(axis=0), "o-", color=color, label=name)
            ax.fill_between(xs, th[:, :, j].min(axis=0), th[:, :, j].max(axis=0), color=color, alpha=0.2)
    axes[0].set_ylabel("J of the training mission")
    axes[0].set_title("training J: mean over seeds, band min..max", fontsize=10)
    for j, ax in enumerate(axes[1:]):
        ax.set_ylabel(f"theta^h, nominal scenario, obstacle {j + 1}")
        ax.set_title(f"theta^h (obstacle {j + 1}) after each mission (0: initial)", fontsize=10)
    from matplotlib.ticker import MaxNLocator

    for ax in axes:
        ax.set_xlabel("training mission")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.ticklabel_format(axis="y", useOffset=False)
        ax.grid(True, linewidth=0.3, alpha=0.6)
    axes[0].legend(fontsize=8)
    return save_figure(fig, path)


def plot_paired_differences(rows: Mapping[str, Sequence[Mapping[str, Any]]], table: Mapping[str, Mapping[str, Any]],
                            path: Path) -> Path:
    """Per (config, method) and seed: each evaluation mission's 1 - J_learned / J_initial (dots)
    and the seed's ``improvement_eval`` (bar); the line and band are the mean over the seeds and
    its seeds-bootstrap interval."""
    from torchship.plotting import new_figure, save_figure

    fig, ax = new_figure(max(6.0, 1.2 * sum(len(v) for v in rows.values()) + 2), 4.6)
    x0, ticks, labels = 0, [], []
    for i, (name, runs) in enumerate(rows.items()):
        color = f"C{i}"
        xs = x0 + np.arange(len(runs))
        for x, r in zip(xs, runs):
            d = 100 * (1 - np.asarray(r["eval_cost_final"]) / np.asarray(r["eval_cost_initial"]))
            ax.bar([x], [100 * r["improvement_eval"]], color=color, alpha=0.35, width=0.7)
            ax.plot(np.full(d.size, x) + np.linspace(-0.25, 0.25, d.size), d, ".", color=color, markersize=5)
            ticks.append(x)
            labels.append(f"{r['seed']}")
        e = table[name]
        ax.hlines(100 * e["improvement_eval_mean"], xs[0] - 0.4, xs[-1] + 0.4, color=color, linewidth=1.5,
                  label=f"{name}: mean {_pct(e['improvement_eval_mean'])}, seeds CI {_ci(e['ci95_seeds'])}")
        if e["ci95_seeds"] is not None:
            ax.fill_between([xs[0] - 0.4, xs[-1] + 0.4], 100 * e["ci95_seeds"][0], 100 * e["ci95_seeds"][1],
                            color=color, alpha=0.12)
        x0 += len(runs) + 1
    ax.axhline(0, color="0.3", linewidth=0.8)
    ax.set_xticks(ticks, labels)
    ax.set_xlabel("seed (grouped by config / method)")
    ax.set_ylabel("1 - J_learned / J_initial [%]  (> 0: learned cheaper)")
    ax.set_title("per seed: improvement_eval (bar),\neach evaluation mission's paired difference (dots)", fontsize=10)
    ax.grid(True, axis="y", linewidth=0.3, alpha=0.6)
    ax.legend(fontsize=8, loc="best")
    return save_figure(fig, path)


# ---------------------------------------------------------------------- main
def _methods(args: argparse.Namespace) -> dict[str, list[str]]:
    methods: dict[str, list[str]] = {m: [f"trainer.method={m}"] for m in args.methods or []}
    for name, *overrides in args.variant or []:
        if name in methods:
            raise ConfigError(f"--variant {name}: the name is taken")
        methods[name] = overrides
    return methods or {"default": []}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="\n".join(__doc__.splitlines()[-4:]))
    ap.add_argument("--out", type=Path, required=True, metavar="DIR",
                    help="folder of the runs (DIR/<config>/<method>/seed_S), the table and the figures")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4], metavar="S",
                    help="the runs' seeds (default 0 1 2 3 4)")
    ap.add_argument("--configs", nargs="+", default=["default"], metavar="FILE",
                    help="configuration files (YAML/TOML over the defaults) or 'default' (default: default)")
    ap.add_argument("--methods", nargs="+", default=None, metavar="M",
                    help="learning methods: method M runs with trainer.method=M, in folder M")
    ap.add_argument("--variant", nargs="+", action="append", metavar=("NAME", "KEY=VALUE"),
                    help="a method named NAME given by overrides, e.g. --variant lr3 optimizer.lr.theta_h=1e-3 "
                         "(repeatable)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="an override of every run, e.g. --set evaluation.missions=16 (repeatable; a dotted key, "
                         "a YAML value)")
    where = ap.add_mutually_exclusive_group()
    where.add_argument("--serial", action="store_true", help="run in this process, one run after another, no Ray")
    where.add_argument("--address", default=None, metavar="ADDR",
                       help="a Ray cluster's address (its nodes need this checkout installed and OUT on a shared "
                            "file system); default: a local Ray")
    ap.add_argument("--num-cpus", type=int, default=None, metavar="N",
                    help="CPUs of the local Ray, i.e. runs at once (default: all of the machine's)")
    ap.add_argument("--oracle", type=Path, nargs="+", default=[], metavar="FILE",
                    help="oracle.json files of scripts/oracle.py, for the gap closed")
    ap.add_argument("--no-run", action="store_true", help="only read the runs that are done and write the table")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    try:
        runs = plan_runs(args.configs, _methods(args), args.seeds, args.set)
    except ConfigError as err:
        print(f"sweep: error: {err}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    errors = {r: None for r in runs} if args.no_run else run_all(
        runs, args.out, serial=args.serial, address=args.address, num_cpus=args.num_cpus)
    oracles = [json.loads(p.read_text()) for p in args.oracle]
    rows: dict[str, list[dict[str, Any]]] = {}
    curves: dict[str, list[dict[str, Any]]] = {}
    missing = []
    for r in runs:
        folder = r.folder(args.out)
        if not (folder / "summary.json").exists():
            missing.append({"run": str(folder), "error": errors.get(r)})
            continue
        summary = json.loads((folder / "summary.json").read_text())
        name = f"{r.config} / {r.method}"
        rows.setdefault(name, []).append(run_row(summary, r.seed))
        curves.setdefault(name, []).append({"mission_costs": summary["mission_costs"],
                                            "theta_h": theta_h_path(folder, summary)})
    table = {name: aggregate(rs, oracles) for name, rs in rows.items()}
    result: dict[str, Any] = {"out": str(args.out), "table": table, "runs": rows, "missing": missing,
                              "oracle": [str(p) for p in args.oracle], "wall_s": time.perf_counter() - t0}
    if table:
        text = markdown_table(table)
        (args.out / "sweep.md").write_text(text + "\n")
        print(text, file=sys.stderr)
        result["figures"] = [str(plot_learning_curves(curves, args.out / "learning_curves.png")),
                             str(plot_paired_differences(rows, table, args.out / "paired_differences.png"))]
    for m in missing:
        print(f"sweep: no summary in {m['run']}" + (f": {m['error']}" if m["error"] else ""), file=sys.stderr)
    emit_json(result, args.out / "sweep.json")
    return 1 if missing else 0


if __name__ == "__main__":
    sys.exit(main())
