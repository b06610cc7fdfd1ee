"""The run's trainer callbacks that show and log it: a progress bar per training mission, one
for the evaluation, TensorBoard scalars, and the memory monitor.

A callback is any object with some of :class:`~trainers.trainer.Callback`'s hooks
(``on_mission_start``, ``on_step``, ``on_mission_end``); none of these changes what the
trainer computes, so a run gives the same bits with or without them (``--no-progress``).
The run folder's own writer, :class:`~trainers.run_folder.Checkpointer`, is one too.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from torchship.environment import Mission
from trainers.records import MissionRecord, StepRecord
from trainers.trainer import Trainer

__all__ = ["ProgressBar", "EvaluationProgress", "TensorBoardLogger", "MemoryMonitor", "current_rss_mb", "peak_rss_mb"]


# ---------------------------------------------------------------------- progress bars
class ProgressBar:
    """A tqdm bar per training mission whose length is the distance to the target (m): it fills
    as the ship closes in (and empties when the current pushes it back), so its rate and ETA
    are those of the approach.  Postfix: step, phase, J so far, last TD error, theta^h range."""

    def __init__(self, total: int, enabled: bool = True, label: str = "mission") -> None:
        self.total, self.enabled, self.label, self.bar, self.J = total, enabled, label, None, 0.0
        self.target, self.start, self.last_index = None, 0.0, None

    def on_mission_start(self, trainer: Trainer, index: int, mission: Mission) -> None:
        if not self.enabled:
            return
        from tqdm import tqdm

        # a paired mission (SPSA) starts twice, once per rollout, and ends once
        second = getattr(trainer, "paired", False) and index == self.last_index
        self.last_index = index
        if self.bar is not None:  # the theta+ rollout's bar
            self.bar.set_postfix_str(f"J {self.J:.0f}")
            self.bar.close()
        rollout = (" theta-" if second else " theta+") if getattr(trainer, "paired", False) else ""
        self.J = 0.0
        self.target = mission.target.numpy()
        self.start = float(np.linalg.norm(mission.start[:2].numpy() - self.target))
        # full at arrival, i.e. within the target radius
        self.bar = tqdm(total=round(max(self.start - mission.target_radius, 0.0), 1), desc=f"{self.label} {index + 1}/{self.total}{rollout}", unit="m",
                        dynamic_ncols=True, leave=True, bar_format=_BAR)

    def on_step(self, trainer: Trainer, rec: StepRecord) -> None:
        if self.bar is None:
            return
        self.J += rec.cost
        th = np.asarray(rec.theta_h)
        delta = f" delta {rec.delta:+.2f}" if math.isfinite(rec.delta) else ""
        left = float(np.linalg.norm(np.asarray(rec.state[:2]) - self.target))
        self.bar.set_postfix_str(f"{left:.1f} m to go, step {rec.step + 1} {rec.phase} J {self.J:.0f}{delta} "
                                 f"theta_h {th.min():.3f}-{th.max():.3f}", refresh=False)
        self.bar.update(round(min(max(self.start - left, 0.0), self.bar.total), 1) - self.bar.n)

    def on_mission_end(self, trainer: Trainer, rec: MissionRecord) -> None:
        if self.bar is not None:
            if rec.terminated:
                self.bar.update(self.bar.total - self.bar.n)
            self.bar.set_postfix_str(f"J {rec.cost:.0f}, {rec.num_steps} steps, "
                                     f"{'arrived' if rec.terminated else 'time limit'}")
            self.bar.close()
            self.bar = None

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


_BAR = "{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.1f} {unit} [{elapsed}<{remaining}{postfix}]"


class EvaluationProgress:
    """One tqdm bar for the whole evaluation: control steps of all thetas' missions, with a
    total and so an ETA, and the missions done, fed by the evaluation's workers or by the
    serial loop.

    The total is an estimate: the steps of the missions finished plus, for each one still to
    finish, the mean steps per mission of ``steps_per_mission`` (the training missions') and
    the evaluation missions finished so far; it is corrected as each mission ends.
    """

    def __init__(self, missions: int, enabled: bool = True, label: str = "evaluation",
                 steps_per_mission: Sequence[int] = (), initial_steps: int = 0) -> None:
        self.missions, self.done, self.bar = missions, 0, None
        self._known = [int(s) for s in steps_per_mission]  # missions' step counts to estimate from
        self._finished_steps = 0
        if enabled:
            from tqdm import tqdm

            # steps counted before the bar are its initial count, not part of its rate
            self.bar = tqdm(desc=label, unit="step", dynamic_ncols=True, leave=True, initial=initial_steps,
                            total=self._total())
            self._postfix()

    def _total(self) -> int | None:
        if not self._known:
            return None  # nothing to estimate from: a count without ETA
        per = sum(self._known) / len(self._known)
        return int(round(self._finished_steps + (self.missions - self.done) * per))

    def _postfix(self) -> None:
        if self.bar is not None:
            self.bar.set_postfix_str(f"missions {self.done}/{self.missions}", refresh=False)

    def steps(self, n: int = 1) -> None:
        if self.bar is not None:
            self.bar.update(n)

    def mission_done(self, steps: int | None = None) -> None:
        """One mission finished (with its ``steps``: they correct the total)."""
        self.done += 1
        if steps is not None:
            self._finished_steps += int(steps)
            self._known.append(int(steps))
        self._postfix()
        if self.bar is not None:
            total = self._total()
            if total is not None:
                self.bar.total = max(total, self.bar.n)
            self.bar.refresh()

    # as a trainer callback (the serial evaluation)
    def on_step(self, trainer: Trainer, rec: StepRecord) -> None:
        self.steps(1)

    def on_mission_end(self, trainer: Trainer, rec: MissionRecord) -> None:
        self.mission_done(rec.num_steps)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


# ---------------------------------------------------------------------- logging
class TensorBoardLogger:
    """Scalars per step (delta, cost, theta^h, solver) and per mission (J, steps, clearance)."""

    def __init__(self, log_dir: Path, global_step: int) -> None:
        from torch.utils.tensorboard import SummaryWriter

        # purge_step drops events a crashed run wrote after its last checkpoint
        self.writer = SummaryWriter(log_dir=str(log_dir), purge_step=global_step)
        self.step = global_step

    def on_step(self, trainer: Trainer, rec: StepRecord) -> None:
        w, g = self.writer, self.step
        w.add_scalar("step/cost", rec.cost, g)
        if math.isfinite(rec.delta):
            w.add_scalar("step/delta", rec.delta, g)
        for i, row in enumerate(rec.theta_h):
            for j, x in enumerate(row):
                w.add_scalar(f"theta_h/scenario{i + 1}_obstacle{j + 1}", x, g)
        w.add_scalar("solver/v_iterations", rec.v_iterations, g)
        w.add_scalar("solver/v_time_ms", 1e3 * rec.v_time, g)
        w.add_scalar("solver/solves", rec.solves, g)
        w.add_scalar("step/clearance", rec.clearance, g)
        self.step += 1

    def on_mission_end(self, trainer: Trainer, rec: MissionRecord) -> None:
        w, n = self.writer, rec.number
        w.add_scalar("mission/J", rec.cost, n)
        w.add_scalar("mission/steps", rec.num_steps, n)
        w.add_scalar("mission/min_clearance", rec.min_clearance, n)
        w.add_scalar("mission/solves_per_step", sum(rec.solves.values()) / max(rec.num_steps, 1), n)
        w.flush()

    def log_evaluation(self, name: str, records: Sequence[MissionRecord]) -> None:
        """Each evaluation mission's J under ``eval/J_{name}``, by mission number."""
        for r in records:
            self.writer.add_scalar(f"eval/J_{name}", r.cost, r.number)

    def close(self) -> None:
        self.writer.close()


# ---------------------------------------------------------------------- memory
class MemoryMonitor:
    """The process's resident memory after each training mission (MB, by mission number), to
    show it does not grow.  Kept in the checkpoints, so a resumed run (also one that only
    evaluates) reports every mission's, each measured in the process that ran it."""

    def __init__(self, after_mission: Mapping[int, float | None] | None = None) -> None:
        self.after_mission: dict[int, float | None] = {int(k): v for k, v in (after_mission or {}).items()}

    def record(self, rec: MissionRecord) -> None:
        self.after_mission[rec.number] = current_rss_mb()


def current_rss_mb() -> float | None:
    """Resident set size now (Linux /proc), else None."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def peak_rss_mb() -> float | None:
    """This process's peak resident set size (POSIX), else None."""
    try:
        import resource
    except ImportError:  # pragma: no cover - not POSIX
        return None
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # kB on Linux
