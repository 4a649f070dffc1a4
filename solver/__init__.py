"""The pair-graph refinement of MonoPair (paper section 3.6), torch-free: numpy + pyceres."""

from .problem import Formulation, Weighting
from .refine import RefineOptions, RefineSummary, refine
from .uncertainty import backproject_jacobian, location_sigma

__all__ = [
    "Formulation",
    "RefineOptions",
    "RefineSummary",
    "Weighting",
    "backproject_jacobian",
    "location_sigma",
    "refine",
]
