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

from torchship.environment import Mission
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
from trainers.config import Config, ConfigError, dump_config, validate_config
from trainers.evaluation import EvaluationPool, evaluate, warm_up_solver
from trainers.records import MissionRecord
from trainers.report import make_summary
from trainers.run_folder import Checkpointer, RunFolder, atomic_write_text, json_text, resume_config
from trainers.trainer import Trainer

__all__ = [
    "run_experiment", "plot_run", "PAPER_MISSIONS", "plot_training_figures", "solver_kernels_cached",
    # at home in trainers.run_folder, trainers.callbacks, trainers.evaluation and trainers.report
    "RunFolder", "atomic_write_text", "resume_config", "ProgressBar", "EvaluationProgress", "TensorBoardLogger",
    "current_rss_mb", "evaluate", "EvaluationPool", "make_summary",
]

PAPER_MISSIONS = (1, 3, 5, 7)  # the missions the paper's figures show


# ---------------------------------------------------------------------- figures
def plot_run(root: str | Path, only: Sequence[str] | None = None, skip: Sequence[str] = ()) -> list[Path]:
    """Draw the paper's figures (a)-(f) from a run folder's files into ``figures/``: those named
    in ``only`` (None: all), except those named in ``skip``.

    matplotlib is imported here, not with the module: a run draws its figures in an evaluation
    worker, so its main process never loads it."""
    from torchship import plotting

    names = plotting.FIGURE_NAMES if only is None else only
    folder = RunFolder(root)
    missions = json.loads((folder.metrics / "missions.json").read_text())
    if not missions:
        raise ValueError(f"{root}: no completed training mission to plot")
    arrays = [folder.read_mission_arrays(i) for i in range(1, len(missions) + 1)]
    ev_path = folder.metrics / "evaluation.json"
    evaluation = json.loads(ev_path.read_text()) if ev_path.exists() else None
    theta0 = resume_config(folder.root).theta.theta_h
    return plotting.plot_experiment(missions, arrays, folder.figures, evaluation=evaluation,
                                    theta_h_initial=theta0, shown=PAPER_MISSIONS,
                                    only=[n for n in names if n not in skip])


def plot_training_figures(root: str | Path) -> list[Path]:
    """Figures (a)-(e), which need no evaluation: drawn while the evaluation runs."""
    from torchship import plotting

    return plot_run(root, only=plotting.TRAINING_FIGURES)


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


def run_experiment(config: Config | Mapping[str, Any], out: str | Path, *, resume: bool = False,
                   progress: bool = True, figures: bool = True, redo_evaluation: bool = False,
                   log: Callable[[str], None] | None = None, worker_start: str = "spawn") -> dict[str, Any]:
    """Train on the configured missions, evaluate, write everything into ``out``; returns the
    summary.  ``config``: a :class:`~trainers.config.Config` or a table over the defaults
    (checked either way).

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
    n = cfg.missions
    state = None
    if resume:
        state = _resume_point(cfg, folder, log)
        done = _missions_done(state)
        if done == n and folder.summary.exists() and not redo_evaluation:
            _say(log, f"{out}: the run is complete ({n} of {n} training missions, evaluated); nothing to do "
                      "(--redo-evaluation evaluates again, --missions N > {n} trains on)".replace("{n}", str(n)))
            return json.loads(folder.summary.read_text())
        _say(log, f"resuming {out}: " + (f"training mission {done + 1} of {n} ({done} done), then the evaluation"
                                         if done < n else f"all {n} training missions done: the evaluation only"))
    elif folder.config.exists():
        raise ConfigError(f"{out} already holds a run (config.yaml); use --resume {out} or another --out")
    _open_folder(folder, cfg)
    experiment = _Experiment(cfg, folder, state, progress=progress, log=log, worker_start=worker_start)
    try:
        summary = experiment.run(figures, t_start)
        if figures:
            _draw_figures(folder, experiment.drawn, n, experiment.pool)
    finally:
        experiment.close()
    return summary


def _resume_point(cfg: Config, folder: RunFolder, log: Callable[[str], None] | None) -> dict[str, Any] | None:
    """The checkpoint a resumed run continues from (None: from the start), checked against the
    configuration given: the folder's own, but for more ``missions``."""
    state = folder.readable_checkpoint(log)
    if state is not None:
        saved = validate_config(state["config"])
        if saved.model_dump(exclude={"missions"}) != cfg.model_dump(exclude={"missions"}):
            raise ConfigError(f"{folder.root}: the configuration differs from the one the run was started with "
                              "(only 'missions' may change on --resume)")
        if cfg.missions < len(state["records"]):
            raise ConfigError(f"missions = {cfg.missions}: must be >= the {len(state['records'])} missions "
                              "already run")
    return state


def _missions_done(state: Mapping[str, Any] | None) -> int:
    return len(state["records"]) if state else 0


def _open_folder(folder: RunFolder, cfg: Config) -> None:
    """The folder with the run's configuration and without a summary: a summary means
    "finished", which a run being extended or evaluated again is not."""
    folder.root.mkdir(parents=True, exist_ok=True)
    atomic_write_text(folder.config, dump_config(cfg))
    if folder.summary.exists():
        folder.summary.unlink()


def _theta(trainer: Trainer) -> dict[str, Any]:
    """A copy of the learning MPC's theta now (the trainer's own moves on)."""
    return {k: v.detach().clone() for k, v in trainer.mpc.theta.state_dict().items()}


def _signal_of(stop: KeyboardInterrupt) -> int:
    """The signal behind an interruption (a plain KeyboardInterrupt: Ctrl-C), now handled."""
    interrupt.clear()
    return stop.signum if isinstance(stop, interrupt.Interrupted) else signal.SIGINT


class _Experiment:
    """One invocation of a run after its folder is set up: its objects, which phase it is in
    (for an interruption's message), and the steps train, evaluate, write the results."""

    def __init__(self, cfg: Config, folder: RunFolder, state: Mapping[str, Any] | None, *,
                 progress: bool, log: Callable[[str], None] | None, worker_start: str) -> None:
        self.cfg, self.folder, self.state = cfg, folder, state
        self.progress, self.log, self.worker_start = progress, log, worker_start
        self.phase = "starting"
        # set by _start
        self.trainer: Trainer | None = None
        self.eval_missions: list[Mission] = []
        self.theta_initial: dict[str, Any] = {}
        self.pool: EvaluationPool | None = None
        self.bar: ProgressBar | None = None
        self.tb: TensorBoardLogger | None = None
        self.memory: MemoryMonitor | None = None
        self.checkpointer: Checkpointer | None = None
        self.drawn: list[Path] = []  # figures drawn while the evaluation runs

    def run(self, figures: bool, t_start: float) -> dict[str, Any]:
        """Train, evaluate, write the evaluation and the summary; returns the summary."""
        try:
            self._start()
            self.phase = "training"
            train_time = self._train()
            self.phase = "evaluation"
            t_eval = time.perf_counter()
            ev_initial, ev_final = self._evaluate(figures)
            eval_time = time.perf_counter() - t_eval
            self.phase = "results"
            return self._write_results(ev_initial, ev_final, {"train_s": train_time, "eval_s": eval_time,
                                                              "this_invocation_s": time.perf_counter() - t_start})
        except (KeyboardInterrupt, SystemError) as err:
            stop = err if isinstance(err, KeyboardInterrupt) else interrupt.behind(err)
            if stop is None:
                raise
            done = self.trainer.next_mission if self.trainer is not None else _missions_done(self.state)
            raise interrupt.RunInterrupted(_signal_of(stop), self.folder.root, self._what(), done,
                                           self.cfg.missions) from None
        finally:
            if self.tb is not None:
                self.tb.close()

    def close(self) -> None:
        """End the evaluation's workers (after the last figure, which one of them draws)."""
        if self.pool is not None:
            self.pool.close()

    def _what(self) -> str:
        if self.trainer is None:
            return "the start of the run"
        if not self.trainer.done:
            return f"training mission {self.trainer.next_mission + 1} of {self.cfg.missions}"
        return "the evaluation" if self.phase == "evaluation" else "writing the results"

    def _start(self) -> None:
        """The trainer with its callbacks (and the checkpoint's state when resuming), and the
        initial theta's evaluation started beside it."""
        cfg, state = self.cfg, self.state
        if not solver_kernels_cached():
            _say(self.log, "compiling the solver's kernels (first run only) ...")
        self.trainer, self.eval_missions = build_trainer(cfg)
        self.theta_initial = _theta(self.trainer)
        self.pool = self._start_pool()
        self.bar = ProgressBar(cfg.missions, enabled=self.progress)
        # TensorBoard numbers every step of every rollout (a paired mission's theta- rollout too)
        steps_done = sum(len(r["steps"]) + (r["paired"]["steps"] if r.get("paired") else 0)
                         for r in state["records"]) if state else 0
        self.tb = TensorBoardLogger(self.folder.tb, steps_done)
        self.memory = MemoryMonitor(state.get("rss_mb_after_mission") if state else None)
        elapsed = float(state["train_wall_time"]) if state else 0.0
        self.checkpointer = Checkpointer(self.folder, cfg, elapsed, self.memory)
        self.trainer.callbacks = [self.bar, self.tb, self.checkpointer] + ([self.pool] if self.pool is not None else [])
        if state is not None:
            self.trainer.load_state_dict(state)

    def _start_pool(self) -> EvaluationPool | None:
        """The evaluation's worker pool with the initial theta's missions queued, one fewer in
        flight than workers while the training holds a core; None for a serial evaluation."""
        workers, missions = self.cfg.evaluation.workers, self.eval_missions
        if workers <= 1 or not missions:
            return None
        if self.worker_start == "fork":
            # forked workers inherit this process's compiled solver: compile it first, and
            # fork before any thread of this run (progress bar, TensorBoard writer) starts
            warm_up_solver(self.cfg, missions[0])
        pool = EvaluationPool(self.cfg, missions, min(workers, 2 * len(missions)), start_method=self.worker_start)
        pool.add("initial", self.theta_initial)
        pool.pump(pool.workers - 1)
        return pool

    def _train(self) -> float:
        """The training missions still to run; returns the training's wall time (s) over all
        invocations."""
        try:
            self.trainer.train()
        finally:
            self.bar.close()
        if not self.trainer.records:
            raise RuntimeError("no training mission was run")
        self.folder.write_metrics(self.trainer.records)  # also when resuming a finished run
        return self.checkpointer.elapsed()

    def _evaluate(self, figures: bool) -> list[list[MissionRecord]]:
        """The initial and the learned theta on the evaluation missions (in the pool, the
        training figures drawn meanwhile, or one after the other)."""
        trainer, theta_final = self.trainer, _theta(self.trainer)
        steps = [r.num_steps for r in trainer.records]
        if self.pool is None:
            return evaluate(self.cfg, trainer, self.eval_missions, {"initial": self.theta_initial, "final": theta_final},
                            workers=self.cfg.evaluation.workers, progress=self.progress,
                            steps_per_mission=steps)
        pool = self.pool
        pool.pump(0)  # collect the initial theta's finished missions: their times order the rest
        pool.add("final", theta_final, longest_first_by="initial")
        # the training figures first, in a worker: the other one starts the learned theta's
        # missions, and this process (which trains) never loads matplotlib
        drawing = pool.call(plot_training_figures, self.folder.root) if figures else None
        pool.pump(pool.pending)  # every mission to the workers
        results = pool.results(["initial", "final"], progress=self.progress, steps_per_mission=steps)
        if drawing is not None:
            self.drawn = drawing.result()
        return results

    def _write_results(self, ev_initial: Sequence[MissionRecord], ev_final: Sequence[MissionRecord],
                       wall: dict[str, Any]) -> dict[str, Any]:
        """The evaluation's files and the summary, all or none; returns the summary."""
        trainer = self.trainer
        with interrupt.deferred():
            self.tb.log_evaluation("initial", ev_initial)
            self.tb.log_evaluation("final", ev_final)
            self.folder.write_evaluation(ev_initial, ev_final)
            wall["train_per_mission_s"] = [r.wall_time for r in trainer.records]
            summary = make_summary(self.cfg, trainer.records, ev_initial, ev_final, trainer.update.counts, wall,
                                   self.theta_initial)
            # machine measurements, like wall_time (not part of the reproducible results)
            summary["resources"] = {"rss_mb_after_mission": self.memory.after_mission,
                                    "rss_mb_after_evaluation": current_rss_mb(),
                                    "peak_rss_mb_main_process": peak_rss_mb(),
                                    "evaluation_workers": self.cfg.evaluation.workers}
            atomic_write_text(self.folder.summary, json_text(summary))
        return summary


def _draw_figures(folder: RunFolder, done_already: Sequence[Path], missions: int,
                  pool: EvaluationPool | None) -> None:
    """The figures not drawn during the evaluation (in a worker of ``pool`` when there is
    one); a Ctrl-C here leaves complete results."""
    skip = [p.name for p in done_already]
    try:
        if pool is not None:
            pool.call(plot_run, folder.root, None, skip).result()
        else:
            plot_run(folder.root, skip=skip)
    except KeyboardInterrupt as err:
        raise interrupt.RunInterrupted(_signal_of(err), folder.root, "drawing the figures", missions, missions,
                                       hint=f"the results are complete; torchship-plot {folder.root} draws the "
                                            "figures") from None
