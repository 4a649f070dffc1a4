"""The libraries a measured number depends on, recorded beside it.

The same model file scores differently under other library versions. OpenCV 5.1's bilinear
``warpAffine`` (the letterbox) differs from 4.14's by up to 5 grey levels on 11% of a real
frame's input pixels (PNG decoding is identical), and that moved stage 13's int8 file's
real-frame Car 2D@0.7 from 7.00 to 5.00 (one car in 11 frames); ONNX Runtime 1.24 and 1.32
gave identical numbers. A report is comparable only with one measured under the same versions.

The CPU reaches the int8 file's numbers too. ONNX Runtime multiplies uint8 activations by
int8 weights exactly with VNNI (``vpdpbusd``); x86 CPUs without it sum each pair of products
into a saturating int16 (``vpmaddubsw``), and a pair of large products clips. The served
int8 file (unfactored, sha256 324b5e08) measured a Car moderate + hard BEV/3D sum of
108.12 / 112.70 (refinement off / on) on all of rendered val on an AMD EPYC without VNNI,
and 112.28 / 114.68 on one with AVX-512 VNNI, same data and library versions.
"""

from __future__ import annotations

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


def cpu_facts(cpuinfo: str | None = None) -> dict[str, str | bool | None]:
    """The CPU's model name and whether it has an int8 dot-product instruction (VNNI, in its
    AVX-512 or AVX form): from ``/proc/cpuinfo`` (or ``cpuinfo``'s text); None where unknown."""
    model = platform.processor() or platform.machine()
    if cpuinfo is None:
        try:
            with open("/proc/cpuinfo", encoding="utf-8") as fh:
                cpuinfo = fh.read()
        except OSError:
            return {"model": model, "vnni": None}
    fields: dict[str, str] = {}
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    flags = fields.get("flags", "").split()
    return {
        "model": fields.get("model name", model),
        "vnni": bool({"avx512_vnni", "avx_vnni"} & set(flags)) if flags else None,
    }
