"""The plant: parameters, nonlinear equations, linearisation. Pure, no I/O."""

from pendctl.model.linear import linearise
from pendctl.model.params import FrictionParams, PlantParams
from pendctl.model.plant import Plant

__all__ = ["FrictionParams", "Plant", "PlantParams", "linearise"]
