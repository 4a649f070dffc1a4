"""bench/load_report.py: the target verdicts and the page it writes, from a crafted report."""

from __future__ import annotations

import copy
import importlib.util
import json
from pathlib import Path

import cv2
import pytest

REPO = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("load_report", REPO / "bench" / "load_report.py")
assert _spec is not None and _spec.loader is not None
load_report = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(load_report)


def _level(concurrency: int, rps: float, p50: float, p99: float, statuses: dict) -> dict:
    n = sum(statuses.values())
    lat = {"p50": p50, "p95": p99, "p99": p99, "mean": p50, "max": p99}
    return {
        "concurrency": concurrency,
        "rate_rps": None,
        "requests": n,
        "wall_s": n / rps,
        "throughput_rps": rps,
        "answered_rps": rps,
        "latency_ms": lat,
        "latency_all_ms": lat,
        "status_counts": statuses,
        "rate_503": statuses.get("503", 0) / n,
        "error_rate": 0.0,
        "timeouts": statuses.get("timeout", 0),
        "sent_rps": rps,
        "send_lag_ms": {"p50": 0.0, "p95": 0.0, "p99": 0.0, "mean": 0.0, "max": 0.0},
        "server_stages": {
            "inference": {"count": n, "total_s": n * 0.04, "mean_ms": 40.0},
            "total": {"count": n, "total_s": n * 0.05, "mean_ms": 50.0},
        },
        "server_counters": {},
    }


def _report() -> dict:
    levels = [
        _level(1, 18.0, 52.0, 60.0, {"200": 100}),
        _level(2, 21.0, 90.0, 100.0, {"200": 100}),
        _level(16, 23.0, 380.0, 420.0, {"200": 60, "503": 40}),
    ]
    over = _level(64, 23.0, 390.0, 430.0, {"200": 500, "503": 1500})
    report = {
        "generated": "2026-01-01 00:00 UTC",
        "command": "python bench/load_report.py",
        "default_model": True,
        "quick": False,
        "machine": {"cpu": "x", "cores": 2, "python": "3.11", "load_average_at_start": [0.1]},
        "model": {"path": "monopair_lite.onnx", "sha256": "ab" * 32},
        "settings": {
            "workers": 1,
            "intra_op_threads": 2,
            "cpus": 2,
            "queue_limit": 8,
            "request_timeout_s": 10.0,
        },
        "single": levels[0],
        "levels": levels,
        "ort_alone": {"workers": 1, "intra_op_threads": 2, "throughput_rps": 25.0, "mean_ms": 40.0},
        "saturation_rps": 23.0,
        "background_cpu": {"single": 0.01, "levels": 0.02, "ort_alone": 0.0, "overload": 0.03},
        "overload": {
            "rate_rps": 92.0,
            "level": over,
            "rss_mb": [(0.1 * i, 200.0 + (0.5 if i % 2 else 0.0)) for i in range(100)],
            "rss_before_mb": 199.0,
            "rss_after_mb": 200.5,
        },
    }
    report["plans"] = [load_report._plan_row(report)]
    return report


def _verdicts(report: dict) -> dict[str, bool]:
    return {name: met for name, _, met in load_report.targets(report)}


def test_targets_met_and_missed() -> None:
    report = _report()
    verdicts = _verdicts(report)
    # 23 of 25/s is 92%: within 10%; p99 at 2 = 100 <= 2 x 52; overload clean and flat
    assert all(verdicts.values()), verdicts

    slow = copy.deepcopy(report)
    slow["saturation_rps"] = 22.0  # 88%
    assert not _verdicts(slow)["throughput at saturation within 10% of ORT alone"]

    queued = copy.deepcopy(report)
    queued["levels"][1]["latency_ms"]["p99"] = 105.0  # > 2 x 52
    assert not _verdicts(queued)["p99 at concurrency 2 <= 2x single-stream p50"]

    broken = copy.deepcopy(report)
    broken["overload"]["level"]["status_counts"]["500"] = 1
    assert not _verdicts(broken)["4x overload: no 500s"]

    late = copy.deepcopy(report)
    late["overload"]["level"]["latency_all_ms"]["max"] = 12500.0  # past the 10 s deadline + 1
    assert not _verdicts(late)["4x overload: no timeouts past the deadline"]

    leaking = copy.deepcopy(report)
    leaking["overload"]["rss_mb"] = [(0.1 * i, 200.0 + 0.5 * i) for i in range(100)]
    growth = load_report.rss_growth(leaking["overload"]["rss_mb"])
    assert growth["second_half_growth_mb"] == pytest.approx(24.5)
    assert not _verdicts(leaking)["4x overload: memory flat over the run"]


def test_page_and_plot_from_a_saved_report(tmp_path) -> None:
    report = _report()
    report["saturation_rps"] = 20.0  # 80%: the page must say so
    saved = tmp_path / "r.json"
    saved.write_text(json.dumps(report))
    doc, img = tmp_path / "load.md", tmp_path / "img" / "load.png"
    assert load_report.main(["--from-json", str(saved), "--doc", str(doc), "--img", str(img)]) == 0
    page = doc.read_text()
    assert "![latency, throughput and RSS](img/load.png)" in page
    assert "| 16 | 100 | 23.00 | 380.0 | 420.0 | 420.0 | 40.0% |" in page
    assert (
        "| throughput at saturation within 10% of ORT alone | 20.00 vs 25.00 req/s (80%) |" in page
    )
    assert "**no**" in page and "Provisional" not in page
    assert "| inference | 40.00 | 80% |" in page  # 40 of the 50 ms total
    picture = cv2.imread(str(img))
    assert picture is not None and picture.shape[1] > 1000


def test_provisional_banner_for_another_model() -> None:
    report = _report() | {"default_model": False, "quick": True}
    page = load_report.render_markdown(report, "img/load.png")
    assert "> **Provisional**: measured with `monopair_lite.onnx`, not the embedded" in page
    assert "`--quick` counts" in page


def test_busy_cores_mark_the_page_skewed() -> None:
    report = _report()
    assert "Provisional" not in load_report.render_markdown(report, "img/load.png")
    report["background_cpu"]["levels"] = 0.45  # a training run took the cores meanwhile
    page = load_report.render_markdown(report, "img/load.png")
    assert "other processes used up to 45% of the cores (during levels)" in page
    assert "levels 45%" in page


def test_background_cpu_counts_other_processes_only(monkeypatch: pytest.MonkeyPatch) -> None:
    # Known /proc readings: 1,000 ticks elapse on all CPUs, 600 of them busy, 250 of
    # those spent by the watched process. Background = (600 - 250) / 1000.
    cpu = iter([(4_000, 10_000), (4_600, 11_000)])
    own = iter([100, 350])
    monkeypatch.setattr(load_report, "_cpu_ticks", lambda: next(cpu))
    monkeypatch.setattr(load_report, "_process_ticks", lambda pid: next(own))
    with load_report.BackgroundCpu(1234) as others:
        pass
    assert others.own_share == 0.25
    assert others.share == 0.35


def test_background_cpu_sees_this_process_spin() -> None:
    import os
    import time

    with load_report.BackgroundCpu(os.getpid()) as others:
        stop = time.process_time() + 0.3
        while time.process_time() < stop:  # this process busy
            pass
    assert others.own_share > 0.0  # the spin was read from /proc as ours
    assert 0.0 <= others.share <= 1.0
