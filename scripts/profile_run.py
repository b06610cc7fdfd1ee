"""Where a ``torchship-train`` run's seconds and memory go, measured from outside the process.

Runs ``torchship-train --out DIR [ARGS...]`` as a child process, samples the resident memory
of it and of every process it starts (its evaluation workers) every 0.1 s, and reads the
run's ``summary.json``.  Prints one JSON object:

* ``wall_s``: from the command's start to its exit, start-up included (what
  ``/usr/bin/time`` reports);
* ``phases_s``: ``before_run`` (interpreter, imports and argument checks up to
  ``run_experiment``), ``build_and_train`` and ``evaluation`` (the summary's own clocks), and
  ``after_summary`` (the last figure, the files' closing, the exit);
* ``peak_rss_mb``: the largest resident memory of any one process (the kernel's
  ``ru_maxrss`` of the children, as ``/usr/bin/time -v`` reports it) and, from the samples,
  each process's peak with the phase it was reached in (main process first).

    python scripts/profile_run.py [--out runs/profile] [--keep] [-- TORCHSHIP_TRAIN_ARGS ...]

The folder is removed before the run (and after it unless ``--keep``).  A shared machine
moves the seconds by tens of percent from minute to minute: compare runs back to back.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

from _report import emit_json  # scripts/ is on sys.path when a script runs


def _descendants(pid: int) -> list[int]:
    out = [pid]
    try:
        for task in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{task}/children") as f:
                for child in f.read().split():
                    out += _descendants(int(child))
    except OSError:  # the process ended between two reads
        pass
    return out


def _rss_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def run(out: Path, args: list[str], interval: float = 0.1) -> dict:
    """The run's clocks and memory (see the module docstring)."""
    exe = shutil.which("torchship-train") or "torchship-train"
    t0 = time.perf_counter()
    child = subprocess.Popen([exe, "--out", str(out), *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    peaks: dict[int, tuple[float, float]] = {}  # pid -> (MB, seconds after the start)
    while child.poll() is None:
        for pid in _descendants(child.pid):
            mb = _rss_mb(pid)
            if mb is not None and mb > peaks.get(pid, (0.0, 0.0))[0]:
                peaks[pid] = (mb, time.perf_counter() - t0)
        time.sleep(interval)
    wall, ended = time.perf_counter() - t0, time.time()
    if child.returncode:
        raise SystemExit(f"torchship-train exited with {child.returncode}: {child.stderr.read().decode()[-2000:]}")
    summary = json.loads((out / "summary.json").read_text())
    clocks = summary["wall_time"]
    inside = clocks["this_invocation_s"]
    # the summary is written at the end of run_experiment; what follows it is the last figure
    # and the exit, what precedes run_experiment the interpreter and the imports
    after = max(ended - (out / "summary.json").stat().st_mtime, 0.0)
    before = max(wall - inside - after, 0.0)
    build_train = inside - clocks["eval_s"]

    def phase(t: float) -> str:
        edges = (("before_run", before), ("build_and_train", before + build_train),
                 ("evaluation", before + inside), ("after_summary", float("inf")))
        return next(name for name, end in edges if t <= end)

    main_first = sorted(peaks.items(), key=lambda kv: kv[0] != child.pid)
    return {
        "command": ["torchship-train", "--out", str(out), *args],
        "wall_s": wall,
        "phases_s": {"before_run": before, "build_and_train": build_train, "evaluation": clocks["eval_s"],
                     "after_summary": after},
        "train_per_mission_s": clocks.get("train_per_mission_s"),
        "peak_rss_mb": {
            "largest_process": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0,
            "per_process": [{"process": "main" if pid == child.pid else f"worker {pid}", "mb": mb,
                             "phase": phase(t)} for pid, (mb, t) in main_first],
        },
        "improvement_eval": summary.get("improvement_eval"),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/profile", help="the run folder (removed first)")
    parser.add_argument("--keep", action="store_true", help="keep the run folder")
    parser.add_argument("--json", default=None, help="also write the JSON here")
    parser.add_argument("train_args", nargs=argparse.REMAINDER, help="after --: torchship-train's arguments")
    args = parser.parse_args()
    extra = args.train_args[1:] if args.train_args[:1] == ["--"] else args.train_args
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    try:
        emit_json(run(out, extra), args.json)
    finally:
        if not args.keep:
            shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
