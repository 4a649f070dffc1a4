"""What the CPU does to an int8 model's numbers: whether its int8 products are exact.

ONNX Runtime multiplies uint8 activations by int8 weights exactly with VNNI (``vpdpbusd``);
x86 CPUs without it sum each pair of products into a saturating int16 (``vpmaddubsw``), and a
pair of large products clips. The served int8 file then scores lower (README, "The int8
file's numbers depend on the CPU"), unless the session asks for exact products
(``RuntimeOptions.exact_int8``, which by default does so exactly there).
"""

from __future__ import annotations

import functools
import platform

X86_MACHINES = ("x86_64", "AMD64", "i386", "i686")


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


@functools.cache  # the CPU does not change under a process: /proc/cpuinfo is read once
def int8_products_saturate(machine: str | None = None, cpuinfo: str | None = None) -> bool:
    """Whether ONNX Runtime's int8 kernels saturate here: an x86 CPU known to lack VNNI
    (``machine``: ``platform.machine()``'s; ``cpuinfo``: ``/proc/cpuinfo``'s text)."""
    machine = platform.machine() if machine is None else machine
    return machine in X86_MACHINES and cpu_facts(cpuinfo)["vnni"] is False
