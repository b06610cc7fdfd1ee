"""The evaluation: every (theta, mission) pair with learning off, in this process or in a pool
of worker processes.

An evaluation mission is a function of (theta, mission) alone: the worker builds its own
trainer from the configuration, and every mission starts with a cold solve.  So the pool
(:class:`EvaluationPool`) gives the same bits as the serial loop, in any number of
processes and in any order (tested), and the run can start the initial theta's missions
beside its training.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import Future
from typing import Any

import numpy as np
import torch

from torchship.environment import Mission
from trainers.build import build_mpc, build_trainer
from trainers.callbacks import EvaluationProgress
from trainers.config import Config
from trainers.records import MissionRecord, StepRecord
from trainers.trainer import Trainer

__all__ = ["evaluate", "EvaluationPool", "warm_up_solver"]


def evaluate(cfg: Config, trainer: Trainer, missions: Sequence[Mission],
             thetas: Mapping[str, Mapping[str, torch.Tensor]], *, workers: int = 1,
             progress: bool = True, steps_per_mission: Sequence[int] = ()) -> list[list[MissionRecord]]:
    """Each theta of ``thetas`` on every mission, learning off; returns one list per theta.

    Every evaluation mission is a function of (theta, mission) alone (fresh MPC copies, solver
    state reset at its start), so ``workers`` > 1 runs them in that many processes
    (:class:`EvaluationPool`) with the same bits as one after the other (tested).
    """
    jobs = len(thetas) * len(missions)
    if workers <= 1 or jobs <= 1:
        bar = EvaluationProgress(jobs, progress, steps_per_mission=steps_per_mission)
        try:
            return [trainer.evaluate(missions, theta, callbacks=[bar]) for theta in thetas.values()]
        finally:
            bar.close()
    pool = EvaluationPool(cfg, missions, min(workers, jobs))
    try:
        for name, theta in thetas.items():
            pool.add(name, theta)
        return pool.results(list(thetas), progress=progress, steps_per_mission=steps_per_mission)
    finally:
        pool.close()


class EvaluationPool:
    """Evaluation missions in ``workers`` processes, queued per theta and submitted up to a
    limit of missions in flight.  ``start_method``: ``"spawn"`` (fresh interpreters, no state
    of the host process) or ``"fork"`` (copies of it: only from a process that has started no
    thread of its own, as ``torchship-train`` does before its run's threads).

    The run queues the initial theta's missions before training and, as a trainer callback,
    keeps ``workers - 1`` of them in flight while the training holds the other core
    (:meth:`on_step`); the learned theta's join after it, all ``workers`` then busy.  The
    workers never see Ctrl-C (blocked while they start, ignored in them): the main process
    takes it, and :meth:`close` drops the pending missions and ends the workers.
    """

    def __init__(self, cfg: Config, missions: Sequence[Mission], workers: int,
                 start_method: str = "spawn") -> None:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        if start_method not in ("spawn", "fork"):
            raise ValueError(f"start_method must be 'spawn' or 'fork', got {start_method!r}")
        self.cfg, self.missions, self.workers = cfg, [m.to_dict() for m in missions], int(workers)
        ctx = mp.get_context(start_method)
        self._steps = ctx.Queue()  # the workers' step counts, for the progress bar
        self._others = set(mp.active_children())
        self._pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=ctx, initializer=_worker_init,
                                         initargs=(self._steps, os.getpid()))
        self._queued: list[tuple[str, int, dict[str, np.ndarray]]] = []
        self._running: dict[Any, tuple[str, int]] = {}
        self._out: dict[tuple[str, int], MissionRecord] = {}
        self._bar: EvaluationProgress | None = None
        self._early_steps = 0  # steps reported before the bar was shown

    def add(self, name: str, theta: Mapping[str, torch.Tensor], longest_first_by: str | None = None) -> None:
        """Queue ``theta`` on every mission (a copy: the caller's theta may move on).

        ``longest_first_by``: the name of an earlier theta whose finished missions' wall times
        order this one's, longest first (missions not finished there first of all), so the
        last missions to end are short ones and no worker idles long at the end; the results
        are the same (keyed by mission)."""
        plain = {k: v.detach().numpy().copy() for k, v in theta.items()}
        order = list(range(len(self.missions)))
        if longest_first_by is not None:
            took = {i: rec.wall_time for (n, i), rec in self._out.items() if n == longest_first_by}
            order.sort(key=lambda i: -took.get(i, math.inf))
        self._queued += [(name, i, plain) for i in order]

    def pump(self, limit: int | None = None) -> None:
        """Collect finished missions and submit queued ones until ``limit`` (default: all
        workers) are in flight."""
        from concurrent.futures import FIRST_COMPLETED, wait

        if self._running:
            done, _ = wait(list(self._running), timeout=0, return_when=FIRST_COMPLETED)
            self._collect(done)
        self._drain()
        limit = self.workers if limit is None else limit
        if len(self._running) >= limit or not self._queued:
            return
        with _no_sigint():
            while len(self._running) < limit and self._queued:
                name, i, theta = self._queued.pop(0)
                self._running[self._pool.submit(_evaluate_one, self.cfg, theta, self.missions[i])] = (name, i)

    def call(self, fn: Callable[..., Any], *args: Any) -> Future:
        """``fn(*args)`` in a worker, after the missions submitted so far (a module-level
        function: it is pickled by name).  The run draws its figures this way, so that its
        main process never loads matplotlib."""
        with _no_sigint():
            return self._pool.submit(fn, *args)

    @property
    def pending(self) -> int:
        """Missions queued or in flight."""
        return len(self._queued) + len(self._running)

    # as a trainer callback: keep one core for the training
    def on_step(self, trainer: Trainer, rec: StepRecord) -> None:
        self.pump(self.workers - 1)

    def on_mission_end(self, trainer: Trainer, rec: MissionRecord) -> None:
        self.pump(self.workers - 1)

    def results(self, names: Sequence[str], progress: bool = True,
                steps_per_mission: Sequence[int] = ()) -> list[list[MissionRecord]]:
        """Every queued mission's record (waiting for them, all workers busy), per name;
        ``steps_per_mission``: the training missions' steps, for the progress bar's total."""
        from concurrent.futures import FIRST_COMPLETED, wait

        self._drain()
        total = len(names) * len(self.missions)
        label = f"evaluation ({self.workers} processes)"
        self._bar = bar = EvaluationProgress(total, progress, label, steps_per_mission, initial_steps=self._early_steps)
        try:
            for rec in list(self._out.values()):
                bar.mission_done(rec.num_steps)
            self.pump()
            while self._running:
                done, _ = wait(list(self._running), timeout=0.2, return_when=FIRST_COMPLETED)
                self._collect(done)
                self._drain()
                self.pump()
            self._drain()
        finally:
            bar.close()
            self._bar = None
        return [[self._out[name, i] for i in range(len(self.missions))] for name in names]

    def _collect(self, done: Any) -> None:
        for fut in done:
            name, i = self._running.pop(fut)
            rec = MissionRecord.from_dict(fut.result())  # a crashed worker: BrokenProcessPool
            rec.index = i
            self._out[name, i] = rec
            if self._bar is not None:
                self._bar.mission_done(rec.num_steps)

    def _drain(self) -> None:
        import queue

        while True:
            try:
                n = self._steps.get_nowait()
            except queue.Empty:
                return
            if self._bar is not None:
                self._bar.steps(n)
            else:
                self._early_steps += n

    def close(self) -> None:
        """Drop what is pending and end the workers now (SIGTERM) instead of waiting for their
        teardown: every result is in, or the evaluation is abandoned (Ctrl-C, an error)."""
        import multiprocessing as mp

        for fut in self._running:
            fut.cancel()
        self._queued.clear()
        for proc in set(mp.active_children()) - self._others:
            proc.terminate()
        self._pool.shutdown(wait=True, cancel_futures=True)
        self._steps.cancel_join_thread()


@contextlib.contextmanager
def _no_sigint() -> Iterator[None]:
    """SIGINT blocked: a worker a submit starts inherits the mask, so no Ctrl-C reaches it
    while it imports; SIGTERM stays deliverable (it is how workers are ended, at once, even
    then).  A Ctrl-C that came meanwhile is raised on leaving."""
    signal.pthread_sigmask(signal.SIG_BLOCK, (signal.SIGINT,))
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, (signal.SIGINT,))


_STEPS = None  # in an evaluation worker: the queue its step counts go to


class _StepCounter:
    """Worker callback: the number of steps since the last report, every 10 steps and at the end."""

    def __init__(self, q: Any) -> None:
        self.q, self.n = q, 0

    def on_step(self, trainer: Trainer, rec: StepRecord) -> None:
        self.n += 1
        if self.n >= 10:
            self.flush()

    def on_mission_end(self, trainer: Trainer, rec: MissionRecord) -> None:
        self.flush()

    def flush(self) -> None:
        if self.n:
            self.q.put(self.n)
            self.n = 0


def _worker_init(steps: Any, host: int) -> None:
    """An evaluation worker ignores Ctrl-C (the terminal sends it to the whole process group):
    the main process decides and ends the workers (SIGTERM, default action: a forked worker
    must not inherit the run's handler).  It also ends when the main process ends without
    ending it (SIGKILL, an out-of-memory kill): :func:`_exit_with`."""
    global _STEPS
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, (signal.SIGINT,))
    _STEPS = steps
    _exit_with(host)


def _exit_with(host: int, every: float = 0.5) -> None:
    """End this process when ``host`` (its parent) ends.  A worker of a killed run is
    reparented and would otherwise keep its memory until signalled: on Linux the kernel sends
    it SIGKILL as the parent dies (``PR_SET_PDEATHSIG``); everywhere a daemon thread checks
    the parent's pid every ``every`` seconds (the fallback, and for a parent that died before
    the kernel was told)."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            PR_SET_PDEATHSIG = 1
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):  # no prctl here: the watchdog alone
            pass
    if os.getppid() != host:
        os._exit(1)  # the host is gone already

    def watch() -> None:
        while os.getppid() == host:
            time.sleep(every)
        os._exit(1)

    import threading

    threading.Thread(target=watch, name="torchship-parent-watch", daemon=True).start()


def warm_up_solver(cfg: Config, mission: Mission) -> None:
    """One cold V solve at ``mission``'s start on a throwaway MPC: the process's compiled QP
    structure and numba kernels are then loaded (forked workers inherit them).  The IPOPT
    fallback's solvers are left to the first failed solve: building them here (~0.65 s each)
    saved the workers nothing measurable (10 evaluation missions in two workers: 11.5 / 12.0 s
    against 11.3 / 11.6 s without), the fallback being rare in evaluation."""
    with torch.no_grad():
        build_mpc(cfg, mission).value(torch.as_tensor(mission.start), warm_start=None)


def _evaluate_one(cfg: Config, theta: dict[str, np.ndarray], mission: dict[str, Any]) -> dict[str, Any]:
    """Worker: one evaluation mission with theta (a process of its own)."""
    torch.set_num_threads(1)
    trainer, _ = build_trainer(cfg)
    state = {k: torch.from_numpy(v) for k, v in theta.items()}
    callbacks = [] if _STEPS is None else [_StepCounter(_STEPS)]
    return trainer.evaluate([Mission.from_dict(mission)], state, callbacks=callbacks)[0].to_dict()
