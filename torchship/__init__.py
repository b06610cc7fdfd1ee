"""torchship: reinforcement learning with a differentiable scenario-tree robust MPC for Cybership II.

Layers, each importing only those before it: ``vessel``; ``environment`` (the plant, on the
vessel); ``mpc`` (on the vessel; it takes obstacles by their centres and radii and never imports
the environment); ``rl`` (pure torch, on neither: a learner sees tensors, not an MPC);
``metrics`` (numpy only: the evaluation's statistics); and ``plotting`` (on the environment,
theta and the metrics).  ``trainers`` uses them all; none imports it.
"""

from torchship.environment import CurrentField, Ellipse, GaussMarkovWind, Mission, ShipEnv, StageCost, stage_cost
from torchship.mpc import (
    Branch,
    MPCParameters,
    MPCSolveError,
    MPCSolveWarning,
    NeuralTerminalCost,
    QuadraticTerminalCost,
    ScenarioTree,
    ScenarioTreeMPC,
    Solution,
    SQPSettings,
    TerminalCost,
)
from torchship.vessel import CyberShip2, CyberShip2Params

__all__ = [
    "Branch", "CurrentField", "CyberShip2", "CyberShip2Params", "Ellipse", "GaussMarkovWind", "MPCParameters",
    "MPCSolveError", "MPCSolveWarning", "Mission", "NeuralTerminalCost", "QuadraticTerminalCost", "SQPSettings",
    "ScenarioTree", "ScenarioTreeMPC", "ShipEnv", "Solution", "StageCost", "TerminalCost", "stage_cost",
]
__version__ = "0.1.0"
