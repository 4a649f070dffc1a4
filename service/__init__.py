"""The MonoPair inference service (FastAPI): ``create_app(settings)``, run by ``monopair serve``.

Importing it loads FastAPI, ONNX Runtime and the solver, never torch.
"""

from .app import create_app
from .settings import ServiceSettings

__all__ = ["ServiceSettings", "create_app"]
