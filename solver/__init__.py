"""The pair-graph refinement of MonoPair (paper section 3.6), torch-free: numpy + pyceres."""

import faulthandler

import pyceres  # noqa: F401  (imported first for the handler below)

# Importing pyceres installs glog's fatal-signal handler over Python's faulthandler, which
# hides the Python stack of a native crash (SIGSEGV, SIGABRT from a corrupted heap, ...).
# Where faulthandler was on (pytest, -X faulthandler) it is armed again (enable() alone is a
# no-op while it believes it is on), so a crash prints every thread's Python stack.
if faulthandler.is_enabled():
    faulthandler.disable()
    faulthandler.enable(all_threads=True)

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
