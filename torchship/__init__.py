"""torchship: Q-learning with a differentiable scenario-tree robust MPC for Cybership II.

Layers, imported one way: ``vessel -> environment -> mpc -> rl``.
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
    SQPSettings,
    Solution,
    TerminalCost,
)
from torchship.vessel import CyberShip2, CyberShip2Params

__all__ = [
    "Branch", "CurrentField", "CyberShip2", "CyberShip2Params", "Ellipse", "GaussMarkovWind", "MPCParameters",
    "MPCSolveError", "MPCSolveWarning", "Mission", "NeuralTerminalCost", "QuadraticTerminalCost", "SQPSettings",
    "ScenarioTree", "ScenarioTreeMPC", "ShipEnv", "Solution", "StageCost", "TerminalCost", "stage_cost",
]
__version__ = "0.1.0"
