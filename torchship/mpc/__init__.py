"""Differentiable scenario-tree robust MPC (paper eq. MPC): the tree, theta, the NLP, its SQP
(the QP defined in cvxpy, solved by a Riccati interior point) and the IPOPT fallback."""

from torchship.mpc.backends.riccati import RiccatiSettings
from torchship.mpc.controller import MPCSolveError, MPCSolveWarning, ScenarioTreeMPC
from torchship.mpc.observer import CurrentObserver, PredictionErrorObserver
from torchship.mpc.parameters import MPCParameters, NeuralTerminalCost, QuadraticTerminalCost, TerminalCost
from torchship.mpc.solution import Solution, SolveStats
from torchship.mpc.sqp import SQPSettings
from torchship.mpc.tree import Branch, ScenarioTree

__all__ = [
    "Branch", "MPCParameters", "MPCSolveError", "MPCSolveWarning", "NeuralTerminalCost",
    "CurrentObserver", "PredictionErrorObserver", "QuadraticTerminalCost", "RiccatiSettings", "SQPSettings", "ScenarioTree",
    "ScenarioTreeMPC", "Solution", "SolveStats", "TerminalCost",
]
