"""The plant's maths: eq. 1, its exact ZOH discretisation with a fractional input delay (eqs. 7-19), exact
integration for inputs changing at arbitrary instants, and the real world's deviations (:mod:`.effects`).

May import: the root (:mod:`canloop.paper`, :mod:`canloop.errors`). Imported by: nodes, sim, realtime, analysis.
The process that runs the plant in soft real time is :mod:`canloop.realtime.plant_process`.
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
