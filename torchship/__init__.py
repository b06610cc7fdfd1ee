"""torchship: Q-learning with a differentiable scenario-tree robust MPC for Cybership II."""

from torchship.vessel import CyberShip2, CyberShip2Params

__all__ = ["CyberShip2", "CyberShip2Params"]
__version__ = "0.1.0"
