"""Command-line entry points: ``torchship-train`` (also ``python -m trainers``) and ``torchship-plot``.

``torchship-train`` runs the paper's experiment from its embedded default configuration
(``--print-config`` shows every value): Q-learning of the scenario-tree RMPC's tightening over
7 missions of ``Mission.paper(seed_i)``, then an evaluation of the initial and the learned
theta on separate missions, into a run folder (see :mod:`trainers.run`).

Examples::

    torchship-train --out runs/paper                 # the paper's experiment
    torchship-train --print-config > my.yaml         # every default, editable
    torchship-train --config my.yaml --seed 3 --missions 2 --out runs/try
    torchship-train --resume runs/paper              # continue after an interruption
    torchship-plot runs/paper                        # redraw the figures
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Sequence

from trainers.config import ConfigError, deep_merge, dump_config, load_config, validate_config


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="torchship-train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path, help="configuration file (.toml, .yaml or .yml) over the defaults")
    p.add_argument("--print-config", action="store_true", help="print the full configuration (YAML) and exit")
    p.add_argument("--seed", type=int, help="seed of the missions (current, wind) and the exploration")
    p.add_argument("--missions", type=int, help="number of training missions")
    p.add_argument("--out", type=Path, default=Path("runs/paper"), help="run folder (default: runs/paper)")
    p.add_argument("--resume", type=Path, metavar="DIR", help="continue the run in DIR from its last checkpoint")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        overrides = {k: v for k, v in (("seed", args.seed), ("missions", args.missions)) if v is not None}
        if args.resume is not None:
            from trainers.run import resume_config

            if args.config is not None or args.seed is not None:
                raise ConfigError("--resume takes the run's own configuration: --config and --seed cannot change it")
            cfg = validate_config(deep_merge(resume_config(args.resume), overrides))
            out = args.resume
        else:
            base = load_config(args.config) if args.config is not None else validate_config()
            cfg = validate_config(deep_merge(base, overrides))
            out = args.out
        if args.print_config:
            sys.stdout.write(dump_config(cfg))
            return 0
        from trainers.run import run_experiment

        summary = run_experiment(cfg, out, resume=args.resume is not None, progress=not args.no_progress)
    except ConfigError as err:
        print(f"torchship-train: error: {err}", file=sys.stderr)
        return 2
    keys = ("mission_costs", "improvement_paper", "eval_cost_initial_mean", "eval_cost_final_mean",
            "improvement_eval", "solves_per_step", "solve_failures", "collisions", "min_clearance", "theta_h_final")
    print(json.dumps({k: summary[k] for k in keys}, indent=2))
    print(f"run folder: {out}")
    return 0


def plot_main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="torchship-plot", description="Redraw a run folder's figures into RUN_DIR/figures.")
    p.add_argument("run_dir", type=Path)
    args = p.parse_args(argv)
    from trainers.run import plot_run

    try:
        paths = plot_run(args.run_dir)
    except (FileNotFoundError, ValueError) as err:
        print(f"torchship-plot: error: {err}", file=sys.stderr)
        return 2
    for path in paths:
        print(path)
    return 0
