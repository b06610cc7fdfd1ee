"""One experiment from a configuration: train on its missions, evaluate the initial and the
learned theta, write everything into a run folder (:mod:`trainers.run_folder`), draw the
figures.

:func:`run_experiment` is what ``torchship-train`` runs; it puts together the run folder and
its checkpoints, the callbacks (:mod:`trainers.callbacks`), the evaluation
(:mod:`trainers.evaluation`) and the summary (:func:`trainers.report.make_summary`).  The
names those modules now hold are importable from here too, as they were.
"""

from __future__ import annotations

import json
import signal
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from torchship import plotting
from trainers import interrupt
from trainers.build import build_trainer
from trainers.callbacks import (
    EvaluationProgress,
    MemoryMonitor,
    ProgressBar,
    TensorBoardLogger,
    current_rss_mb,
    peak_rss_mb,
)
from trainers.config import ConfigError, dump_config, validate_config
from trainers.evaluation import EvaluationPool, evaluate, warm_up_solver
from trainers.report import make_summary
from trainers.run_folder import Checkpointer, RunFolder, atomic_write_text, json_text, resume_config
from trainers.trainer import Trainer

__all__ = [
    "run_experiment", "plot_run", "PAPER_MISSIONS", "solver_kernels_cached",
    # at home in trainers.run_folder, trainers.callbacks, trainers.evaluation and trainers.report
    "RunFolder", "atomic_write_text", "resume_config", "ProgressBar", "EvaluationProgress", "TensorBoardLogger",
    "current_rss_mb", "evaluate", "EvaluationPool", "make_summary",
]

PAPER_MISSIONS = (1, 3, 5, 7)  # the missions the paper's figures show


# ---------------------------------------------------------------------- figures
#: the figures a run draws from its training missions alone, while its evaluation runs
TRAINING_FIGURES = plotting.FIGURE_NAMES[:5]


def plot_run(root: str | Path, only: Sequence[str] | None = None) -> list[Path]:
    """Draw the paper's figures (a)-(f) (or those named in ``only``) from a run folder's files
    into ``figures/``."""
    folder = RunFolder(root)
    missions = json.loads((folder.metrics / "missions.json").read_text())
    if not missions:
        raise ValueError(f"{root}: no completed training mission to plot")
    arrays = [folder.read_mission_arrays(i) for i in range(1, len(missions) + 1)]
    ev_path = folder.metrics / "evaluation.json"
    evaluation = json.loads(ev_path.read_text()) if ev_path.exists() else None
    theta0 = resume_config(folder.root)["theta"]["theta_h"]
    return plotting.plot_experiment(missions, arrays, folder.figures, evaluation=evaluation,
                                    theta_h_initial=theta0, shown=PAPER_MISSIONS, only=only)

# ---------------------------------------------------------------------- the experiment
def _say(log: Callable[[str], None] | None, message: str) -> None:
    if log is not None:
        log(message)


def solver_kernels_cached() -> bool:
    """Whether numba's cache holds compiled solver kernels (index files ``*.nbi`` where numba
    puts them: ``NUMBA_CACHE_DIR``, else the package's ``__pycache__`` folders).  Without them
    the first solve compiles for several seconds, which the run announces."""
    import numba

    import torchship.mpc

    root = Path(numba.config.CACHE_DIR) if numba.config.CACHE_DIR else Path(torchship.mpc.__file__).parent
    return next(root.rglob("*.nbi"), None) is not None


def run_experiment(config: Mapping[str, Any], out: str | Path, *, resume: bool = False,
                   progress: bool = True, figures: bool = True, redo_evaluation: bool = False,
                   log: Callable[[str], None] | None = None, worker_start: str = "spawn") -> dict[str, Any]:
    """Train on the configured missions, evaluate, write everything into ``out``; returns the
    summary.

    ``resume``: continue ``out``'s run from its latest checkpoint (the configuration given must
    be the folder's, except ``missions``, which may grow).  A finished run (all missions and
    ``summary.json``) is left as it is and its summary returned, unless ``redo_evaluation``.
    ``log`` receives one-line messages (what a resume continues).  ``worker_start``: how the
    evaluation workers start, ``"spawn"`` (fresh interpreters: safe in any host process, e.g. a
    Ray worker) or ``"fork"`` (``torchship-train`` on Linux: copies of this process after its
    solver is compiled, before the run starts any thread; measured ~5 s of start-up saved per
    worker, the results the same bits).  Ctrl-C or SIGTERM raise
    :class:`~trainers.interrupt.RunInterrupted` (checkpoints are only ever complete: see :mod:`trainers.interrupt`).
    """
    t_start = time.perf_counter()
    cfg = validate_config(config)
    folder = RunFolder(out)
    n = cfg["missions"]
    state = None
    if resume:
        state = folder.readable_checkpoint(log)
        if state is not None:
            saved = validate_config(state["config"])
            if {**saved, "missions": 0} != {**cfg, "missions": 0}:
                raise ConfigError(f"{out}: the configuration differs from the one the run was started with "
                                  "(only 'missions' may change on --resume)")
            if n < len(state["records"]):
                raise ConfigError(f"missions = {n}: must be >= the {len(state['records'])} missions already run")
        done = len(state["records"]) if state else 0
        if done == n and folder.summary.exists() and not redo_evaluation:
            _say(log, f"{out}: the run is complete ({n} of {n} training missions, evaluated); nothing to do "
                      "(--redo-evaluation evaluates again, --missions N > {n} trains on)".replace("{n}", str(n)))
            return json.loads(folder.summary.read_text())
        _say(log, f"resuming {out}: " + (f"training mission {done + 1} of {n} ({done} done), then the evaluation"
                                         if done < n else f"all {n} training missions done: the evaluation only"))
    elif folder.config.exists():
        raise ConfigError(f"{out} already holds a run (config.yaml); use --resume {out} or another --out")
    folder.root.mkdir(parents=True, exist_ok=True)
    atomic_write_text(folder.config, dump_config(cfg))
    if folder.summary.exists():  # a summary means "finished": not while the run is extended
        folder.summary.unlink()

    trainer: Trainer | None = None
    pool: EvaluationPool | None = None
    drawn: list[Path] = []  # figures drawn during the evaluation
    phase = "starting"

    def what() -> str:
        if trainer is None:
            return "the start of the run"
        if not trainer.done:
            return f"training mission {trainer.next_mission + 1} of {n}"
        return "the evaluation" if phase == "evaluation" else "writing the results"

    # TensorBoard numbers every step of every rollout (a paired mission's theta- rollout too)
    done_steps = sum(len(r["steps"]) + (r["paired"]["steps"] if r.get("paired") else 0)
                     for r in state["records"]) if state else 0
    elapsed = float(state["train_wall_time"]) if state else 0.0
    bar = None
    tb = None
    try:
        if not solver_kernels_cached():
            _say(log, "compiling the solver's kernels (first run only) ...")
        trainer, eval_missions = build_trainer(cfg)
        theta_initial = {k: v.detach().clone() for k, v in trainer.mpc.theta.state_dict().items()}
        workers = cfg["evaluation"]["workers"]
        if workers > 1 and eval_missions:
            if worker_start == "fork":
                # forked workers inherit this process's compiled solver: compile it first, and
                # fork before any thread of this run (progress bar, TensorBoard writer) starts
                warm_up_solver(cfg, eval_missions[0])
            # the initial theta's evaluation runs beside the training, on the other core(s)
            pool = EvaluationPool(cfg, eval_missions, min(workers, 2 * len(eval_missions)), start_method=worker_start)
            pool.add("initial", theta_initial)
            pool.pump(pool.workers - 1)
        bar = ProgressBar(n, enabled=progress)
        tb = TensorBoardLogger(folder.tb, done_steps)
        memory = MemoryMonitor(state.get("rss_mb_after_mission") if state else None)
        ckpt_cb = Checkpointer(folder, cfg, elapsed, memory)
        trainer.callbacks = [bar, tb, ckpt_cb] + ([pool] if pool is not None else [])
        if state is not None:
            trainer.load_state_dict(state)
        phase = "training"
        try:
            trainer.train()
        finally:
            bar.close()
        train_time = ckpt_cb.elapsed()
        if not trainer.records:
            raise RuntimeError("no training mission was run")
        folder.write_metrics(trainer.records)  # also when resuming a finished run

        phase = "evaluation"
        t_eval = time.perf_counter()
        theta_final = {k: v.detach().clone() for k, v in trainer.mpc.theta.state_dict().items()}
        if pool is not None:
            pool.pump(0)  # collect the initial theta's finished missions: their times order the rest
            pool.add("final", theta_final, longest_first_by="initial")
            pool.pump(pool.pending)  # every mission to the workers: they go on while the figures are drawn
            if figures:
                drawn = plot_run(folder.root, only=TRAINING_FIGURES)
            ev_initial, ev_final = pool.results(["initial", "final"], progress=progress,
                                                steps_per_mission=[r.num_steps for r in trainer.records])
        else:
            ev_initial, ev_final = evaluate(cfg, trainer, eval_missions, {"initial": theta_initial, "final": theta_final},
                                            workers=workers, progress=progress,
                                            steps_per_mission=[r.num_steps for r in trainer.records])
        eval_time = time.perf_counter() - t_eval
        phase = "results"
        with interrupt.deferred():  # the evaluation's files and the summary: all or none
            for name, recs in (("initial", ev_initial), ("final", ev_final)):
                for r in recs:
                    tb.writer.add_scalar(f"eval/J_{name}", r.cost, r.number)
                    folder.write_mission_arrays(r, prefix=f"eval_{name}")
            atomic_write_text(folder.metrics / "evaluation.json", json_text({
                "initial": [{**r.summary(), "mission": r.mission} for r in ev_initial],
                "final": [{**r.summary(), "mission": r.mission} for r in ev_final],
            }))
            wall = {"train_s": train_time, "eval_s": eval_time,
                    "this_invocation_s": time.perf_counter() - t_start,
                    "train_per_mission_s": [r.wall_time for r in trainer.records]}
            summary = make_summary(cfg, trainer.records, ev_initial, ev_final, trainer.update.counts, wall,
                                   theta_initial)
            # machine measurements, like wall_time (not part of the reproducible results)
            summary["resources"] = {"rss_mb_after_mission": memory.after_mission,
                                    "rss_mb_after_evaluation": current_rss_mb(),
                                    "peak_rss_mb_main_process": peak_rss_mb(),
                                    "evaluation_workers": cfg["evaluation"]["workers"]}
            atomic_write_text(folder.summary, json_text(summary))
    except (KeyboardInterrupt, SystemError) as err:
        stop = err if isinstance(err, KeyboardInterrupt) else interrupt.behind(err)
        if stop is None:
            raise
        signum = stop.signum if isinstance(stop, interrupt.Interrupted) else signal.SIGINT
        interrupt.clear()
        done = trainer.next_mission if trainer is not None else (len(state["records"]) if state else 0)
        raise interrupt.RunInterrupted(signum, folder.root, what(), done, n) from None
    finally:
        if pool is not None:
            pool.close()
        if tb is not None:
            tb.close()
    if figures:
        try:
            plot_run(folder.root, only=[f for f in plotting.FIGURE_NAMES if folder.figures / f not in drawn])
        except KeyboardInterrupt as err:
            signum = err.signum if isinstance(err, interrupt.Interrupted) else signal.SIGINT
            interrupt.clear()
            raise interrupt.RunInterrupted(signum, folder.root, "drawing the figures", n, n,
                                           hint=f"the results are complete; torchship-plot {folder.root} draws the figures") from None
    return summary
