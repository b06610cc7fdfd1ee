"""The simulated world (paper Section "Simulation"): obstacles (eq. obs), current map, wind,
missions, the baseline stage cost L and the gymnasium environment.

Imports only ``torchship.vessel``, torch, numpy and gymnasium.
"""

from torchship.environment.cost import StageCost, stage_cost
from torchship.environment.current import CurrentField
from torchship.environment.env import ShipEnv
from torchship.environment.mission import Mission
from torchship.environment.obstacles import Ellipse
from torchship.environment.wind import GaussMarkovWind

__all__ = ["Ellipse", "CurrentField", "GaussMarkovWind", "StageCost", "stage_cost", "Mission", "ShipEnv"]
