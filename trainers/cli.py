"""Command-line entry points: ``torchship-train`` (also ``python -m trainers``) and ``torchship-plot``.

``torchship-train --help`` describes the experiment and every option (:func:`description`,
from the default configuration, and :data:`EPILOG`); the run folder it writes is described in
:mod:`trainers.run_folder`.
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

from trainers import interrupt

if TYPE_CHECKING:  # the configuration (pydantic, torch) is imported when a run needs it
    from trainers.config import Config


def description(cfg: Config) -> str:
    """``--help``'s description of the experiment, its numbers from the configuration ``cfg``."""
    n, k = cfg.missions, cfg.evaluation.missions
    return f"""\
Q-learning of a scenario-tree robust MPC on the Cybership II model ship: the paper's
experiment.  By default it learns theta^h (the tightening of the obstacle constraints,
starting conservative) and the terminal cost's weights over {n} training missions (same start,
target and obstacles; a new random current and wind each), then runs the initial and the
learned theta on {k} further missions with learning off, and writes everything into a run
folder (configuration, metrics, checkpoints, TensorBoard logs, figures, summary.json).
The embedded defaults are the paper's setup: --print-config shows every value with what it
means, --config FILE or --set KEY=VALUE changes them."""


EPILOG = """\
examples:
  torchship-train --out runs/paper                 the paper's experiment (minutes on 2 cores)
  torchship-train --config configs/quick.yaml --out runs/quick    a smoke run of about a minute
  torchship-train --print-config > my.yaml         every default with its meaning, editable, for --config
  torchship-train --config my.yaml --seed 3 --missions 2 --out runs/try
  torchship-train --set mpc.horizon=12 --set theta.theta_h=1.0 --out runs/h12
  torchship-train --resume runs/paper              continue after Ctrl-C (from the last mission)
  torchship-plot runs/paper                        redraw the figures

Ctrl-C stops at once; the run folder keeps every completed mission and --resume continues.
Exit codes: 0 done, 1 the run failed (its error.log), 2 bad input, 130 interrupted (Ctrl-C),
143 terminated (SIGTERM)."""

DEFAULT_OUT = Path("runs/paper")


def _parser() -> argparse.ArgumentParser:
    from trainers.config import validate_config

    defaults = validate_config()
    p = argparse.ArgumentParser(prog="torchship-train", description=description(defaults), epilog=EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path, metavar="FILE",
                   help="configuration file (.yaml, .yml or .toml); its values replace the defaults, "
                        "everything it leaves out keeps its default")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="one value over the defaults and --config, by its dotted key, the value read as YAML "
                        "(e.g. --set mpc.horizon=12 --set exploration.sigma=[0.1,0.2,0.2]); repeatable")
    p.add_argument("--print-config", action="store_true",
                   help="print the full configuration (the defaults with --config, --set, --seed, --missions "
                        "applied) as YAML, each key with a comment on what it means, and exit")
    p.add_argument("--seed", type=int, metavar="N",
                   help=f"seed of the missions' currents and winds and of the exploration noise "
                        f"(default {defaults.seed})")
    p.add_argument("--missions", type=int, metavar="N",
                   help=f"number of training missions (default {defaults.missions}; with --resume it may grow)")
    p.add_argument("--out", type=Path, metavar="DIR",
                   help=f"run folder to create (default: {DEFAULT_OUT}); an existing run is never overwritten")
    p.add_argument("--resume", type=Path, metavar="DIR",
                   help="continue the run in DIR (in DIR itself: --out cannot move it) after its last completed "
                        "mission (or evaluate only, if training is done); a finished run is left as it is")
    p.add_argument("--redo-evaluation", action="store_true",
                   help="with --resume on a finished run: evaluate again and rewrite its summary and figures")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def console() -> None:
    """The ``torchship-train`` executable: :func:`main`.  The process ends without the
    interpreter's teardown (torch's alone takes ~1 s; 1.9 s measured after the default run,
    2.5 s after an interrupted training mission on a busy machine): by then everything is
    written, flushed and closed (run folder, TensorBoard events, evaluation workers)."""
    code = main()
    gc.collect()  # finalises the evaluation pool's semaphores (else the resource tracker warns)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def main(argv: Sequence[str] | None = None) -> int:
    """``torchship-train`` with ``argv``; returns the exit code (0, 1: the run failed, 2: bad
    input, 128 + signal: interrupted)."""
    with interrupt.handling():
        try:
            # the parser reads the defaults (importing torch): a Ctrl-C meanwhile is handled too
            return _train(_parser().parse_args(argv))
        except interrupt.RunInterrupted as err:
            print(f"torchship-train: {err}", file=sys.stderr)
            return err.exit_code
        except KeyboardInterrupt as err:  # before the run folder was set up
            code = err.exit_code if isinstance(err, interrupt.Interrupted) else 130
            print("torchship-train: interrupted before the run started; nothing was written", file=sys.stderr)
            return code


def _train(args: argparse.Namespace) -> int:
    if args.redo_evaluation and args.resume is None:
        print("torchship-train: error: --redo-evaluation needs --resume DIR", file=sys.stderr)
        return 2
    from trainers.config import ConfigError, deep_merge, dump_config, load_config, parse_override, validate_config

    try:
        overrides = {k: v for k, v in (("seed", args.seed), ("missions", args.missions)) if v is not None}
        if args.resume is not None:
            from trainers.run_folder import resume_config

            if args.config is not None or args.seed is not None or args.overrides:
                raise ConfigError("--resume takes the run's own configuration: --config, --set and --seed cannot "
                                  "change it")
            if args.out is not None and args.out.resolve() != args.resume.resolve():
                # a resumed run appends to its own metrics and checkpoints: elsewhere it would be half a run
                raise ConfigError(f"--resume continues the run in {args.resume} itself; --out {args.out} cannot "
                                  f"move it (copy the folder to {args.out} and --resume {args.out})")
            cfg = validate_config(deep_merge(resume_config(args.resume), overrides))
            out = args.resume
        else:
            base = load_config(args.config) if args.config is not None else validate_config()
            for text in args.overrides:
                base = deep_merge(base, parse_override(text))
            cfg = validate_config(deep_merge(base, overrides))
            out = args.out if args.out is not None else DEFAULT_OUT
        if args.print_config:
            sys.stdout.write(dump_config(cfg, comments=True))
            return 0
        from trainers.run import run_experiment

        # this process is the run's own: its evaluation workers may be forked copies of it
        # (its solver compiled once for all); elsewhere, fresh interpreters
        start = "fork" if sys.platform.startswith("linux") else "spawn"
        try:
            summary = run_experiment(cfg, out, resume=args.resume is not None, progress=not args.no_progress,
                                     redo_evaluation=args.redo_evaluation, log=lambda m: print(m, file=sys.stderr),
                                     worker_start=start)
        except (ConfigError, interrupt.RunInterrupted):
            raise
        except Exception as err:  # noqa: BLE001 - any failure inside the run: see _failed
            return _failed(err, Path(out))
    except ConfigError as err:
        print(f"torchship-train: error: {err}", file=sys.stderr)
        return 2
    try:
        from trainers.report import result_text

        print(result_text(summary, out, learned=cfg.theta.learn))
    except KeyboardInterrupt as err:  # the run is complete: only its printed summary is cut short
        print(f"\ntorchship-train: interrupted while printing the result; the run in {out} is complete "
              f"(its summary.json)", file=sys.stderr)
        return err.exit_code if isinstance(err, interrupt.Interrupted) else 130
    return 0


def _failed(err: Exception, out: Path) -> int:
    """A run that failed (a plant that diverged, a solver that raised): one line on what and
    how to go on, the traceback into the run folder's ``error.log`` (checkpoints are only ever
    whole, so ``--resume`` continues after the last completed mission)."""
    import traceback

    text = "".join(traceback.format_exception(err))
    where = "the traceback is above"
    if out.is_dir():
        (out / "error.log").write_text(text)
        where = f"its traceback in {out / 'error.log'}"
    else:
        sys.stderr.write(text)
    reason = str(err).splitlines()[0] if str(err) else ""
    print(f"torchship-train: the run failed: {type(err).__name__}: {reason} ({where}); the run folder keeps every "
          f"completed mission: torchship-train --resume {out} continues", file=sys.stderr)
    return 1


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
