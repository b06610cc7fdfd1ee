"""Q-learning pieces (paper eq. Qlearning), pure torch and no I/O: the TD error, exploration
noise on the MPC policy, and one guarded optimiser step with projection.

The loop that drives them (missions, solves, logging, checkpoints) is ``trainers``; this layer
never imports it.
"""

from torchship.rl.exploration import (
    Exploration,
    GaussianExploration,
    NoExploration,
    OrnsteinUhlenbeckExploration,
)
from torchship.rl.td import td_error, td_loss
from torchship.rl.update import SKIP_REASONS, QLearningUpdate, UpdateResult

__all__ = [
    "Exploration", "GaussianExploration", "NoExploration", "OrnsteinUhlenbeckExploration",
    "QLearningUpdate", "SKIP_REASONS", "UpdateResult", "td_error", "td_loss",
]
