"""A run folder: the files one experiment writes as it goes, and its checkpoints.

::

    OUT/
      config.yaml              the configuration used (valid --config input)
      summary.json             results (:func:`trainers.report.make_summary`)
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
the checkpoint, so they always agree with it.  Every file is written whole (a temporary file,
fsynced, then renamed over the old one): a run killed at any moment leaves each file's
previous version, never half of one.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from trainers import interrupt
from trainers.callbacks import MemoryMonitor
from trainers.config import Config, ConfigError, read_config_file, validate_config
from trainers.records import MissionRecord
from trainers.trainer import Trainer

__all__ = ["CHECKPOINT_FORMAT", "RunFolder", "Checkpointer", "atomic_write_bytes", "atomic_write_text", "json_text",
           "resume_config"]

CHECKPOINT_FORMAT = "torchship.checkpoint/1"


# ---------------------------------------------------------------------- atomic files
def atomic_write_bytes(path: Path, data: bytes) -> None:
    """``path`` holds ``data`` or what it held before, never a part of it (a temporary file in
    the same folder, fsynced, then renamed over ``path``)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def atomic_write_text(path: Path, text: str) -> None:
    """:func:`atomic_write_bytes` of ``text`` in UTF-8."""
    atomic_write_bytes(path, text.encode())


def json_text(obj: Any) -> str:
    """``obj`` as indented JSON text, its NaN and infinities as null."""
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

    def readable_checkpoint(self, log: Callable[[str], None] | None = None) -> dict[str, Any] | None:
        """The newest checkpoint that loads.  Checkpoints are written whole (a temporary file,
        then a rename), but a copy of the folder or a full disk can cut one short: it is
        reported to ``log`` and passed over, and the run resumes from the one before (its
        missions run again, to the same bits, and the cut file is written anew)."""
        import pickle
        import zipfile

        for path in sorted(self.checkpoints.glob("mission_*.pt"), reverse=True):
            try:
                return self.load_checkpoint(path)
            except (OSError, RuntimeError, EOFError, ValueError, pickle.UnpicklingError, zipfile.BadZipFile) as err:
                reason = str(err).splitlines()[0] if str(err) else type(err).__name__
                if log is not None:
                    log(f"{path} is unreadable ({reason}): passed over")
        return None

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
                          json_text([{**s, "mission": r.mission} for s, r in zip(summaries, records)]))

    def write_evaluation(self, initial: Sequence[MissionRecord], final: Sequence[MissionRecord]) -> None:
        """The evaluation missions' arrays (``records/eval_{initial,final}_NNN.npz``) and
        ``metrics/evaluation.json``."""
        for name, recs in (("initial", initial), ("final", final)):
            for r in recs:
                self.write_mission_arrays(r, prefix=f"eval_{name}")
        atomic_write_text(self.metrics / "evaluation.json", json_text({
            "initial": [{**r.summary(), "mission": r.mission} for r in initial],
            "final": [{**r.summary(), "mission": r.mission} for r in final],
        }))


def _csv(rows: Sequence[Mapping[str, Any]]) -> str:
    buf = io.StringIO()
    if rows:
        writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in row.items()})
    return buf.getvalue()


# ---------------------------------------------------------------------- checkpoints
class Checkpointer:
    """After each mission: its arrays, then the checkpoint, then the metric files."""

    def __init__(self, folder: RunFolder, config: Config, elapsed: float,
                 memory: MemoryMonitor) -> None:
        self.folder, self.config = folder, config
        self.elapsed0, self.t0 = elapsed, time.perf_counter()
        self.memory = memory

    def elapsed(self) -> float:
        return self.elapsed0 + time.perf_counter() - self.t0

    def on_mission_end(self, trainer: Trainer, rec: MissionRecord) -> None:
        with interrupt.deferred():  # a mission's arrays, checkpoint and metrics: all or none
            self._save(trainer, rec)

    def _save(self, trainer: Trainer, rec: MissionRecord) -> None:
        self.folder.write_mission_arrays(rec)
        for step in rec.steps:  # the predictions live in the .npz file now (and ~1.5 MB per mission in lists)
            step.prediction = None
        self.memory.record(rec)
        state = trainer.state_dict()
        state.update(format=CHECKPOINT_FORMAT, config=self.config.model_dump(), train_wall_time=self.elapsed(),
                     rss_mb_after_mission=dict(self.memory.after_mission))
        self.folder.save_checkpoint(state, trainer.next_mission)
        self.folder.write_metrics(trainer.records)


def resume_config(out: str | Path) -> Config:
    """The configuration a run folder was started with."""
    path = RunFolder(out).config
    if not path.exists():
        raise ConfigError(f"{out}: no config.yaml; not a run folder")
    try:
        return validate_config(read_config_file(path))
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None
