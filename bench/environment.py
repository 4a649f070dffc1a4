"""The libraries a measured number depends on, recorded beside it.

The same model file scores differently under other library versions. OpenCV 5.1's bilinear
``warpAffine`` (the letterbox) differs from 4.14's by up to 5 grey levels on 11% of a real
frame's input pixels (PNG decoding is identical), and that moved stage 13's int8 file's
real-frame Car 2D@0.7 from 7.00 to 5.00 (one car in 11 frames); ONNX Runtime 1.24 and 1.32
gave identical numbers. A report is comparable only with one measured under the same versions.

The CPU reaches an int8 file's numbers too, unless its products are exact
(``models.cpu``; ``cpu_facts`` records the CPU beside each report).
"""

from __future__ import annotations

import argparse
import platform
from importlib.metadata import PackageNotFoundError, version

# distributions whose behaviour reaches the numbers: decoding and letterboxing (OpenCV),
# inference (ONNX Runtime), decoding and evaluation (numpy)
MEASURED_WITH = ("numpy", "onnxruntime", "opencv-python-headless")


def library_versions() -> dict[str, str]:
    """Python and each ``MEASURED_WITH`` distribution's installed version ("absent" if none)."""
    out = {"python": platform.python_version()}
    for name in MEASURED_WITH:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "absent"
    return out


# --exact-int8 auto | on | off: RuntimeOptions.exact_int8 None (exact where int8 products
# would saturate, models.cpu), True, False
EXACT_INT8_CHOICES: dict[str, bool | None] = {"auto": None, "on": True, "off": False}


def add_exact_int8_argument(
    parser: argparse.ArgumentParser, flag: str = "--exact-int8", whose: str = "the model's"
) -> None:
    """``flag`` {auto, on, off} (default auto), parsed to RuntimeOptions.exact_int8's value."""
    parser.add_argument(
        flag,
        choices=EXACT_INT8_CHOICES,
        default="auto",
        help=f"{whose} int8 products: exact (on), the CPU's own kernels (off), or exact where "
        "those would saturate, an x86 CPU without VNNI (auto, the service's default)",
    )
