"""The inference service through a real uvicorn server on a loopback port (httpx, websockets).

The model is the default one (``MONOPAIR_TEST_MODEL`` overrides it). Accuracy is not this
file's business: answers are compared with the library call on the same image.
"""

from __future__ import annotations

import base64
import concurrent.futures as cf
import contextlib
import ctypes
import ctypes.util
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import types
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
import uvicorn

from kitti.io import parse_camera, parse_label_line
from models.cpu import int8_products_saturate
from models.layout import CLASSES
from models.runtime import DEFAULT_MODEL, RuntimeOptions
from monopair.images import decode_image
from monopair.pipeline import Detector, PipelineOptions
from monopair.serialize import result_to_dict
from service import ServiceSettings, create_app
from service.access import JsonFormatter
from service.schemas import DetectResponse, StreamAnswer
from service.server import uvicorn_config
from service.settings import available_cpus as service_cpus
from service.settings import cgroup_cpu_limit, plan_threads

REPO = Path(__file__).resolve().parents[1]
STAGES = {
    "upload_read", "queue_wait", "image_decode", "preprocess", "inference", "head_decode",
    "pair_solve", "serialize", "total",
}  # fmt: skip
KITTI_CALIB = """P0: 7.215377e+02 0.000000e+00 6.095593e+02 0.000000e+00 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
P1: 7.215377e+02 0.000000e+00 6.095593e+02 -3.875744e+02 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
P2: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03
P3: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03
R0_rect: 9.999239e-01 9.837760e-03 -7.445048e-03 -9.869795e-03 9.999421e-01 -4.278459e-03 7.402527e-03 4.351614e-03 9.999631e-01
Tr_velo_to_cam: 7.533745e-03 -9.999714e-01 -6.166020e-04 -4.069766e-03 1.480249e-02 7.280733e-04 -9.998902e-01 -7.631618e-02 9.998621e-01 7.523790e-03 1.480755e-02 -2.717806e-01
Tr_imu_to_velo: 9.999976e-01 7.553071e-04 -2.035826e-03 -8.086759e-01 -7.854027e-04 9.998898e-01 -1.482298e-02 3.195559e-01 2.024406e-03 1.482454e-02 9.997848e-01 -7.997605e-01
"""
PINHOLE = {"fx": "721.5377", "fy": "721.5377", "cx": "609.5593", "cy": "172.854"}
ALL_CLASSES_OPTIONS = {"score_threshold": "0"}  # threshold 0: always the full top-K


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="session")
def model_path() -> Path:
    """The default model, or ``MONOPAIR_TEST_MODEL``; skip (saying so) when neither exists."""
    path = Path(os.environ.get("MONOPAIR_TEST_MODEL", DEFAULT_MODEL))
    if not path.is_file():
        pytest.skip(f"model {path} not found (set MONOPAIR_TEST_MODEL to an ONNX export)")
    return path


@pytest.fixture(scope="session")
def library(model_path: Path) -> Detector:
    """The library call the service must agree with (same thread settings as the servers).

    Created on a throwaway thread, as the service does: ORT's denormal-as-zero option sets
    flush-to-zero on the creating thread, which would change float maths (and hypothesis)
    in the test process's main thread."""
    options = RuntimeOptions(intra_op_threads=1, allow_spinning=False)
    with cf.ThreadPoolExecutor(1) as loader:
        return loader.submit(Detector, model_path, options).result()


def street_frame(seed: int = 0, size: tuple[int, int] = (1242, 375)) -> np.ndarray:
    """A KITTI-sized RGB frame drawn with OpenCV: sky, road, lane marks and boxy cars."""
    width, height = size
    rng = np.random.default_rng(seed)
    image = np.zeros((height, width, 3), np.uint8)
    horizon = int(height * 0.45)
    for y in range(horizon):
        image[y] = (150 + y * 60 // horizon, 180, 220)
    image[horizon:] = (90, 90, 95)
    for x in range(0, width, 160):
        cv2.line(image, (width // 2, horizon), (x, height), (230, 230, 230), 2)
    for _ in range(4):
        x, w = int(rng.integers(50, width - 250)), int(rng.integers(60, 200))
        y, h = int(rng.integers(horizon - 20, height - 120)), int(rng.integers(40, 110))
        color = tuple(int(c) for c in rng.integers(20, 230, 3))
        cv2.rectangle(image, (x, y), (x + w, y + h), color, -1)
        cv2.rectangle(image, (x + 8, y + 6), (x + w - 8, y + h // 3), (40, 50, 60), -1)
    noise = rng.normal(0, 4, image.shape)
    return np.clip(image + noise, 0, 255).astype(np.uint8)


def encode(image: np.ndarray, ext: str = ".png") -> bytes:
    ok, buf = cv2.imencode(ext, cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    assert ok
    return buf.tobytes()


@pytest.fixture(scope="module")
def frame_png() -> bytes:
    return encode(street_frame(0), ".png")


@pytest.fixture(scope="module")
def frame_jpg() -> bytes:
    return encode(street_frame(1), ".jpg")


class LiveServer:
    """uvicorn serving ``create_app(settings)`` on 127.0.0.1 in a background thread."""

    def __init__(self, settings: ServiceSettings) -> None:
        self.app = create_app(settings)
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        config = uvicorn_config(self.app, settings, log_level="warning")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(
            target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True
        )

    def __enter__(self) -> LiveServer:
        self.thread.start()
        deadline = time.monotonic() + 30
        while not self.server.started:
            assert time.monotonic() < deadline, "uvicorn did not start"
            time.sleep(0.01)
        return self

    def wait_ready(self) -> LiveServer:
        deadline = time.monotonic() + 60
        while httpx.get(self.url + "/readyz").status_code != 200:
            assert time.monotonic() < deadline, "model never became ready"
            time.sleep(0.05)
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(30)
        self.sock.close()


def settings_for(model: Path, **overrides: Any) -> ServiceSettings:
    base: dict[str, Any] = {
        "model_path": model,
        "workers": 1,
        "intra_op_threads": 1,
        "warmup_runs": 1,
        "max_upload_bytes": 2 << 20,
        "max_pixels": 2_000_000,
        "stream_queue_frames": 2,
    }
    return ServiceSettings(**(base | overrides))


@pytest.fixture(scope="module")
def server(model_path: Path) -> Iterator[LiveServer]:
    with LiveServer(settings_for(model_path)) as live:
        yield live.wait_ready()


@pytest.fixture(scope="module")
def client(server: LiveServer) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url, timeout=30) as http:
        yield http


def post_detect(
    http: httpx.Client,
    image: bytes | None,
    fields: dict[str, str] | None = None,
    files: dict[str, Any] | None = None,
    **kwargs: Any,
) -> httpx.Response:
    upload = (
        {"image": ("frame.png", image, "application/octet-stream")} if image is not None else {}
    )
    return http.post("/v1/detect", data=fields or {}, files=upload | (files or {}), **kwargs)


def library_dict(library: Detector, data: bytes, calib_text: str, **options: Any) -> dict:
    result = library.detect(
        decode_image(data), parse_camera(calib_text), PipelineOptions(**options)
    )
    return comparable(result_to_dict(result, library.classes))


def comparable(body: dict) -> dict:
    """A result without what differs between two runs by design: times and service fields."""
    kept = {k: v for k, v in body.items() if k not in ("timings_ms", "model", "frame", "dropped")}
    if kept.get("refinement"):
        kept["refinement"] = {k: v for k, v in kept["refinement"].items() if not k.endswith("_s")}
    return kept


def metric_value(text: str, name: str, labels: str = "") -> float:
    """A sample's value from Prometheus text (0 when absent)."""
    prefix = f"{name}{{{labels}}} " if labels else f"{name} "
    for line in text.splitlines():
        if line.startswith(prefix):
            return float(line[len(prefix) :])
    return 0.0


# ----------------------------------------------------------------------------- detect


def test_multipart_detect_equals_library_call(
    client: httpx.Client, library: Detector, frame_png: bytes, model_path: Path
) -> None:
    calib_file = {"calib": ("000000.txt", KITTI_CALIB.encode(), "text/plain")}
    response = post_detect(
        client, frame_png, ALL_CLASSES_OPTIONS, calib_file, headers={"X-Request-ID": "frame-0"}
    )
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "application/json"
    assert response.headers["x-request-id"] == "frame-0"
    body = response.json()
    expected = library_dict(library, frame_png, KITTI_CALIB, score_threshold=0.0)
    assert expected["detections"], "threshold 0 must give the full top-K"
    assert comparable(body) == expected
    DetectResponse.model_validate(body)  # the documented schema is what is sent
    assert body["image_size"] == {"width": 1242, "height": 375}
    assert body["model"]["name"] == model_path.name
    assert body["model"]["layout_hash"] == library.layout.hash
    timings = body["timings_ms"]
    assert set(timings) == STAGES
    assert all(v >= 0 for v in timings.values())
    inner = sum(v for k, v in timings.items() if k != "total")
    assert timings["total"] >= inner * 0.99
    header = dict(
        (part.split(";dur=")[0].strip(), float(part.split(";dur=")[1]))
        for part in response.headers["server-timing"].split(",")
    )
    assert header == pytest.approx(timings, abs=1e-3)


def test_json_variant_with_pinhole_fields_equals_library(
    client: httpx.Client, library: Detector, frame_jpg: bytes
) -> None:
    payload = {
        "image": "data:image/jpeg;base64," + base64.b64encode(frame_jpg).decode(),
        "fx": 721.5377,
        "fy": 721.5377,
        "cx": 609.5593,
        "cy": 172.854,
        "score_threshold": 0.0,
        "refine": False,
    }
    response = client.post("/v1/detect", json=payload)
    assert response.status_code == 200, response.text
    K = "721.5377 0 609.5593 0 721.5377 172.854 0 0 1"
    expected = library_dict(library, frame_jpg, K, score_threshold=0.0, refine=False)
    body = response.json()
    assert comparable(body) == expected
    assert body["refinement"] is None
    assert not any(d["refined"] for d in body["detections"])


def test_k_as_json_equals_pinhole_fields(client: httpx.Client, frame_png: bytes) -> None:
    K = json.dumps([[721.5377, 0, 609.5593], [0, 721.5377, 172.854], [0, 0, 1]])
    by_k = post_detect(client, frame_png, {"K": K, "refine": "false"}).json()
    by_fields = post_detect(client, frame_png, PINHOLE | {"refine": "false"}).json()
    assert comparable(by_k) == comparable(by_fields)


def test_kitti_output_parses_with_the_project_reader(
    client: httpx.Client, frame_png: bytes
) -> None:
    fields = PINHOLE | ALL_CLASSES_OPTIONS
    text = post_detect(client, frame_png, fields | {"format": "kitti"})
    assert text.status_code == 200
    assert text.headers["content-type"].startswith("text/plain")
    assert set(text.headers["server-timing"].split(", ")[0].split(";")[:1]) == {"upload_read"}
    rows = [parse_label_line(line, "response", n) for n, line in enumerate(text.text.splitlines())]
    detections = post_detect(client, frame_png, fields).json()["detections"]
    assert len(rows) == len(detections) > 0
    for row, det in zip(rows, detections, strict=True):
        assert row.type == det["type"] and row.type in CLASSES
        assert row.location == pytest.approx(det["location"], abs=0.006)
        assert row.dims == pytest.approx([det["dimensions"][k] for k in "hwl"], abs=0.006)
        assert row.score == pytest.approx(det["score"], abs=1e-4)


# ----------------------------------------------------------------------------- bad input


def png_header_claiming(width: int, height: int) -> bytes:
    """A PNG signature + valid IHDR declaring a huge image (a decompression bomb's header)."""
    ihdr = b"IHDR" + width.to_bytes(4, "big") + height.to_bytes(4, "big") + bytes([8, 2, 0, 0, 0])
    crc = zlib.crc32(ihdr).to_bytes(4, "big")
    return b"\x89PNG\r\n\x1a\n" + (13).to_bytes(4, "big") + ihdr + crc + b"\0\0\0\0" * 8


def _deep(n: int) -> str:
    return "[" * n + "]" * n


BAD_REQUESTS: list[tuple[str, dict[str, Any], int, str, str | None]] = [
    # (what, request, status, error code, field)
    ("not an image", {"image": b"hello, I am text" * 10}, 415, "unsupported_media_type", "image"),
    ("gif", {"image": b"GIF89a" + b"\0" * 100}, 415, "unsupported_media_type", "image"),
    ("empty image", {"image": b""}, 400, "bad_request", "image"),
    ("truncated png", {"image": "truncated_png"}, 422, "invalid_image", "image"),
    ("corrupt jpeg", {"image": b"\xff\xd8\xff\xe0" + b"\x13" * 2000}, 422, "invalid_image", "image"),
    ("tiny image", {"image": "tiny_png"}, 422, "invalid_image", "image"),
    ("bomb header", {"image": png_header_claiming(40000, 40000)}, 413, "too_large", "image"),
    ("bomb", {"image": "bomb_png"}, 413, "too_large", "image"),
    ("no intrinsics", {"fields": {}}, 422, "missing_intrinsics", "calib"),
    ("bad calib", {"fields": {"calib": "P2: 1 2 x"}}, 422, "invalid_intrinsics", "calib"),
    ("calib no P2", {"fields": {"calib": "P0: " + "1 " * 12}}, 422, "invalid_intrinsics", "calib"),
    ("calib 7 numbers", {"fields": {"calib": "1 2 3 4 5 6 7"}}, 422, "invalid_intrinsics", "calib"),
    ("P2 zero focal", {"fields": {"calib": "0 0 600 0 0 700 170 0 0 0 1 0"}}, 422,
     "invalid_intrinsics", "calib"),
    ("K not json", {"fields": {"K": "[[1, 2"}}, 422, "invalid_field", "K"),
    ("K 2x2", {"fields": {"K": "[[1, 0], [0, 1]]"}}, 422, "invalid_intrinsics", "K"),
    ("K last row", {"fields": {"K": "[[700,0,600],[0,700,170],[0,1,1]]"}}, 422,
     "invalid_intrinsics", "K"),
    ("fx nan", {"fields": PINHOLE | {"fx": "nan"}}, 422, "invalid_intrinsics", "fx"),
    ("fy inf", {"fields": PINHOLE | {"fy": "inf"}}, 422, "invalid_intrinsics", "fy"),
    ("fx zero", {"fields": PINHOLE | {"fx": "0"}}, 422, "invalid_intrinsics", "fx"),
    ("fy negative", {"fields": PINHOLE | {"fy": "-700"}}, 422, "invalid_intrinsics", "fy"),
    ("fx text", {"fields": PINHOLE | {"fx": "wide"}}, 422, "invalid_field", "fx"),
    ("cx far out", {"fields": PINHOLE | {"cx": "5000"}}, 422, "invalid_intrinsics", "cx"),
    ("cy far out", {"fields": PINHOLE | {"cy": "-400"}}, 422, "invalid_intrinsics", "cy"),
    ("missing cy", {"fields": {k: PINHOLE[k] for k in ("fx", "fy", "cx")}}, 422,
     "invalid_intrinsics", "cy"),
    ("two sources", {"fields": PINHOLE | {"calib": KITTI_CALIB}}, 422, "invalid_intrinsics", None),
    ("unknown field", {"fields": PINHOLE | {"colour": "red"}}, 422, "unknown_field", "colour"),
    ("unknown query", {"fields": PINHOLE, "params": {"colour": "red"}}, 422, "unknown_field",
     "colour"),
    ("query conflicts with field", {"fields": PINHOLE | {"format": "json"},
                                    "params": {"format": "kitti"}}, 422, "conflicting_field",
     "format"),
    ("query option invalid", {"fields": PINHOLE, "params": {"score_threshold": "7"}}, 422,
     "invalid_field", "score_threshold"),
    # issue 15: one rule for every intrinsics source, nesting, PNG headers, multipart framing
    ("K nested 5000 deep", {"fields": {"K": _deep(5000)}}, 422, "invalid_field", "K"),
    ("json K nested 5000 deep", {"json_image": True, "json": {"K": _deep(5000)}}, 422,
     "invalid_field", "K"),
    ("K lower-left entry", {"fields": {"K": "[[721,0,609],[300,721,172],[0,0,1]]"}}, 422,
     "invalid_intrinsics", "K"),
    ("calib K lower-left entry", {"fields": {"calib": "721 0 609 300 721 172 0 0 1"}}, 422,
     "invalid_intrinsics", "calib"),
    ("P2 with P[2,2] = -1", {"fields": {"calib": "P2: 721 0 609 44 0 721 172 0 0 0 -1 0"}}, 422,
     "invalid_intrinsics", "calib"),
    ("P2 translation 9e6", {"fields": {"calib": "P2: 721 0 609 9e6 0 721 172 9e6 0 0 1 0"}}, 422,
     "invalid_intrinsics", "calib"),
    ("png magic + random bytes", {"image": b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4}, 422,
     "invalid_image", "image"),
    ("png 1100000 x 1 (decoder limit)", {"image": png_header_claiming(1_100_000, 1)}, 422,
     "invalid_image", "image"),
    ("multipart without closing boundary", {"raw": "unclosed_multipart",
                                            "content_type": "multipart/form-data; boundary=b"},
     400, "bad_request", None),
    ("threshold > 1", {"fields": PINHOLE | {"score_threshold": "2"}}, 422, "invalid_field",
     "score_threshold"),
    ("depth scale 0", {"fields": PINHOLE | {"depth_scale": "0"}}, 422, "invalid_field",
     "depth_scale"),
    ("depth scale 5", {"json": {"image": "a", **PINHOLE, "depth_scale": 5}}, 422,
     "invalid_field", "depth_scale"),
    ("format xml", {"fields": PINHOLE | {"format": "xml"}}, 422, "invalid_field", "format"),
    ("refine maybe", {"fields": PINHOLE | {"refine": "maybe"}}, 422, "invalid_field", "refine"),
    ("no image", {"image": None, "fields": PINHOLE}, 422, "missing_field", "image"),
    ("image as text", {"image": None, "fields": PINHOLE | {"image": "abc"},
                       "files": {"calib": ("c", b"1 0 1 0 1 1 0 0 1", "text/plain")}}, 422,
     "not_a_file", "image"),
    ("calib not utf-8", {"files": {"calib": ("c.txt", b"\xff\xfe\x00P2", "text/plain")}}, 422,
     "invalid_field", "calib"),
    ("over the limit", {"image": "huge"}, 413, "too_large", None),
    ("over the limit, chunked", {"raw": "huge_chunked"}, 413, "too_large", None),
    ("empty body", {"raw": b""}, 400, "bad_request", None),
    ("text/plain body", {"raw": b"P2: 1 2 3", "content_type": "text/plain"}, 415,
     "unsupported_media_type", None),
    ("bad multipart", {"raw": b"--x\r\nnonsense", "content_type": "multipart/form-data"}, 400,
     "bad_request", None),
    ("json not json", {"raw": b"{image:", "content_type": "application/json"}, 400,
     "bad_request", None),
    ("json array", {"raw": b"[1, 2]", "content_type": "application/json"}, 400, "bad_request",
     None),
    ("json bad base64", {"json": {"image": "***", **PINHOLE}}, 422, "invalid_image", "image"),
    ("json no image", {"json": dict(PINHOLE)}, 422, "missing_field", "image"),
    ("json unknown", {"json": {"image": "a", "fx": 1, "extra": 1}}, 422, "unknown_field", "extra"),
    ("json empty image", {"json": {"image": "", **PINHOLE}}, 422, "invalid_field", "image"),
]  # fmt: skip


def _bad_request(
    http: httpx.Client, spec: dict[str, Any], good_png: bytes, limit: int
) -> httpx.Response:
    specials = {
        "truncated_png": good_png[: len(good_png) // 2],
        "tiny_png": encode(np.zeros((4, 4, 3), np.uint8)),
        "bomb_png": encode(np.zeros((1500, 1500, 3), np.uint8)),  # 2.25 MP > 2 MP, ~10 KB
        "huge": b"\x89PNG\r\n\x1a\n" + b"\0" * (limit + 100_000),
        "unclosed_multipart": (
            b"--b\r\nContent-Disposition: form-data; name=image; filename=a.png\r\n\r\n"
            + good_png
            + b"\r\n--b\r\nContent-Disposition: form-data; name=fx\r\n\r\n700\r\n"
        ),
    }
    if "raw" in spec:
        raw = spec["raw"]
        if raw == "huge_chunked":  # no Content-Length: the limit must bite while reading

            def chunks() -> Iterator[bytes]:
                boundary = b"--b\r\nContent-Disposition: form-data; name=image; filename=a\r\n\r\n"
                yield boundary
                for _ in range(limit // 65536 + 4):
                    yield b"\0" * 65536

            return http.post(
                "/v1/detect",
                content=chunks(),
                headers={"Content-Type": "multipart/form-data; boundary=b"},
            )
        raw = specials.get(raw, raw) if isinstance(raw, str) else raw
        headers = {"Content-Type": spec["content_type"]} if "content_type" in spec else {}
        return http.post("/v1/detect", content=raw, headers=headers)
    if "json" in spec:
        body = dict(spec["json"])
        if spec.get("json_image"):
            body["image"] = base64.b64encode(good_png).decode()
        return http.post("/v1/detect", json=body)
    image = spec.get("image", good_png)
    image = specials.get(image, image) if isinstance(image, str) else image
    fields = spec.get("fields", PINHOLE)
    return post_detect(http, image, fields, spec.get("files"), params=spec.get("params"))


@pytest.mark.parametrize(
    ("what", "spec", "status", "code", "field"), BAD_REQUESTS, ids=[b[0] for b in BAD_REQUESTS]
)
def test_bad_input_gets_its_4xx(
    client: httpx.Client,
    server: LiveServer,
    frame_png: bytes,
    what: str,
    spec: dict[str, Any],
    status: int,
    code: str,
    field: str | None,
) -> None:
    limit = server.app.state.settings.max_upload_bytes
    response = _bad_request(client, spec, frame_png, limit)
    assert response.status_code == status, (what, response.text)
    error = response.json()["error"]
    assert error["status"] == status and error["code"] == code, error
    assert len(error["message"]) > 10
    if field is not None:
        assert error.get("field") == field, error


def test_service_healthy_after_bad_input(client: httpx.Client, frame_png: bytes) -> None:
    for name, spec, *_ in BAD_REQUESTS[:12]:
        assert _bad_request(client, spec, frame_png, 2 << 20).status_code < 500, name
    assert client.get("/healthz").json() == {"status": "ok"}
    assert client.get("/readyz").json()["ready"] is True
    assert post_detect(client, frame_png, PINHOLE).status_code == 200
    metrics = client.get("/metrics").text
    assert metric_value(metrics, "monopair_in_flight") == 0
    assert metric_value(metrics, "monopair_queue_depth") == 0
    assert metric_value(metrics, "monopair_requests_total", 'route="/v1/detect",status="500"') == 0


def test_404_and_405_are_json(client: httpx.Client) -> None:
    missing = client.get("/v1/nothing")
    assert missing.status_code == 404 and missing.json()["error"]["code"] == "not_found"
    wrong = client.get("/v1/detect")
    assert wrong.status_code == 405 and wrong.json()["error"]["code"] == "method_not_allowed"


# ----------------------------------------------------------------------------- ops


def test_model_metadata(client: httpx.Client, library: Detector, model_path: Path) -> None:
    import hashlib

    meta = client.get("/v1/model").json()
    assert meta["classes"] == list(CLASSES)
    assert meta["layout_hash"] == library.layout.hash
    assert meta["sha256"] == hashlib.sha256(model_path.read_bytes()).hexdigest()
    assert meta["input_size"] == {
        "height": library.layout.input_height,
        "width": library.layout.input_width,
    }
    assert [b["name"] for b in meta["branches"]] == [b.name for b in library.layout.branches]
    assert meta["runtime"]["workers"] * meta["runtime"]["intra_op_threads"] <= service_cpus()
    # MONOPAIR_EXACT_INT8 auto: exact int8 products where the CPU's would saturate
    assert meta["runtime"]["exact_int8_setting"] == "auto"
    assert meta["runtime"]["exact_int8"] is int8_products_saturate()
    info = library.model.info
    assert meta["score_threshold"] == info.score_threshold
    assert meta["depth_confidence"] == info.depth_confidence
    recorded = json.loads(info.metadata.get("depth_adaptation", "{}"))  # adapt-depth's record
    assert meta["depth_scale"] == recorded.get("scale", 1.0)


def test_a_request_sets_the_depth_scale(
    client: httpx.Client, library: Detector, frame_png: bytes
) -> None:
    """``depth_scale`` in a request replaces the model's (renderings are measured at 1);
    unset, the model's."""
    K = "721.5377 0 609.5593 0 721.5377 172.854 0 0 1"  # = PINHOLE
    fields = PINHOLE | ALL_CLASSES_OPTIONS | {"refine": "false"}
    unset = comparable(post_detect(client, frame_png, fields).json())
    model_scale = library.model.info.depth_scale
    assert unset == library_dict(
        library, frame_png, K, score_threshold=0.0, refine=False, depth_scale=model_scale
    )
    for scale in (1.0, 0.8):
        fields = PINHOLE | ALL_CLASSES_OPTIONS | {"depth_scale": str(scale), "refine": "false"}
        body = post_detect(client, frame_png, fields).json()
        expected = library_dict(
            library, frame_png, K, score_threshold=0.0, refine=False, depth_scale=scale
        )
        assert comparable(body) == expected
    z = [d["uncertainty"]["sigma_z"] for d in body["detections"]]
    plain = library_dict(library, frame_png, K, score_threshold=0.0, refine=False, depth_scale=1.0)
    assert z == pytest.approx(
        [0.8 * d["uncertainty"]["sigma_z"] for d in plain["detections"]], abs=1e-4
    )


def test_unset_score_threshold_is_the_models_recommendation(
    client: httpx.Client, library: Detector, frame_png: bytes
) -> None:
    body = post_detect(client, frame_png, PINHOLE).json()
    threshold = library.model.info.score_threshold
    assert all(d["score"] >= threshold for d in body["detections"])
    K = "721.5377 0 609.5593 0 721.5377 172.854 0 0 1"  # = PINHOLE
    assert comparable(body) == library_dict(library, frame_png, K)


def test_metrics_stage_histograms_move(client: httpx.Client, frame_png: bytes) -> None:
    before = client.get("/metrics").text
    response = post_detect(client, frame_png, PINHOLE)
    assert response.status_code == 200
    after = client.get("/metrics").text
    timings = response.json()["timings_ms"]
    for stage in STAGES:
        label = f'stage="{stage}"'
        count = "monopair_stage_seconds_count"
        assert metric_value(after, count, label) == metric_value(before, count, label) + 1
        added = metric_value(after, "monopair_stage_seconds_sum", label) - metric_value(
            before, "monopair_stage_seconds_sum", label
        )
        assert added == pytest.approx(timings[stage] / 1000.0, abs=1e-5)
    ok = 'route="/v1/detect",status="200"'
    assert metric_value(after, "monopair_requests_total", ok) == (
        metric_value(before, "monopair_requests_total", ok) + 1
    )


def test_one_json_log_line_per_request(client: httpx.Client, frame_png: bytes) -> None:
    records: list[logging.LogRecord] = []
    handler = logging.Handler()
    handler.emit = records.append  # type: ignore[method-assign]
    logger = logging.getLogger("monopair.access")
    logger.addHandler(handler)
    old_level = logger.level
    logger.setLevel(logging.INFO)
    try:
        ok = post_detect(client, frame_png, PINHOLE, headers={"X-Request-ID": "log-me-1"})
        bad = post_detect(client, frame_png, PINHOLE | {"fx": "-1"})
    finally:
        logger.removeHandler(handler)
        logger.setLevel(old_level)
    lines = [json.loads(JsonFormatter().format(r)) for r in records]
    mine = [line for line in lines if line["request_id"] == "log-me-1"]
    assert len(mine) == 1
    assert mine[0]["status"] == 200 and mine[0]["path"] == "/v1/detect"
    assert mine[0]["timings_ms"] == ok.json()["timings_ms"]
    assert mine[0]["request_bytes"] > len(frame_png) and mine[0]["response_bytes"] > 100
    generated = [line for line in lines if line["request_id"] == bad.headers["x-request-id"]]
    assert len(generated) == 1 and generated[0]["status"] == 422
    assert generated[0]["error"] == "invalid_intrinsics"


# ----------------------------------------------------------------------------- overload


def test_overload_answers_503_at_once_never_500(model_path: Path, frame_png: bytes) -> None:
    settings = settings_for(model_path, queue_limit=1, warmup_runs=0)
    with LiveServer(settings) as live:
        live.wait_ready()

        def one(_: int) -> tuple[int, float, httpx.Headers, dict]:
            with httpx.Client(base_url=live.url, timeout=30) as http:
                tic = time.perf_counter()
                r = post_detect(http, frame_png, PINHOLE | ALL_CLASSES_OPTIONS)
                return r.status_code, time.perf_counter() - tic, r.headers, r.json()

        with cf.ThreadPoolExecutor(12) as pool:
            answers = list(pool.map(one, range(12)))
        statuses = [a[0] for a in answers]
        assert set(statuses) <= {200, 503}, statuses
        refused = [a for a in answers if a[0] == 503]
        served = [a for a in answers if a[0] == 200]
        assert refused and served, statuses
        for _, _, headers, body in refused:
            assert headers["retry-after"] == "1"
            assert body["error"]["code"] == "overloaded"
        assert max(a[1] for a in refused) < max(a[1] for a in served)
        metrics = httpx.get(live.url + "/metrics").text
        assert metric_value(
            metrics, "monopair_requests_total", 'route="/v1/detect",status="503"'
        ) == len(refused)
        assert httpx.get(live.url + "/readyz").status_code == 200


def test_deadline_gives_504_and_the_work_stops(
    model_path: Path, frame_jpg: bytes, frame_png: bytes
) -> None:
    settings = settings_for(model_path, request_timeout_s=0.05, warmup_runs=0)
    with LiveServer(settings) as live:
        live.wait_ready()
        with httpx.Client(base_url=live.url, timeout=30) as http:
            tic = time.perf_counter()
            heavy = PINHOLE | ALL_CLASSES_OPTIONS  # top-K and the pair solve: well over 50 ms
            response = post_detect(http, frame_jpg, heavy)
            assert response.status_code == 504
            assert response.json()["error"]["code"] == "deadline_exceeded"
            assert time.perf_counter() - tic < 2.0
            deadline = time.monotonic() + 10
            while metric_value(http.get("/metrics").text, "monopair_in_flight") > 0:
                assert time.monotonic() < deadline, "abandoned work kept running"
                time.sleep(0.01)

            def slow_upload() -> Iterator[bytes]:
                yield b"--b\r\nContent-Disposition: form-data; name=image; filename=a\r\n\r\n"
                time.sleep(0.5)
                yield frame_png + b"\r\n--b--\r\n"

            slow = http.post(
                "/v1/detect",
                content=slow_upload(),
                headers={"Content-Type": "multipart/form-data; boundary=b"},
            )
            assert slow.status_code == 408 and slow.json()["error"]["code"] == "request_timeout"
            assert http.get("/readyz").status_code == 200


@pytest.mark.parametrize("problem", ["missing", "corrupt"])
def test_unusable_model_not_ready_and_503_with_reason(
    tmp_path: Path, frame_png: bytes, problem: str
) -> None:
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    path = tmp_path / "model.onnx"
    if problem == "corrupt":
        path.write_bytes(b"\x08\x07this is not an onnx protobuf" * 50)
    settings = ServiceSettings(model_path=path, workers=1, intra_op_threads=1)
    with LiveServer(settings) as live, httpx.Client(base_url=live.url, timeout=30) as http:
        deadline = time.monotonic() + 30
        while (ready := http.get("/readyz").json())["state"] == "loading":
            assert time.monotonic() < deadline
            time.sleep(0.02)
        assert http.get("/readyz").status_code == 503
        assert ready["ready"] is False and ready["state"] == "failed"
        expected = "not found" if problem == "missing" else "cannot load model"
        assert expected in ready["reason"]
        detect = post_detect(http, frame_png, PINHOLE)
        assert detect.status_code == 503
        assert detect.json()["error"]["message"] == ready["reason"]
        assert http.get("/v1/model").status_code == 503
        assert http.get("/healthz").status_code == 200
        with connect(ws_url(live)) as ws:
            assert json.loads(ws.recv(timeout=10))["error"]["code"] == "model_unavailable"
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=10)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1013


# ----------------------------------------------------------------------------- stream + batch


def ws_url(server: LiveServer) -> str:
    return f"ws://127.0.0.1:{server.port}/v1/stream"


def test_stream_keeps_order_and_reports_drops(
    server: LiveServer, client: httpx.Client, library: Detector
) -> None:
    from websockets.sync.client import connect

    frames = [encode(street_frame(seed), ".jpg") for seed in range(3)]
    sent = 24
    dropped_before = metric_value(
        client.get("/metrics").text, "monopair_stream_dropped_frames_total"
    )
    answers: list[dict] = []
    with connect(ws_url(server), max_size=None) as ws:
        ws.send(json.dumps({"calib": KITTI_CALIB, "score_threshold": 0.0}))
        ready = json.loads(ws.recv(timeout=30))
        assert ready["ready"] is True and ready["queue_frames"] == 2
        for n in range(sent):
            ws.send(frames[n % 3] if n != 5 else b"not an image at all")
        while not answers or answers[-1]["frame"] != sent - 1:
            answers.append(json.loads(ws.recv(timeout=30)))
    answered = [a["frame"] for a in answers]
    dropped = [i for a in answers for i in a["dropped"]]
    assert answered == sorted(answered), "answers out of order"
    assert sorted(answered + dropped) == list(range(sent)), "a frame went missing"
    assert dropped, "24 frames against a 2-frame queue must drop some"
    for answer in answers:
        if answer["frame"] == 5:
            assert answer["error"]["status"] == 415
            continue
        expected = library_dict(
            library, frames[answer["frame"] % 3], KITTI_CALIB, score_threshold=0.0
        )
        assert comparable(answer) == expected
        StreamAnswer.model_validate(answer)
    dropped_after = metric_value(
        client.get("/metrics").text, "monopair_stream_dropped_frames_total"
    )
    assert dropped_after - dropped_before == len(dropped)


@pytest.mark.parametrize(
    ("first", "code"),
    [
        (b"\x89PNG binary before config", "bad_request"),
        ("{not json", "bad_request"),
        (json.dumps({"fx": 700}), "invalid_intrinsics"),
        (json.dumps({"calib": KITTI_CALIB, "speed": 3}), "unknown_field"),
        (json.dumps({"K": "[" * 5000 + "]" * 5000}), "invalid_field"),  # issue 15
        ("[" * 5000 + "]" * 5000, "bad_request"),
    ],
)
def test_stream_protocol_errors_close_1008(server: LiveServer, first: Any, code: str) -> None:
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    with connect(ws_url(server)) as ws:
        ws.send(first)
        assert json.loads(ws.recv(timeout=10))["error"]["code"] == code
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=10)
    assert closed.value.rcvd is not None and closed.value.rcvd.code == 1008


def test_batch_streams_ndjson_per_image(
    client: httpx.Client, library: Detector, frame_png: bytes, frame_jpg: bytes
) -> None:
    files = [
        ("images", ("a.png", frame_png, "image/png")),
        ("images", ("b.txt", b"no image here", "text/plain")),
        ("images", ("c.jpg", frame_jpg, "image/jpeg")),
    ]
    with client.stream(
        "POST", "/v1/detect/batch", data={"calib": KITTI_CALIB, "refine": "0"}, files=files
    ) as response:
        assert response.status_code == 200
        assert response.headers["content-type"] == "application/x-ndjson"
        lines = [json.loads(line) for line in response.iter_lines() if line]
    assert lines[-1]["summary"]["images"] == 3
    assert lines[-1]["summary"]["ok"] == 2 and lines[-1]["summary"]["failed"] == 1
    by_index = {line["index"]: line for line in lines[:-1]}
    assert sorted(by_index) == [0, 1, 2]
    assert by_index[1]["filename"] == "b.txt" and by_index[1]["error"]["status"] == 415
    for index, data in ((0, frame_png), (2, frame_jpg)):
        line = by_index[index]
        expected = library_dict(library, data, KITTI_CALIB, refine=False)
        assert line["filename"] == ("a.png", "", "c.jpg")[index]
        result = {k: v for k, v in line.items() if k not in ("index", "filename")}
        assert comparable(result) == expected
        assert set(result["timings_ms"]) == STAGES - {"upload_read"}


def test_batch_request_problems_are_4xx(client: httpx.Client, frame_png: bytes) -> None:
    one = [("images", ("a.png", frame_png, "image/png"))]
    assert client.post("/v1/detect/batch", data=PINHOLE).status_code == 422  # no images
    assert client.post("/v1/detect/batch", files=one).json()["error"]["code"] == (
        "missing_intrinsics"
    )
    render = client.post("/v1/detect/batch", data=PINHOLE | {"render": "true"}, files=one)
    assert render.json()["error"]["code"] == "unknown_field"
    assert client.post("/v1/detect/batch", json={"images": []}).status_code == 415
    many = [("images", (f"{n}.png", frame_png[:64], "image/png")) for n in range(33)]
    too_many = client.post("/v1/detect/batch", data=PINHOLE, files=many)
    assert too_many.status_code == 422 and too_many.json()["error"]["code"] == "too_many_images"


# ----------------------------------------------------------------------------- render + page


def test_render_uses_viz_draw_hook(
    client: httpx.Client, frame_png: bytes, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls: list[tuple[int, int]] = []

    def render_result(image_rgb, result, calib, classes, ground_truth=None):  # noqa: ANN001
        calls.append((len(result.detections), image_rgb.shape[1]))
        drawing = np.zeros((50, 80, 3), np.uint8)
        drawing[:, :40] = (255, 0, 0)
        return drawing

    fake = types.ModuleType("viz.draw")
    fake.render_result = render_result  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "viz.draw", fake)
    response = post_detect(client, frame_png, PINHOLE | {"render": "true"})
    assert response.status_code == 200
    assert response.headers["content-type"] == "image/png"
    assert "render;dur=" in response.headers["server-timing"]
    drawing = decode_image(response.content)
    assert drawing.shape == (50, 80, 3)
    assert (drawing[:, :40] == (255, 0, 0)).all() and (drawing[:, 40:] == 0).all()
    assert calls and calls[0][1] == 1242


def test_render_without_viz_draw_is_501(
    client: httpx.Client, frame_png: bytes, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "viz.draw", None)
    response = post_detect(client, frame_png, PINHOLE | {"render": "true"})
    assert response.status_code == 501
    assert "viz.draw" in response.json()["error"]["message"]


def test_render_with_the_real_drawing(client: httpx.Client, frame_png: bytes) -> None:
    pytest.importorskip("viz.draw", reason="viz/draw.py is not in this checkout")
    response = post_detect(client, frame_png, PINHOLE | {"render": "true"})
    assert response.status_code == 200, response.text
    drawing = decode_image(response.content)
    assert drawing.shape[0] >= 375 and drawing.shape[1] >= 1242


def test_demo_page_is_self_contained(client: httpx.Client) -> None:
    page = client.get("/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    html = page.text
    for needed in ('type="file"', '"v1/detect"', "render", "timings_ms", "fx", "calib"):
        assert needed in html, needed
    assert "http://" not in html and "https://" not in html and "<script src" not in html


# ----------------------------------------------------------------------------- process level


def test_importing_the_service_does_not_import_torch(model_path: Path) -> None:
    code = (
        "import sys, service, service.app, service.stream;"
        "from service import create_app, ServiceSettings;"
        f"create_app(ServiceSettings(model_path={str(model_path)!r}, workers=1,"
        " intra_op_threads=1));"
        "assert 'torch' not in sys.modules, 'torch was imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO, timeout=60)


def test_thread_plan_respects_the_cpus() -> None:
    assert cgroup_cpu_limit("max 100000") is None
    assert cgroup_cpu_limit("150000 100000\n") == 2
    assert cgroup_cpu_limit("50000 100000") == 1
    assert plan_threads(0, 0, 2) == plan_threads(1, 2, 2)
    assert (plan_threads(0, 0, 8).workers, plan_threads(0, 0, 8).intra_op_threads) == (4, 2)
    assert plan_threads(2, 0, 2).intra_op_threads == 1
    assert plan_threads(0, 1, 3).workers == 3
    with pytest.raises(ValueError, match="exceeds the 2 CPUs"):
        plan_threads(2, 2, 2)
    assert 1 <= service_cpus() <= len(os.sched_getaffinity(0))


def test_cli_flags_override_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    from monopair.cli import build_parser, main
    from service.server import settings_from_args

    monkeypatch.setenv("MONOPAIR_PORT", "9001")
    monkeypatch.setenv("MONOPAIR_QUEUE_LIMIT", "3")
    args = build_parser().parse_args(["serve", "--queue-limit", "5", "--request-timeout", "2"])
    settings = settings_from_args(args)
    assert (settings.port, settings.queue_limit, settings.request_timeout_s) == (9001, 5, 2.0)
    too_many = ["serve", "--workers", "64", "--intra-op-threads", "64", "--model", "x.onnx"]
    assert main(too_many) == 2  # refused before anything starts


@pytest.mark.parametrize("setting", ["true", "false", "auto"])
def test_exact_int8_setting_reaches_the_model_session(
    model_path: Path, monkeypatch: pytest.MonkeyPatch, setting: str
) -> None:
    """MONOPAIR_EXACT_INT8: the detector's session multiplies int8 exactly when told to (true),
    never (false), or where the CPU's products would saturate (auto), and /v1/model says
    which."""
    monkeypatch.setenv("MONOPAIR_EXACT_INT8", setting)
    settings = settings_for(model_path, warmup_runs=0)
    exact = {"true": True, "false": False, "auto": int8_products_saturate()}[setting]
    with LiveServer(settings) as live:
        live.wait_ready()
        options = live.app.state.predictor.detector.model.session.get_session_options()
        if exact:
            assert options.get_session_config_entry("session.x64quantprecision") == "1"
        else:
            with pytest.raises(RuntimeError, match="does not have configuration"):
                options.get_session_config_entry("session.x64quantprecision")
        with httpx.Client(base_url=live.url, timeout=30) as http:
            runtime = http.get("/v1/model").json()["runtime"]
    assert runtime["exact_int8"] is exact
    assert runtime["exact_int8_setting"] == {"true": True, "false": False}.get(setting, "auto")


def test_subprocess_server_memory_flat_and_graceful_shutdown(
    model_path: Path, frame_png: bytes, tmp_path: Path
) -> None:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    env = os.environ | {"MONOPAIR_MODEL_PATH": str(model_path), "MONOPAIR_WARMUP_RUNS": "1"}
    command = [sys.executable, "-m", "service", "--port", str(port), "--workers", "1",
               "--intra-op-threads", "1", "--queue-limit", "8", "--log-level", "info",
               "--max-upload-bytes", str(2 << 20), "--max-pixels", "2000000"]  # fmt: skip
    log_path = tmp_path / "server.log"
    log_file = log_path.open("w")
    process = subprocess.Popen(command, cwd=REPO, env=env, stderr=log_file, text=True)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            assert process.poll() is None, log_path.read_text()
            with contextlib.suppress(httpx.TransportError):
                if httpx.get(url + "/readyz").status_code == 200:
                    break
            assert time.monotonic() < deadline, "subprocess server never became ready"
            time.sleep(0.1)
        with httpx.Client(base_url=url, timeout=30) as http:

            def rss() -> float:
                return metric_value(http.get("/metrics").text, "process_resident_memory_bytes")

            def abuse() -> None:
                for _, spec, *_ in BAD_REQUESTS:
                    assert _bad_request(http, spec, frame_png, 2 << 20).status_code < 500
                assert post_detect(http, frame_png, PINHOLE).status_code == 200

            abuse()
            warm = rss()
            for _ in range(2):
                abuse()
            assert rss() - warm < 24 * 2**20, "memory grows with bad requests"

        def slow(_: int) -> int:
            with httpx.Client(base_url=url, timeout=30) as http:
                return post_detect(http, frame_png, PINHOLE | ALL_CLASSES_OPTIONS).status_code

        ok_label = 'route="/v1/detect",status="200"'
        served_before = metric_value(
            httpx.get(url + "/metrics").text, "monopair_requests_total", ok_label
        )
        with cf.ThreadPoolExecutor(4) as pool:
            pending = [pool.submit(slow, n) for n in range(4)]
            deadline = time.monotonic() + 10
            while True:  # SIGTERM once all four are admitted and some still work
                text = httpx.get(url + "/metrics").text
                busy = metric_value(text, "monopair_in_flight") + metric_value(
                    text, "monopair_queue_depth"
                )
                served = metric_value(text, "monopair_requests_total", ok_label) - served_before
                if busy + served >= 4:
                    break
                assert time.monotonic() < deadline, "the four requests never got in"
            process.send_signal(signal.SIGTERM)
            assert busy >= 1, "all work finished before SIGTERM: nothing left to drain"
            statuses = [p.result(timeout=30) for p in pending]
        assert statuses == [200] * 4, statuses  # drained, not dropped
        # uvicorn re-raises the SIGTERM it handled once the app has shut down
        assert process.wait(timeout=30) in (0, -signal.SIGTERM)
        events = [json.loads(line) for line in log_path.read_text().splitlines() if line[:1] == "{"]
        assert [e for e in events if e.get("event") == "shutdown"], "lifespan shutdown never ran"
        served = [e for e in events if e.get("event") == "request" and e["status"] == 200]
        assert len([e for e in served if e["path"] == "/v1/detect"]) >= 4
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
        log_file.close()


# ----------------------------------------------------------------------------- fuzzing

FUZZ_BUDGET_S = 25.0


@contextlib.contextmanager
def default_float_environment() -> Iterator[None]:
    """The default IEEE float mode for a while: an ORT session created on this thread (by
    any earlier test) with denormal-as-zero leaves flush-to-zero on, and hypothesis refuses
    to generate floats then. The caller's mode is restored afterwards."""
    libm = ctypes.CDLL(ctypes.util.find_library("m"))
    saved = ctypes.create_string_buffer(64)  # a glibc fenv_t is 32 bytes
    assert libm.fegetenv(saved) == 0
    assert libm.fesetenv(ctypes.c_void_p(-1)) == 0  # FE_DFL_ENV
    try:
        yield
    finally:
        libm.fesetenv(saved)


def test_openapi_fuzzing_finds_nothing(server: LiveServer) -> None:
    """schemathesis against the app's own OpenAPI, every check (``--checks all``: no 5xx,
    status codes, content types, headers and bodies as documented, invalid data refused,
    valid data accepted): positive and negative data, time-bounded."""
    schemathesis = pytest.importorskip("schemathesis")
    from hypothesis import HealthCheck, given, settings

    schema = schemathesis.openapi.from_url(server.url + "/openapi.json")
    started = time.monotonic()
    failures: list[str] = []
    calls = {"n": 0}
    operations = [result.ok() for result in schema.get_all_operations()]
    assert {op.path for op in operations} >= {"/v1/detect", "/v1/detect/batch", "/readyz"}
    for operation in operations:
        posts = operation.method.upper() == "POST"
        media_types = operation.get_request_payload_content_types() or [None]
        modes = [schemathesis.GenerationMode.POSITIVE]
        if posts:  # operations without parameters have no negative data
            modes.append(schemathesis.GenerationMode.NEGATIVE)
        for mode in modes:
            for media_type in media_types:
                strategy = operation.as_strategy(generation_mode=mode, media_type=media_type)

                @given(case=strategy)
                @settings(
                    max_examples=60 if posts else 3,
                    deadline=None,
                    database=None,
                    derandomize=True,
                    suppress_health_check=list(HealthCheck),
                )
                def fuzz(case: Any) -> None:
                    if time.monotonic() - started > FUZZ_BUDGET_S:
                        return
                    calls["n"] += 1
                    try:
                        response = case.call_and_validate(base_url=server.url, timeout=30)
                    except Exception as exc:  # a check's finding (schemathesis FailureGroup)
                        failures.append(f"{str(exc)[:600]}\n{case.as_curl_command()[:400]}")
                        return
                    status = response.status_code
                    if status >= 400:
                        assert response.json()["error"]["status"] == status, response.text

                with default_float_environment():
                    fuzz()
    assert not failures, failures[:3]
    assert calls["n"] > 50
    assert httpx.get(server.url + "/readyz").status_code == 200


# ----------------------------------------------------------------------------- issue 15


def test_stream_count_is_limited_and_http_keeps_its_share(
    model_path: Path, frame_png: bytes
) -> None:
    """Streams beyond max_streams are closed with 1013 and a message; streams flooding frames
    hold at most half the slots, so HTTP requests still get answers."""
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    settings = settings_for(model_path, max_streams=2, queue_limit=2, stream_queue_frames=2)
    frame = encode(street_frame(1), ".jpg")
    stop = threading.Event()
    with LiveServer(settings) as live, contextlib.ExitStack() as stack:
        live.wait_ready()
        streams = [stack.enter_context(connect(ws_url(live), max_size=None)) for _ in range(2)]
        try:
            for ws in streams:
                ws.send(json.dumps({"calib": KITTI_CALIB}))
                assert json.loads(ws.recv(timeout=30))["ready"] is True
            with connect(ws_url(live)) as third:
                error = json.loads(third.recv(timeout=10))["error"]
                assert error["code"] == "too_many_streams" and "limit is 2" in error["message"]
                with pytest.raises(ConnectionClosed) as closed:
                    third.recv(timeout=10)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1013

            def flood(ws: Any) -> None:
                while not stop.is_set():
                    ws.send(frame)
                    time.sleep(0.01)

            floods = [threading.Thread(target=flood, args=(ws,), daemon=True) for ws in streams]
            for t in floods:
                t.start()
            time.sleep(0.5)
            with httpx.Client(base_url=live.url, timeout=60) as http:
                codes = [post_detect(http, frame_png, PINHOLE).status_code for _ in range(6)]
            assert codes.count(200) >= 5, codes
        finally:
            stop.set()
            time.sleep(0.1)


def test_bytes_in_flight_are_bounded_before_reading(model_path: Path, frame_png: bytes) -> None:
    """A body declared past the in-flight budget (with others being received) is a 503
    before a byte is read; the service stays healthy."""
    settings = settings_for(model_path, max_inflight_bytes=1 << 20)
    with LiveServer(settings) as live:
        live.wait_ready()
        with socket.create_connection(("127.0.0.1", live.port)) as slow:
            # a slow client holding 900 KB of declared body, sending only its headers
            slow.sendall(
                b"POST /v1/detect HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; "
                b"boundary=b\r\nContent-Length: 900000\r\n\r\n--b\r\n"
            )
            time.sleep(0.3)
            with httpx.Client(base_url=live.url, timeout=30) as http:
                refused = http.post(
                    "/v1/detect",
                    content=b"x" * 300_000,
                    headers={"Content-Type": "multipart/form-data; boundary=b"},
                )
                assert refused.status_code == 503 and "Retry-After" in refused.headers
                assert refused.json()["error"]["code"] == "overloaded"
        with httpx.Client(base_url=live.url, timeout=30) as http:
            deadline = time.monotonic() + 10
            while (ok := post_detect(http, frame_png, PINHOLE)).status_code == 503:
                assert time.monotonic() < deadline, "the reservation was never released"
                time.sleep(0.05)
            assert ok.status_code == 200


def test_header_bytes_and_header_time_are_limited(model_path: Path) -> None:
    settings = settings_for(model_path, max_header_bytes=8192, header_timeout_s=0.5)
    with LiveServer(settings) as live:
        with socket.create_connection(("127.0.0.1", live.port), timeout=10) as big:
            big.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: " + b"a" * 65536 + b"\r\n\r\n")
            reply = big.recv(4096)
            assert reply.startswith((b"HTTP/1.1 431", b"HTTP/1.1 400")) or reply == b""
        with socket.create_connection(("127.0.0.1", live.port), timeout=10) as slow:
            slow.sendall(b"GET /healthz HTTP/1.1\r\n")
            start = time.monotonic()
            assert slow.recv(4096) == b""  # closed by the server, not answered
            assert time.monotonic() - start < 5
        assert httpx.get(live.url + "/healthz").status_code == 200


def _jpeg_with_orientation(rgb: np.ndarray, orientation: int) -> bytes:
    """A JPEG with an EXIF APP1 segment saying ``orientation``."""
    jpeg = encode(rgb, ".jpg")
    tiff = (
        b"MM\x00\x2a\x00\x00\x00\x08\x00\x01"
        + b"\x01\x12\x00\x03\x00\x00\x00\x01"
        + orientation.to_bytes(2, "big")
        + b"\x00\x00\x00\x00\x00\x00"
    )
    app1 = b"Exif\x00\x00" + tiff
    segment = b"\xff\xe1" + (len(app1) + 2).to_bytes(2, "big") + app1
    return jpeg[:2] + segment + jpeg[2:]


def test_exif_orientation_is_ignored_on_every_decode_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """Intrinsics describe the sensor's pixels: an EXIF rotation is never applied, by the
    libjpeg-turbo path nor by the OpenCV fallback (which would rotate by default)."""
    import monopair.images

    rgb = street_frame(2)
    tagged = _jpeg_with_orientation(rgb, 6)
    fast = decode_image(tagged)
    monkeypatch.setattr(monopair.images, "simplejpeg", None)
    fallback = decode_image(tagged)
    assert fast.shape == fallback.shape == rgb.shape
    assert np.abs(fast.astype(int) - fallback.astype(int)).mean() < 2.0


def test_detect_alias_and_query_options(client: httpx.Client, frame_png: bytes) -> None:
    """POST /detect is /v1/detect; options may be query parameters."""
    expected = comparable(
        post_detect(client, frame_png, PINHOLE | {"score_threshold": "0.2"}).json()
    )
    for path in ("/detect", "/v1/detect"):
        response = client.post(
            path,
            params={"score_threshold": "0.2", "format": "json"},
            data=PINHOLE,
            files={"image": ("f.png", frame_png, "image/png")},
        )
        assert response.status_code == 200, response.text
        assert comparable(response.json()) == expected
    kitti = client.post(
        "/detect", params={"format": "kitti"}, data=PINHOLE,
        files={"image": ("f.png", frame_png, "image/png")},
    )  # fmt: skip
    assert kitti.headers["content-type"].startswith("text/plain")
    same = client.post(
        "/detect", params={"format": "json"}, data=PINHOLE | {"format": "json"},
        files={"image": ("f.png", frame_png, "image/png")},
    )  # fmt: skip
    assert same.status_code == 200
    paths = client.get("/openapi.json").json()["paths"]
    params = {p["name"] for p in paths["/detect"]["post"]["parameters"]}
    assert {"format", "refine", "render", "score_threshold"} <= params


@pytest.mark.parametrize("armed", [True, False])
def test_a_native_crash_in_the_server_process_names_its_python_line(armed):
    """pyceres' import (with the solver) replaces Python's fatal-signal handler with glog's,
    which prints only a native trace, even under -X faulthandler. ``monopair serve`` calls
    ``arm_crash_traces`` after building the app, so a native crash (here an abort) names the
    Python line it happened in."""
    code = (
        "import os, solver\n"
        "from service.server import arm_crash_traces\n"
        f"if {armed}: arm_crash_traces()\n"
        "def crash():\n"
        "    os.abort()\n"
        "crash()\n"
    )
    done = subprocess.run(
        [sys.executable, "-X", "faulthandler", "-c", code],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=Path(__file__).resolve().parents[1],
    )
    assert done.returncode != 0
    assert ("line 5 in crash" in done.stderr) is armed, done.stderr[-2000:]
