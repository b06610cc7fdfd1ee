"""Trainers built on torchship (Q-learning over missions); torchship never imports this.

- :mod:`trainers.trainer`: :class:`Trainer` (the loop, callbacks);
- :mod:`trainers.observed_model`, :mod:`trainers.terminal`, :mod:`trainers.pathwise_window`: the
  loop's helpers (the MPCs' model of the current, the hand-over to the terminal controller, the
  pathwise learner's window);
- :mod:`trainers.records`: :class:`StepRecord`, :class:`MissionRecord` (what a run records);
- :mod:`trainers.schema`: the configuration's sections (every field's type, range, default =
  the paper's experiment, and description);
- :mod:`trainers.config`: the configuration's files (TOML/YAML), ``--set`` overrides,
  validation and ``--print-config``;
- :mod:`trainers.build`: the objects a configuration describes (missions, MPC, learner, trainer);
- :mod:`trainers.run`: one experiment (:func:`run_experiment`): train, evaluate, write, draw;
- :mod:`trainers.run_folder`: the run folder's files and checkpoints, each written whole;
- :mod:`trainers.callbacks`: progress bars, TensorBoard, the memory monitor;
- :mod:`trainers.evaluation`: the evaluation missions, serially or in worker processes;
- :mod:`trainers.report`: summary.json, the console's result and the evaluation's statistics;
- :mod:`trainers.cli`: ``torchship-train`` and ``torchship-plot``.
"""

from __future__ import annotations

import importlib
from typing import Any

# imported on first use: ``torchship-train --help`` and a Ctrl-C while torch loads need none of it
_WHERE = {
    "ConfigError": "trainers.config", "default_config": "trainers.config", "load_config": "trainers.config",
    "validate_config": "trainers.config", "plot_run": "trainers.run", "run_experiment": "trainers.run",
    "MissionRecord": "trainers.records", "StepRecord": "trainers.records", "QLearningTrainer": "trainers.trainer",
    "Trainer": "trainers.trainer", "experiment_mpc": "trainers.build",
}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(importlib.import_module(_WHERE[name]), name)
    raise AttributeError(f"module 'trainers' has no attribute {name!r}")


__all__ = [
    "ConfigError", "MissionRecord", "QLearningTrainer", "StepRecord", "Trainer", "default_config", "experiment_mpc", "load_config",
    "plot_run", "run_experiment", "validate_config",
]
