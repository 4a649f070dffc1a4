"""models.cpu: which CPUs multiply int8 exactly, and so which sessions ask for exact products
by default (RuntimeOptions.exact_int8 None)."""

from models.cpu import cpu_facts, int8_products_saturate
from models.runtime import RuntimeOptions

LINE = "processor\t: {n}\nmodel name\t: AMD EPYC\nflags\t\t: fpu sse2 avx2 {extra}\n"
WITH_VNNI = "".join(LINE.format(n=n, extra="avx512f avx512_vnni") for n in range(2))
WITHOUT_VNNI = LINE.format(n=0, extra="avx512f")
NO_FLAGS = "processor\t: 0\nmodel name\t: Arm core\n"


def test_reports_say_whether_the_cpu_multiplies_int8_exactly():
    """The int8 file computes differently on x86 CPUs with and without VNNI: the report says
    which kind measured it, or None where /proc/cpuinfo gives no flags."""
    assert cpu_facts(WITH_VNNI) == {"model": "AMD EPYC", "vnni": True}
    assert cpu_facts(LINE.format(n=0, extra="avx_vnni"))["vnni"] is True
    assert cpu_facts(WITHOUT_VNNI)["vnni"] is False
    assert cpu_facts(NO_FLAGS) == {"model": "Arm core", "vnni": None}
    assert set(cpu_facts()) == {"model", "vnni"}


def test_only_x86_cpus_known_to_lack_vnni_saturate():
    assert int8_products_saturate("x86_64", WITHOUT_VNNI)
    assert int8_products_saturate("AMD64", WITHOUT_VNNI)
    assert not int8_products_saturate("x86_64", WITH_VNNI)
    assert not int8_products_saturate("aarch64", WITHOUT_VNNI)  # not ORT's x86 kernels
    assert not int8_products_saturate("x86_64", NO_FLAGS)  # unknown: the CPU's own kernels


def test_exact_int8_by_default_exactly_where_products_saturate():
    assert RuntimeOptions().exact_int8_active() is int8_products_saturate()
    assert RuntimeOptions(exact_int8=True).exact_int8_active() is True
    assert RuntimeOptions(exact_int8=False).exact_int8_active() is False
