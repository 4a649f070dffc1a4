"""``monopair loadtest``: target checks, metric differences, aggregation, and a real run
against ``monopair serve`` on a loopback port (small counts)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import cv2
import numpy as np
import pytest

from models.runtime import DEFAULT_MODEL
from monopair import cli
from monopair.loadtest import (
    Sample,
    check_target,
    counter_deltas,
    file_frame,
    latency_summary,
    multipart_body,
    parse_metrics,
    scene_frame,
    stage_breakdown,
    summarize,
    synthetic_frame,
)

REPO = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- target


@pytest.mark.parametrize(
    ("url", "base"),
    [
        ("http://127.0.0.1:8000/", "http://127.0.0.1:8000"),
        ("http://127.9.9.9:81", "http://127.9.9.9:81"),
        ("http://[::1]:8000", "http://[::1]:8000"),
        ("http://localhost:8000/api/", "http://localhost:8000/api"),
    ],
)
def test_loopback_targets_are_accepted_and_normalised(url: str, base: str) -> None:
    assert check_target(url) == base


@pytest.mark.parametrize(
    "url",
    [
        "http://10.0.0.5:8000",
        "http://192.168.1.20:8000",
        "http://172.16.0.1",
        "http://8.8.8.8",
        "http://example.com:8000",
        "http://localhost.example.com",
        "http://0.0.0.0:8000",
    ],
)
def test_non_loopback_targets_are_refused(url: str) -> None:
    with pytest.raises(ValueError, match="not a loopback address"):
        check_target(url)
    assert check_target(url, allow_remote=True) == url.rstrip("/")


def test_non_http_urls_are_refused() -> None:
    for url in ("ftp://127.0.0.1/x", "127.0.0.1:8000", "http://"):
        with pytest.raises(ValueError, match="not an http"):
            check_target(url)


def test_cli_refuses_a_remote_url_before_sending_anything(tmp_path, capsys) -> None:
    out = tmp_path / "out"
    rc = cli.main(["loadtest", "http://10.1.2.3:8000", "--requests", "1", "--out", str(out)])
    assert rc == 2
    assert "not a loopback address" in capsys.readouterr().err
    assert not out.exists()


def test_cli_reports_a_server_that_is_not_there(tmp_path, capsys) -> None:
    port = _free_port()  # nothing listens on it
    out = tmp_path / "out"
    args = ["loadtest", f"http://127.0.0.1:{port}", "--timeout", "0.5", "--out", str(out)]
    tic = time.monotonic()
    assert cli.main(args) == 2
    assert time.monotonic() - tic < 10
    assert "not ready" in capsys.readouterr().err
    assert not out.exists()


# ----------------------------------------------------------------------------- metrics

BEFORE = """\
# TYPE monopair_stage_seconds histogram
monopair_stage_seconds_bucket{stage="inference",le="+Inf"} 10.0
monopair_stage_seconds_count{stage="inference"} 10.0
monopair_stage_seconds_sum{stage="inference"} 0.5
monopair_stage_seconds_bucket{stage="pair_solve",le="+Inf"} 10.0
monopair_stage_seconds_count{stage="pair_solve"} 10.0
monopair_stage_seconds_sum{stage="pair_solve"} 0.02
# TYPE monopair_requests counter
monopair_requests_total{route="/v1/detect",status="200"} 10.0
"""
AFTER = """\
# TYPE monopair_stage_seconds histogram
monopair_stage_seconds_bucket{stage="inference",le="+Inf"} 14.0
monopair_stage_seconds_count{stage="inference"} 14.0
monopair_stage_seconds_sum{stage="inference"} 0.7
monopair_stage_seconds_bucket{stage="pair_solve",le="+Inf"} 10.0
monopair_stage_seconds_count{stage="pair_solve"} 10.0
monopair_stage_seconds_sum{stage="pair_solve"} 0.02
monopair_stage_seconds_bucket{stage="total",le="+Inf"} 4.0
monopair_stage_seconds_count{stage="total"} 4.0
monopair_stage_seconds_sum{stage="total"} 0.4
# TYPE monopair_requests counter
monopair_requests_total{route="/v1/detect",status="200"} 13.0
monopair_requests_total{route="/v1/detect",status="503"} 2.0
"""


def test_stage_breakdown_is_the_difference_between_scrapes() -> None:
    stages = stage_breakdown(parse_metrics(BEFORE), parse_metrics(AFTER))
    # inference: 4 new observations, 0.2 s more -> 50 ms each; pair_solve: nothing new
    assert set(stages) == {"inference", "total"}
    assert stages["inference"]["count"] == 4
    assert stages["inference"]["mean_ms"] == pytest.approx(50.0)
    assert stages["total"]["total_s"] == pytest.approx(0.4)  # absent before: counted from 0
    assert stages["total"]["mean_ms"] == pytest.approx(100.0)


def test_counter_deltas_by_label() -> None:
    deltas = counter_deltas(parse_metrics(BEFORE), parse_metrics(AFTER), "monopair_requests_total")
    assert deltas == {"route=/v1/detect,status=200": 3.0, "route=/v1/detect,status=503": 2.0}


# ----------------------------------------------------------------------------- aggregation


def test_latency_summary_percentiles_in_ms() -> None:
    summary = latency_summary([i / 1000 for i in range(1, 101)])  # 1..100 ms
    assert summary == {"p50": 50.5, "p95": 95.05, "p99": 99.01, "mean": 50.5, "max": 100.0}
    assert latency_summary([]) == {"p50": None, "p95": None, "p99": None, "mean": None, "max": None}


def test_summarize_counts_statuses_and_rates() -> None:
    samples = (
        [Sample(0.1 * i, 0.020, 200) for i in range(6)]
        + [Sample(0.7, 0.001, 503), Sample(0.8, 0.001, 503)]
        + [Sample(0.9, 0.050, 500), Sample(1.0, 30.0, 0, "timeout", lag_s=0.5)]
    )
    level = summarize(samples, concurrency=4, rate_rps=None, wall_s=2.0)
    assert level.requests == 10
    assert level.status_counts == {"200": 6, "500": 1, "503": 2, "timeout": 1}
    assert level.throughput_rps == 3.0  # 6 answers of 200 in 2 s
    assert level.answered_rps == 4.5  # 9 answers (the timeout is not one)
    assert level.rate_503 == 0.2
    assert level.error_rate == 0.2  # the 500 and the timeout
    assert level.timeouts == 1
    assert level.latency_ms["p50"] == pytest.approx(20.0)
    assert level.latency_all_ms["max"] == pytest.approx(50.0)
    # 10 sends from 0 s to 1.5 s (the last one 0.5 s late): 9 intervals in 1.5 s
    assert level.sent_rps == 6.0
    assert level.send_lag_ms["max"] == 500.0 and level.send_lag_ms["p50"] == 0.0


# ----------------------------------------------------------------------------- frames


def test_synthetic_frame_is_a_kitti_sized_deterministic_jpeg() -> None:
    frame = synthetic_frame(seed=3)
    image = cv2.imdecode(np.frombuffer(frame.image, np.uint8), cv2.IMREAD_COLOR)
    assert image.shape == (375, 1242, 3)
    assert frame.content_type == "image/jpeg"
    assert frame.calib.startswith("P2: 7.215377e+02")
    assert synthetic_frame(seed=3).image == frame.image
    assert synthetic_frame(seed=4).image != frame.image
    assert image.std() > 20  # a scene, not a flat canvas


def test_scene_frame_is_a_rendered_street_with_its_camera() -> None:
    frame = scene_frame(seed=4)
    image = cv2.imdecode(np.frombuffer(frame.image, np.uint8), cv2.IMREAD_COLOR)
    assert image.shape == (375, 1242, 3)
    assert frame.source == "scene:4"
    p2 = next(line for line in frame.calib.splitlines() if line.startswith("P2:"))
    assert float(p2.split()[1]) == pytest.approx(721.5377)  # KITTI's focal length
    assert scene_frame(seed=4).image == frame.image  # deterministic


def test_file_frame_reads_image_and_calib(tmp_path) -> None:
    png = tmp_path / "f.png"
    cv2.imwrite(str(png), np.full((20, 30, 3), 90, np.uint8))
    calib = tmp_path / "c.txt"
    calib.write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\nP2: 700 0 600 0 0 700 180 0 0 0 1 0\n")
    frame = file_frame(png, calib)
    assert frame.content_type == "image/png" and frame.source == str(png)
    assert "P2: 700" in frame.calib
    (tmp_path / "x.txt").write_text("hello")
    with pytest.raises(ValueError, match="not a JPEG or PNG"):
        file_frame(tmp_path / "x.txt", calib)
    with pytest.raises(ValueError, match="no P2 line"):
        file_frame(png, tmp_path / "x.txt")


def test_multipart_body_parses_back_to_the_fields() -> None:
    from email.parser import BytesParser
    from email.policy import HTTP

    frame = synthetic_frame()
    body, content_type = multipart_body(frame, [("refine", "false")])
    message = BytesParser(policy=HTTP).parsebytes(
        f"Content-Type: {content_type}\r\n\r\n".encode() + body
    )
    parts = {p.get_param("name", header="content-disposition"): p for p in message.iter_parts()}
    assert set(parts) == {"image", "calib", "refine"}
    assert parts["image"].get_content() == frame.image
    assert parts["image"].get_content_type() == "image/jpeg"
    assert parts["calib"].get_content().strip() == frame.calib
    assert parts["refine"].get_content().strip() == "false"


# ----------------------------------------------------------------------------- live


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def server():
    """``monopair serve`` on a free loopback port: 1 worker, 1 queue slot (503s come early)."""
    model = Path(os.environ.get("MONOPAIR_TEST_MODEL", DEFAULT_MODEL))
    if not model.is_file():
        pytest.skip(f"no model at {model} (set MONOPAIR_TEST_MODEL to an exported .onnx)")
    port = _free_port()
    cmd = [sys.executable, "-m", "service", "--host", "127.0.0.1", "--port", str(port)]
    cmd += ["--model", str(model), "--workers", "1", "--intra-op-threads", "1"]
    cmd += ["--queue-limit", "1", "--log-level", "warning"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    try:
        while True:
            if proc.poll() is not None:
                pytest.fail(f"server exited: {proc.stderr.read().decode()[-2000:]}")
            try:
                with urllib.request.urlopen(base + "/readyz", timeout=1) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            if time.monotonic() > deadline:
                pytest.fail("server not ready after 60 s")
            time.sleep(0.2)
        yield base
    finally:
        proc.terminate()
        proc.wait(timeout=20)


def test_loadtest_against_a_live_server(server: str, tmp_path) -> None:
    out = tmp_path / "load"
    args = ["loadtest", server, "--concurrency", "1,4", "--requests", "12", "--duration", "30"]
    assert cli.main([*args, "--warmup", "1", "--out", str(out)]) == 0
    report = json.loads((out / "loadtest.json").read_text())
    single, overload = report["levels"]
    assert [single["concurrency"], overload["concurrency"]] == [1, 4]
    assert report["frame"]["source"] == "scene:4"  # the default frame
    assert report["frame"]["status"] == 200
    if "MONOPAIR_TEST_MODEL" not in os.environ:  # the trained default model sees the cars
        assert report["frame"]["detections"] >= 3 and report["frame"]["pairs"] >= 1

    # one request at a time: every answer is a 200, and the server saw exactly those
    assert single["status_counts"] == {"200": 12}
    assert single["error_rate"] == 0.0 and single["rate_503"] == 0.0
    lat = single["latency_ms"]
    assert 0 < lat["p50"] <= lat["p95"] <= lat["p99"] <= lat["max"]
    assert single["throughput_rps"] == pytest.approx(12 / single["wall_s"], rel=1e-3)
    stages = single["server_stages"]
    assert stages["inference"]["count"] == 12
    assert stages["total"]["count"] == 12
    # the client's latency includes the server's total time (HTTP on top)
    assert lat["mean"] >= stages["total"]["mean_ms"]
    detect = single["server_counters"]["monopair_requests_total"]
    assert detect["route=/v1/detect,status=200"] == 12

    # 4 in flight against 1 worker + 1 queue slot: fast 503s, never an error or a timeout
    assert overload["requests"] == 12
    assert overload["status_counts"].get("503", 0) > 0
    assert set(overload["status_counts"]) <= {"200", "503"}
    assert overload["error_rate"] == 0.0 and overload["timeouts"] == 0
    assert overload["rate_503"] == pytest.approx(overload["status_counts"]["503"] / 12, abs=1e-4)
    assert overload["latency_all_ms"]["p50"] is not None

    png = cv2.imread(str(out / "loadtest.png"))
    assert png is not None and png.shape[0] > 200 and png.shape[1] > 400


def test_open_loop_rate_is_kept(server: str, tmp_path) -> None:
    out = tmp_path / "rate"
    # one client per arrival: the schedule must not wait on the server's latency (with 2
    # clients, answers slower than 0.2 s on a busy machine held the rate under 8 rps)
    args = ["loadtest", server, "--concurrency", "8", "--rate", "10", "--requests", "8"]
    assert cli.main([*args, "--warmup", "0", "--out", str(out)]) == 0
    (level,) = json.loads((out / "loadtest.json").read_text())["levels"]
    assert level["rate_rps"] == 10.0 and level["requests"] == 8
    # 8 arrivals 0.1 s apart: the last is due at 0.7 s, so the level lasts at least that
    assert level["wall_s"] >= 0.7
    assert level["sent_rps"] == pytest.approx(10.0, rel=0.25)  # the client kept the schedule
    assert level["status_counts"].get("200", 0) >= 1


def test_polite_clients_wait_retry_after(server: str, tmp_path) -> None:
    out = tmp_path / "polite"
    args = ["loadtest", server, "--concurrency", "4", "--requests", "200", "--duration", "2"]
    assert cli.main([*args, "--honor-retry-after", "--warmup", "0", "--out", str(out)]) == 0
    (level,) = json.loads((out / "loadtest.json").read_text())["levels"]
    # Retry-After is 1 s: in 2 s each of the 4 clients can meet at most 3 503s (at 0, 1, 2 s)
    assert 0 < level["status_counts"].get("503", 0) <= 12
    assert level["status_counts"].get("200", 0) >= 1
