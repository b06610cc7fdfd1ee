"""Cybership II vessel model (paper Section "Vessel Model"): parameters, dynamics, RK4."""

from torchship.vessel.model import CyberShip2, VelocityField
from torchship.vessel.parameters import CyberShip2Params

__all__ = ["CyberShip2", "CyberShip2Params", "VelocityField"]
