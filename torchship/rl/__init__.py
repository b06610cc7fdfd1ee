"""Learning pieces, pure torch and no I/O.

The learner protocol and its guarded step (:mod:`torchship.rl.base`), the TD error, exploration
noise on the MPC policy, and five learners: one guarded Q-learning step with projection (paper
eq. Qlearning), its second-order (LSTD, Gauss-Newton over a replay buffer) drop-in replacement,
the deterministic policy gradient with a compatible LSTD critic (:mod:`torchship.rl.dpg`), the
closed-loop cost's gradient from paired rollouts on the same mission (:mod:`torchship.rl.spsa`)
and its pathwise derivative through the MPC and the plant with a TD-learned critic for the tail
(:mod:`torchship.rl.pathwise`).

The loop that drives them (missions, solves, logging, checkpoints) is ``trainers``; this layer
never imports it.
"""

from torchship.rl.base import Learner, Transition
from torchship.rl.dpg import DPGUpdate, lstd_critic, policy_jacobian
from torchship.rl.exploration import (
    Exploration,
    GaussianExploration,
    NoExploration,
    OrnsteinUhlenbeckExploration,
)
from torchship.rl.lstd import LstdQLearningUpdate
from torchship.rl.pathwise import PathwiseUpdate, StateCritic
from torchship.rl.spsa import SPSAUpdate
from torchship.rl.td import td_error, td_loss
from torchship.rl.update import SKIP_REASONS, QLearningUpdate, TDLearner, UpdateResult

__all__ = [
    "DPGUpdate", "Exploration", "GaussianExploration", "Learner", "LstdQLearningUpdate", "NoExploration",
    "OrnsteinUhlenbeckExploration", "PathwiseUpdate", "QLearningUpdate", "SKIP_REASONS", "SPSAUpdate", "StateCritic",
    "TDLearner", "Transition", "UpdateResult", "lstd_critic",
    "policy_jacobian", "td_error", "td_loss",
]
