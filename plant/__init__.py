"""The plant of eq. 1: continuous model, exact discretisation with a fractional input delay, exact integration.

The maths lives here; the process that runs the plant in soft real time lives in :mod:`canloop.plant.process`.
"""

from .model import (
    ContinuousPlant,
    discrete_parameters,
    fractional_delay_matrices,
    paper_plant,
    zoh,
)
from .integrator import PlantIntegrator

__all__ = [
    "ContinuousPlant",
    "PlantIntegrator",
    "discrete_parameters",
    "fractional_delay_matrices",
    "paper_plant",
    "zoh",
]
