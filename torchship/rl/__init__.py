"""Q-learning pieces (paper eq. Qlearning), pure torch and no I/O: the TD error, exploration
noise on the MPC policy, one guarded optimiser step with projection, and its second-order
(LSTD, Gauss-Newton over a replay buffer) drop-in replacement.

The loop that drives them (missions, solves, logging, checkpoints) is ``trainers``; this layer
never imports it.
"""

from torchship.rl.exploration import (
    Exploration,
    GaussianExploration,
    NoExploration,
    OrnsteinUhlenbeckExploration,
)
from torchship.rl.lstd import LstdQLearningUpdate
from torchship.rl.td import td_error, td_loss
from torchship.rl.update import SKIP_REASONS, QLearningUpdate, UpdateResult

__all__ = [
    "Exploration", "GaussianExploration", "LstdQLearningUpdate", "NoExploration", "OrnsteinUhlenbeckExploration",
    "QLearningUpdate", "SKIP_REASONS", "UpdateResult", "td_error", "td_loss",
]
