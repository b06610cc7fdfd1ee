"""A run folder: one experiment from a configuration, written as it goes.

::

    OUT/
      config.yaml              the configuration used (valid --config input)
      summary.json             results (see make_summary)
      metrics/steps.csv        one row per control step of every training mission
      metrics/missions.csv     one row per training mission
      metrics/missions.json    the same with each mission's definition and final theta
      metrics/evaluation.json  the evaluation missions, initial and learned theta
      records/mission_NNN.npz  per training mission: states, actions, predictions, theta_h, ...
      records/eval_{initial,final}_NNN.npz   the same for the evaluation missions
      checkpoints/mission_NNN.pt   after each training mission (atomic: tmp file + os.replace)
      tb/                      TensorBoard event files
      figures/*.png            the paper's figures (also: torchship-plot OUT)

Missions are numbered from 1 in every file and message (``mission_001`` is the first mission;
``checkpoints/mission_NNN.pt`` is the state after NNN missions).

Checkpoints are taken between missions (every mission starts with a cold MPC solve), so a
resumed run continues bit-identically; the metric files are rewritten from the records in
the checkpoint, so they always agree with it.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import signal
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchship import plotting
from torchship.environment import Mission
from trainers import interrupt
from trainers.build import build_mpc, build_trainer
from trainers.config import ConfigError, dump_config, read_config_file, tightening_clearance, validate_config
from trainers.records import MissionRecord, StepRecord
from trainers.report import improvement_ci
from trainers.trainer import QLearningTrainer

__all__ = ["RunFolder", "run_experiment", "make_summary", "plot_run", "PAPER_MISSIONS"]

CHECKPOINT_FORMAT = "torchship.checkpoint/1"
PAPER_MISSIONS = (1, 3, 5, 7)  # the missions the paper's figures show


# ---------------------------------------------------------------------- atomic files
def atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def _json(obj: Any) -> str:
    def clean(x: Any) -> Any:  # JSON has no NaN/inf: write them as null
        if isinstance(x, float):
            return x if math.isfinite(x) else None
        if isinstance(x, Mapping):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        return x

    return json.dumps(clean(obj), indent=2) + "\n"


# ---------------------------------------------------------------------- the folder
class RunFolder:
    """Paths and writers of a run folder (see the module docstring)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.config = self.root / "config.yaml"
        self.summary = self.root / "summary.json"
        self.metrics = self.root / "metrics"
        self.records = self.root / "records"
        self.checkpoints = self.root / "checkpoints"
        self.tb = self.root / "tb"
        self.figures = self.root / "figures"

    def checkpoint_path(self, missions_done: int) -> Path:
        return self.checkpoints / f"mission_{missions_done:03d}.pt"

    def latest_checkpoint(self) -> Path | None:
        found = sorted(self.checkpoints.glob("mission_*.pt"))
        return found[-1] if found else None

    def save_checkpoint(self, state: Mapping[str, Any], missions_done: int) -> Path:
        buf = io.BytesIO()
        torch.save(dict(state), buf)
        path = self.checkpoint_path(missions_done)
        atomic_write_bytes(path, buf.getvalue())
        return path

    @staticmethod
    def load_checkpoint(path: Path) -> dict[str, Any]:
        state = torch.load(path, weights_only=True)
        if state.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"{path} is not a {CHECKPOINT_FORMAT} checkpoint")
        return state

    def write_mission_arrays(self, rec: MissionRecord, prefix: str = "mission") -> None:
        buf = io.BytesIO()
        np.savez_compressed(buf, **rec.arrays())
        atomic_write_bytes(self.records / f"{prefix}_{rec.number:03d}.npz", buf.getvalue())

    def read_mission_arrays(self, number: int) -> dict[str, np.ndarray]:
        """The arrays of training mission ``number`` (from 1)."""
        with np.load(self.records / f"mission_{number:03d}.npz") as data:
            return {k: data[k] for k in data.files}

    def write_metrics(self, records: Sequence[MissionRecord]) -> None:
        rows = [s.scalars() for r in records for s in r.steps]
        atomic_write_text(self.metrics / "steps.csv", _csv(rows))
        summaries = [r.summary() for r in records]
        flat = [{k: v for k, v in s.items() if not isinstance(v, (dict, list))} for s in summaries]
        for s, f in zip(summaries, flat):
            f["solves_total"] = sum(s["solves"].values())
            f["updates_applied"] = s["updates"].get("applied", 0)
            if "paired" in s:  # the theta- rollout of a paired mission (SPSA)
                f.update({f"paired_{k}": v for k, v in s["paired"].items() if not isinstance(v, (dict, list))})
            f.update({f"theta_h_end_{i + 1}_{j + 1}": x for i, row in enumerate(s["theta_end"]["theta_h"])
                      for j, x in enumerate(row)})
        atomic_write_text(self.metrics / "missions.csv", _csv(flat))
        atomic_write_text(self.metrics / "missions.json",
                          _json([{**s, "mission": r.mission} for s, r in zip(summaries, records)]))


def _csv(rows: Sequence[Mapping[str, Any]]) -> str:
    buf = io.StringIO()
    if rows:
        writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in row.items()})
    return buf.getvalue()


# ---------------------------------------------------------------------- callbacks
class ProgressBar:
    """A tqdm bar per training mission whose length is the distance to the target (m): it fills
    as the ship closes in (and empties when the current pushes it back), so its rate and ETA
    are those of the approach.  Postfix: step, phase, J so far, last TD error, theta^h range."""

    def __init__(self, total: int, enabled: bool = True, label: str = "mission") -> None:
        self.total, self.enabled, self.label, self.bar, self.J = total, enabled, label, None, 0.0
        self.target, self.start, self.last_index = None, 0.0, None

    def on_mission_start(self, trainer: QLearningTrainer, index: int, mission: Mission) -> None:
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

    def on_step(self, trainer: QLearningTrainer, rec: StepRecord) -> None:
        if self.bar is None:
            return
        self.J += rec.cost
        th = np.asarray(rec.theta_h)
        delta = f" delta {rec.delta:+.2f}" if math.isfinite(rec.delta) else ""
        left = float(np.linalg.norm(np.asarray(rec.state[:2]) - self.target))
        self.bar.set_postfix_str(f"{left:.1f} m to go, step {rec.step + 1} {rec.phase} J {self.J:.0f}{delta} "
                                 f"theta_h {th.min():.3f}-{th.max():.3f}", refresh=False)
        self.bar.update(round(min(max(self.start - left, 0.0), self.bar.total), 1) - self.bar.n)

    def on_mission_end(self, trainer: QLearningTrainer, rec: MissionRecord) -> None:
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
    def on_step(self, trainer: QLearningTrainer, rec: StepRecord) -> None:
        self.steps(1)

    def on_mission_end(self, trainer: QLearningTrainer, rec: MissionRecord) -> None:
        self.mission_done(rec.num_steps)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


class TensorBoardLogger:
    """Scalars per step (delta, cost, theta^h, solver) and per mission (J, steps, clearance)."""

    def __init__(self, log_dir: Path, global_step: int) -> None:
        from torch.utils.tensorboard import SummaryWriter

        # purge_step drops events a crashed run wrote after its last checkpoint
        self.writer = SummaryWriter(log_dir=str(log_dir), purge_step=global_step)
        self.step = global_step

    def on_step(self, trainer: QLearningTrainer, rec: StepRecord) -> None:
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

    def on_mission_end(self, trainer: QLearningTrainer, rec: MissionRecord) -> None:
        w, n = self.writer, rec.number
        w.add_scalar("mission/J", rec.cost, n)
        w.add_scalar("mission/steps", rec.num_steps, n)
        w.add_scalar("mission/min_clearance", rec.min_clearance, n)
        w.add_scalar("mission/solves_per_step", sum(rec.solves.values()) / max(rec.num_steps, 1), n)
        w.flush()

    def close(self) -> None:
        self.writer.close()


class Checkpointer:
    """After each mission: its arrays, then the checkpoint, then the metric files."""

    def __init__(self, folder: RunFolder, config: Mapping[str, Any], elapsed: float,
                 memory: MemoryMonitor | None = None) -> None:
        self.folder, self.config = folder, config
        self.elapsed0, self.t0 = elapsed, time.perf_counter()
        self.memory = memory if memory is not None else MemoryMonitor()

    def elapsed(self) -> float:
        return self.elapsed0 + time.perf_counter() - self.t0

    def on_mission_end(self, trainer: QLearningTrainer, rec: MissionRecord) -> None:
        with interrupt.deferred():  # a mission's arrays, checkpoint and metrics: all or none
            self._save(trainer, rec)

    def _save(self, trainer: QLearningTrainer, rec: MissionRecord) -> None:
        self.folder.write_mission_arrays(rec)
        for step in rec.steps:  # the predictions live in the .npz file now (and ~1.5 MB per mission in lists)
            step.prediction = None
        self.memory.record(rec)
        state = trainer.state_dict()
        state.update(format=CHECKPOINT_FORMAT, config=dict(self.config), train_wall_time=self.elapsed(),
                     rss_mb_after_mission=dict(self.memory.after_mission))
        self.folder.save_checkpoint(state, trainer.next_mission)
        self.folder.write_metrics(trainer.records)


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
    try:
        import resource
    except ImportError:  # pragma: no cover - not POSIX
        return None
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # kB on Linux


# ---------------------------------------------------------------------- summary
def _rollouts(rec: MissionRecord) -> list[dict[str, Any]]:
    """A training mission's rollouts' summaries: its own and, for paired rollouts (SPSA), the
    theta- rollout's."""
    return [rec.summary()] + ([] if rec.paired is None else [rec.paired])


#: summary.json's own key to its numbers
HOW_TO_READ = {
    "J": "a mission's closed-loop cost sum_k L(s_k, a_k) (time, energy, the obstacles' danger zones): lower is better",
    "improvement_eval": "1 - mean J(learned theta) / mean J(initial theta) on the same evaluation missions: "
                        "> 0 the learned theta is cheaper (better), < 0 dearer (worse)",
    "improvement_eval_ci95": "its 95 % percentile-bootstrap interval, the missions resampled in pairs",
}


def make_summary(
    config: Mapping[str, Any],
    records: Sequence[MissionRecord],
    eval_initial: Sequence[MissionRecord],
    eval_final: Sequence[MissionRecord],
    counts: Mapping[str, int],
    wall_time: Mapping[str, float],
    theta_initial: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """summary.json: the paper's numbers and a fair evaluation.

    ``improvement_paper`` = 1 - J_last / J_first over the training missions (each mission has
    its own current and wind, so it mixes learning with the missions' difficulty);
    (for paired rollouts, SPSA: the first pair's and the last pair's mean J);
    ``improvement_eval`` = 1 - mean J(learned theta) / mean J(initial theta) on the same K
    evaluation missions (own seeds) with learning and exploration off;
    ``improvement_eval_median`` = the median over those missions of 1 - J_learned / J_initial,
    mission by mission: one mission that stalls or loops (2-5x the others' J) moves the mean
    ratio by tens of percent, the paired median by little.  A training mission of paired
    rollouts (SPSA) counts the solves, failed solves, collisions and clearance of both
    rollouts; its ``mission_costs``, ``mission_steps`` and ``mission_arrived`` entries are the
    theta+ rollout's, ``paired_costs``, ``paired_steps`` and ``paired_arrived`` the theta- one's.
    """
    costs = [r.cost for r in records]
    pair_means = [r.cost if r.paired is None else 0.5 * (r.cost + r.paired["cost"]) for r in records]
    rollouts = [_rollouts(r) for r in records]
    steps = sum(x["steps"] for rs in rollouts for x in rs)
    solves = {k: sum(x["solves"][k] for rs in rollouts for x in rs) for k in ("value", "q", "terminal")}
    learn_steps = sum(1 for r in records for s in r.steps if s.phase == "learn")
    term_steps = steps - learn_steps
    learn_solves = sum(s.solves for r in records for s in r.steps if s.phase == "learn")
    ev_i, ev_f = [r.cost for r in eval_initial], [r.cost for r in eval_final]
    # theta^h before any update (the first step's record is after the first update)
    theta0 = None if theta_initial is None else torch.as_tensor(theta_initial["theta_h"]).tolist()

    def mean(xs: Sequence[float]) -> float | None:
        return float(np.mean(xs)) if xs else None

    def min_clear(rs: Sequence[MissionRecord]) -> float | None:
        return float(min(r.min_clearance for r in rs)) if rs else None

    out: dict[str, Any] = {
        "missions": len(records),
        "mission_seeds": [r.mission["seed"] for r in records],
        "mission_costs": costs,
        "mission_steps": [r.num_steps for r in records],
        "mission_arrived": [r.terminated for r in records],
        "learning_stop_steps": [r.learning_stop_step for r in records],
        "improvement_paper": (1.0 - pair_means[-1] / pair_means[0]) if len(costs) >= 2 else None,
        "eval_seeds": [r.mission["seed"] for r in eval_initial],
        "eval_cost_initial": ev_i,
        "eval_cost_final": ev_f,
        "eval_cost_initial_mean": mean(ev_i),
        "eval_cost_final_mean": mean(ev_f),
        "improvement_eval": (1.0 - float(np.mean(ev_f)) / float(np.mean(ev_i))) if ev_i and ev_f else None,
        "improvement_eval_median": (float(np.median(1.0 - np.asarray(ev_f) / np.asarray(ev_i)))
                                    if ev_i and len(ev_f) == len(ev_i) else None),
        # the headline's interval, the one the console and figure f give
        "improvement_eval_ci95": None if (ci := improvement_ci(ev_i, ev_f)) is None else list(ci),
        "how_to_read": HOW_TO_READ,
        "eval_arrived_initial": [r.terminated for r in eval_initial],
        "eval_arrived_final": [r.terminated for r in eval_final],
        "solves": solves,
        "solves_per_step": sum(solves.values()) / max(steps, 1),
        "solves_per_learning_step": learn_solves / max(learn_steps, 1),
        "solves_per_terminal_step": solves["terminal"] / max(term_steps, 1),
        "solve_failures": sum(x["solve_failures"] for rs in rollouts for x in rs),
        "eval_solves_per_step": (sum(sum(r.solves.values()) for r in [*eval_initial, *eval_final])
                                 / max(sum(r.num_steps for r in [*eval_initial, *eval_final]), 1)),
        "eval_solve_failures": sum(r.solve_failures for r in [*eval_initial, *eval_final]),
        "updates": dict(counts),
        "collisions": sum(x["collisions"] for rs in rollouts for x in rs),
        "collisions_per_mission": [sum(x["collisions"] for x in rs) for rs in rollouts],
        "eval_collisions": {"initial": sum(r.collisions for r in eval_initial),
                            "final": sum(r.collisions for r in eval_final)},
        "min_clearance": float(min(x["min_clearance"] for rs in rollouts for x in rs)) if records else None,
        "min_clearance_per_mission": [min(x["min_clearance"] for x in rs) for rs in rollouts],
        "eval_min_clearance": {"initial": min_clear(eval_initial), "final": min_clear(eval_final)},
        "theta_h_initial": theta0,
        "theta_h_final": records[-1].theta_end["theta_h"] if records else None,
        "theta_final": records[-1].theta_end if records else None,
        "wall_time": dict(wall_time),
    }
    if any(r.paired is not None for r in records):
        for key, field in (("paired_costs", "cost"), ("paired_steps", "steps"), ("paired_arrived", "terminated")):
            out[key] = [None if r.paired is None else r.paired[field] for r in records]
    if records:
        mission = Mission.from_dict(records[0].mission)
        out["initial_tightening_clearance_m"] = tightening_clearance(mission, config["theta"]["theta_h"])
        if out["theta_h_final"] is not None:
            out["final_tightening_clearance_m"] = tightening_clearance(mission, out["theta_h_final"])
    return out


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


def _readable_checkpoint(folder: RunFolder, log: Callable[[str], None] | None) -> dict[str, Any] | None:
    """The newest checkpoint that loads.  Checkpoints are written whole (a temporary file, then
    a rename), but a copy of the folder or a full disk can cut one short: it is reported and
    passed over, and the run resumes from the one before (its missions run again, to the same
    bits, and the cut file is written anew)."""
    import pickle
    import zipfile

    for path in sorted(folder.checkpoints.glob("mission_*.pt"), reverse=True):
        try:
            return folder.load_checkpoint(path)
        except (OSError, RuntimeError, EOFError, ValueError, pickle.UnpicklingError, zipfile.BadZipFile) as err:
            reason = str(err).splitlines()[0] if str(err) else type(err).__name__
            _say(log, f"{path} is unreadable ({reason}): passed over")
    return None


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
        state = _readable_checkpoint(folder, log)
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

    trainer: QLearningTrainer | None = None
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
            atomic_write_text(folder.metrics / "evaluation.json", _json({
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
            atomic_write_text(folder.summary, _json(summary))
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


def evaluate(cfg: Mapping[str, Any], trainer: QLearningTrainer, missions: Sequence[Mission],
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

    def __init__(self, cfg: Mapping[str, Any], missions: Sequence[Mission], workers: int,
                 start_method: str = "spawn") -> None:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        if start_method not in ("spawn", "fork"):
            raise ValueError(f"start_method must be 'spawn' or 'fork', got {start_method!r}")
        self.cfg, self.missions, self.workers = dict(cfg), [m.to_dict() for m in missions], int(workers)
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
        # a worker a submit starts inherits the mask: no Ctrl-C while it imports; SIGTERM
        # stays deliverable (it is how workers are ended, at once, even then)
        signal.pthread_sigmask(signal.SIG_BLOCK, (signal.SIGINT,))
        try:
            while len(self._running) < limit and self._queued:
                name, i, theta = self._queued.pop(0)
                self._running[self._pool.submit(_evaluate_one, self.cfg, theta, self.missions[i])] = (name, i)
        finally:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, (signal.SIGINT,))  # a Ctrl-C that came meanwhile is raised here

    @property
    def pending(self) -> int:
        """Missions queued or in flight."""
        return len(self._queued) + len(self._running)

    # as a trainer callback: keep one core for the training
    def on_step(self, trainer: QLearningTrainer, rec: StepRecord) -> None:
        self.pump(self.workers - 1)

    def on_mission_end(self, trainer: QLearningTrainer, rec: MissionRecord) -> None:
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


_STEPS = None  # in an evaluation worker: the queue its step counts go to


class _StepCounter:
    """Worker callback: the number of steps since the last report, every 10 steps and at the end."""

    def __init__(self, q: Any) -> None:
        self.q, self.n = q, 0

    def on_step(self, trainer: QLearningTrainer, rec: StepRecord) -> None:
        self.n += 1
        if self.n >= 10:
            self.flush()

    def on_mission_end(self, trainer: QLearningTrainer, rec: MissionRecord) -> None:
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


def warm_up_solver(cfg: Mapping[str, Any], mission: Mission) -> None:
    """One cold V solve at ``mission``'s start on a throwaway MPC: the process's compiled QP
    structure and numba kernels are then loaded (forked workers inherit them).  The IPOPT
    fallback's solvers are left to the first failed solve: building them here (~0.65 s each)
    saved the workers nothing measurable (10 evaluation missions in two workers: 11.5 / 12.0 s
    against 11.3 / 11.6 s without), the fallback being rare in evaluation."""
    with torch.no_grad():
        build_mpc(cfg, mission).value(torch.as_tensor(mission.start), warm_start=None)


def _evaluate_one(cfg: dict[str, Any], theta: dict[str, np.ndarray], mission: dict[str, Any]) -> dict[str, Any]:
    """Worker: one evaluation mission with theta (a process of its own)."""
    torch.set_num_threads(1)
    trainer, _ = build_trainer(cfg)
    state = {k: torch.from_numpy(v) for k, v in theta.items()}
    callbacks = [] if _STEPS is None else [_StepCounter(_STEPS)]
    return trainer.evaluate([Mission.from_dict(mission)], state, callbacks=callbacks)[0].to_dict()


def resume_config(out: str | Path) -> dict[str, Any]:
    """The configuration a run folder was started with."""
    path = RunFolder(out).config
    if not path.exists():
        raise ConfigError(f"{out}: no config.yaml; not a run folder")
    try:
        return validate_config(read_config_file(path))
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None
