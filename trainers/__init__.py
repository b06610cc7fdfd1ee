"""Trainers built on torchship (Q-learning over missions); torchship never imports this.

- :mod:`trainers.trainer`: :class:`QLearningTrainer` (the loop, the observed model, callbacks);
- :mod:`trainers.records`: :class:`StepRecord`, :class:`MissionRecord` (what a run records);
- :mod:`trainers.config`: the configuration (defaults = the paper's experiment, validation,
  TOML/YAML files) and the objects it builds;
- :mod:`trainers.run`: a run folder (metrics, TensorBoard, checkpoints, figures, summary);
- :mod:`trainers.cli`: ``torchship-train`` and ``torchship-plot``.
"""

from trainers.config import ConfigError, default_config, load_config, validate_config
from trainers.run import plot_run, run_experiment
from trainers.records import MissionRecord, StepRecord
from trainers.trainer import QLearningTrainer

__all__ = [
    "ConfigError", "MissionRecord", "QLearningTrainer", "StepRecord", "default_config", "load_config",
    "plot_run", "run_experiment", "validate_config",
]
