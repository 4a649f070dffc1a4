"""``monopair loadtest URL``: load a running MonoPair service with real frames.

Two arrival models, each bounded in request count and in time, loopback only by default:

- closed loop (default): ``concurrency`` clients, each sends its next request when the
  previous one is answered (a fixed number of requests in flight);
- open loop (``--rate R``): requests are scheduled at a fixed rate of R per second, whatever
  the server does; ``concurrency`` caps the requests in flight, and latency is measured from
  the *scheduled* send time, so a slow server is not hidden by the client waiting for it
  (no coordinated omission).

Per level the report holds throughput, p50/p95/p99 latency, status counts, 503 and error
rates, client-side timeouts, and the server's own stage breakdown: the difference of the
``/metrics`` histogram sums and counts scraped before and after the level. The request body
(multipart: ``image`` + ``calib``) is encoded once, so the client spends its CPU on HTTP only.
"""

from __future__ import annotations

import argparse
import asyncio
import ipaddress
import json
import math
import secrets
import socket
import sys
import time
import urllib.parse
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

STAGE_METRIC = "monopair_stage_seconds"
# KITTI training frame 000000's P2 (the camera the synthetic frame is rendered for).
KITTI_P2 = (
    "P2: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 "
    "0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01 "
    "0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03"
)
PERCENTILES = (50, 95, 99)


# ----------------------------------------------------------------------------- frames


@dataclass(frozen=True)
class Frame:
    """One request's payload: encoded image bytes and the camera (KITTI calib text)."""

    image: bytes
    filename: str
    content_type: str
    calib: str
    source: str  # "synthetic" or the image path


def synthetic_frame(width: int = 1242, height: int = 375, seed: int = 0) -> Frame:
    """A KITTI-sized road scene JPEG (sky, road, lane marks, car-like boxes, sensor noise)."""
    import cv2

    rng = np.random.default_rng(seed)
    horizon = int(height * 0.45)
    img = np.empty((height, width, 3), np.float32)
    sky = np.linspace(235, 170, horizon, dtype=np.float32)[:, None, None]
    img[:horizon] = sky * np.array([1.0, 0.97, 0.9], np.float32)  # BGR, pale blue
    ground = np.linspace(110, 70, height - horizon, dtype=np.float32)[:, None, None]
    img[horizon:] = ground
    cx = width // 2
    road = np.array([[cx - 40, horizon], [cx + 40, horizon], [width, height], [0, height]])
    cv2.fillPoly(img, [road.astype(np.int32)], (90, 90, 90))
    for frac in np.linspace(0.05, 0.95, 8):  # dashed centre line
        y0 = int(horizon + frac * (height - horizon))
        y1 = min(height - 1, y0 + int(6 + 20 * frac))
        cv2.line(img, (cx, y0), (cx, y1), (230, 230, 230), max(1, int(4 * frac)))
    for _ in range(5):  # cars: darker boxes whose size grows towards the bottom
        v = int(rng.uniform(horizon + 10, height - 30))
        scale = (v - horizon) / (height - horizon)
        w, h = int(60 + 220 * scale), int(35 + 110 * scale)
        u = int(rng.uniform(0, width - w))
        color = tuple(float(c) for c in rng.uniform(20, 200, 3))
        cv2.rectangle(img, (u, v - h), (u + w, v), color, -1)
        cv2.rectangle(img, (u + w // 6, v - h), (u + 5 * w // 6, v - h // 2), (40, 40, 50), -1)
    img += rng.normal(0.0, 4.0, img.shape).astype(np.float32)
    ok, jpeg = cv2.imencode(
        ".jpg", np.clip(img, 0, 255).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 90]
    )
    if not ok:  # pragma: no cover - OpenCV always encodes a valid uint8 image
        raise RuntimeError("JPEG encoding failed")
    return Frame(jpeg.tobytes(), "synthetic.jpg", "image/jpeg", KITTI_P2, "synthetic")


SCENE_SEED = 4  # a busy street: 12 labelled objects, about 10 detections and pair constraints


def scene_frame(seed: int = SCENE_SEED) -> Frame:
    """A procedural KITTI-like street from the project's renderer (``synth.scene``), JPEG.

    Unlike :func:`synthetic_frame`, the default model finds cars and pairs in it, so the
    head decode and the Ceres pair solve do the work a real frame gives them.
    """
    import cv2

    from kitti.io import format_calib
    from synth.scene import ProceduralConfig, render_procedural

    scene = render_procedural(ProceduralConfig(), np.random.default_rng(seed))
    ok, jpeg = cv2.imencode(".jpg", scene.image, [cv2.IMWRITE_JPEG_QUALITY, 90])
    if not ok:  # pragma: no cover - OpenCV always encodes a valid uint8 image
        raise RuntimeError("JPEG encoding failed")
    return Frame(
        jpeg.tobytes(), f"scene{seed}.jpg", "image/jpeg", format_calib(scene.calib), f"scene:{seed}"
    )


def file_frame(image_path: str | Path, calib_path: str | Path) -> Frame:
    """A frame from a JPEG/PNG file and a KITTI calib file (sent as its text)."""
    image_path, calib_path = Path(image_path), Path(calib_path)
    data = image_path.read_bytes()
    if data.startswith(b"\xff\xd8\xff"):
        content_type = "image/jpeg"
    elif data.startswith(b"\x89PNG\r\n\x1a\n"):
        content_type = "image/png"
    else:
        raise ValueError(f"{image_path} is not a JPEG or PNG file")
    calib = calib_path.read_text()
    if "P2" not in calib:
        raise ValueError(f"{calib_path} has no P2 line: not a KITTI calib file")
    return Frame(data, image_path.name, content_type, calib, str(image_path))


def multipart_body(frame: Frame, fields: Sequence[tuple[str, str]] = ()) -> tuple[bytes, str]:
    """The ``POST /v1/detect`` body (``image``, ``calib``, extra form fields) and its type."""
    boundary = "monopair-" + secrets.token_hex(12)
    head = (
        f"--{boundary}\r\n"
        f'Content-Disposition: form-data; name="image"; filename="{frame.filename}"\r\n'
        f"Content-Type: {frame.content_type}\r\n\r\n"
    ).encode()
    tail = "".join(
        f'\r\n--{boundary}\r\nContent-Disposition: form-data; name="{name}"\r\n\r\n{value}'
        for name, value in (("calib", frame.calib), *fields)
    )
    return head + frame.image + f"{tail}\r\n--{boundary}--\r\n".encode(), (
        f"multipart/form-data; boundary={boundary}"
    )


# ----------------------------------------------------------------------------- target


def check_target(url: str, allow_remote: bool = False) -> str:
    """The service base URL without a trailing slash; refuses a non-loopback host.

    Accepted without ``allow_remote``: 127.0.0.0/8, ::1, and ``localhost`` when every address
    it resolves to is loopback.
    """
    parts = urllib.parse.urlsplit(url)
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise ValueError(f"not an http(s) URL: {url!r}")
    host = parts.hostname
    if not allow_remote and not _is_loopback(host):
        raise ValueError(
            f"refusing to load {host!r}: not a loopback address (127.0.0.0/8, ::1, localhost); "
            "pass --allow-remote to load a host you own"
        )
    return urllib.parse.urlunsplit((parts.scheme, parts.netloc, parts.path.rstrip("/"), "", ""))


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        pass
    if host.lower() != "localhost":
        return False
    try:
        infos = socket.getaddrinfo(host, None)
    except OSError:
        return False
    return bool(infos) and all(ipaddress.ip_address(i[4][0]).is_loopback for i in infos)


# ----------------------------------------------------------------------------- metrics


MetricKey = tuple[str, tuple[tuple[str, str], ...]]


def parse_metrics(text: str) -> dict[MetricKey, float]:
    """Prometheus text exposition -> {(sample name, sorted labels): value}."""
    from prometheus_client.parser import text_string_to_metric_families

    samples: dict[MetricKey, float] = {}
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            samples[(s.name, tuple(sorted(s.labels.items())))] = float(s.value)
    return samples


def stage_breakdown(
    before: dict[MetricKey, float], after: dict[MetricKey, float], metric: str = STAGE_METRIC
) -> dict[str, dict[str, float]]:
    """Per stage, what the server spent between two scrapes: observations, total and mean.

    Differences of the histogram's ``_sum`` and ``_count`` (so a long-running server's
    history does not leak into the level); stages with no new observation are left out.
    """
    stages: dict[str, dict[str, float]] = {}
    for (name, labels), total in after.items():
        if name != f"{metric}_sum":
            continue
        stage = dict(labels).get("stage")
        if stage is None:
            continue
        count_key: MetricKey = (f"{metric}_count", labels)
        count = after.get(count_key, 0.0) - before.get(count_key, 0.0)
        seconds = total - before.get((name, labels), 0.0)
        if count > 0:
            stages[stage] = {
                "count": int(round(count)),
                "total_s": seconds,
                "mean_ms": 1000.0 * seconds / count,
            }
    return stages


def counter_deltas(
    before: dict[MetricKey, float], after: dict[MetricKey, float], name: str
) -> dict[str, float]:
    """Increase of every labelled sample of counter ``name`` (e.g. requests by status)."""
    deltas: dict[str, float] = {}
    for (sample, labels), value in after.items():
        if sample != name:
            continue
        delta = value - before.get((sample, labels), 0.0)
        if delta:
            deltas[",".join(f"{k}={v}" for k, v in labels) or "all"] = delta
    return deltas


# ----------------------------------------------------------------------------- load


@dataclass(frozen=True)
class Sample:
    """One request: when it was due, how long until its answer, and what the answer was."""

    due_s: float  # scheduled send time, seconds from the level's start
    latency_s: float  # from the due time to the full response (or the failure)
    status: int  # HTTP status; 0 when no response came back
    error: str = ""  # "", "timeout", "connect" or another transport error class
    lag_s: float = 0.0  # open loop: how late the client sent it (in-flight cap, own CPU)


@dataclass(frozen=True)
class LevelResult:
    """Everything measured at one concurrency (or rate) level."""

    concurrency: int
    rate_rps: float | None  # open-loop arrival rate; None for closed loop
    requests: int
    wall_s: float
    throughput_rps: float  # 200 answers per second of wall time
    answered_rps: float  # all answers (200, 503, ...) per second
    latency_ms: dict[str, float | None]  # of 200 answers: p50 p95 p99 mean max
    latency_all_ms: dict[str, float | None]  # of every answer, 503s included
    status_counts: dict[str, int]
    rate_503: float
    error_rate: float  # answers other than 200/503 plus transport failures, per request
    timeouts: int  # client-side timeouts (no answer within --timeout)
    sent_rps: float  # requests actually sent per second (open loop: did the client keep up?)
    send_lag_ms: dict[str, float | None]  # open loop: send time minus due time
    server_stages: dict[str, dict[str, float]] = field(default_factory=dict)
    server_counters: dict[str, dict[str, float]] = field(default_factory=dict)


def latency_summary(latencies_s: Sequence[float]) -> dict[str, float | None]:
    """p50/p95/p99/mean/max in milliseconds (None for an empty set)."""
    keys = [f"p{p}" for p in PERCENTILES] + ["mean", "max"]
    if not latencies_s:
        return dict.fromkeys(keys, None)
    ms = 1000.0 * np.asarray(latencies_s, np.float64)
    values = [*np.percentile(ms, PERCENTILES), ms.mean(), ms.max()]
    return {k: round(float(v), 3) for k, v in zip(keys, values, strict=True)}


def summarize(
    samples: Sequence[Sample], concurrency: int, rate_rps: float | None, wall_s: float
) -> LevelResult:
    """Aggregate one level's samples (server-side fields are filled in by the caller)."""
    statuses = Counter(str(s.status) if s.status else (s.error or "error") for s in samples)
    ok = [s.latency_s for s in samples if s.status == 200]
    answered = [s.latency_s for s in samples if s.status]
    n = len(samples)
    failures = sum(1 for s in samples if s.status not in (200, 503))
    wall = max(wall_s, 1e-9)
    return LevelResult(
        concurrency=concurrency,
        rate_rps=rate_rps,
        requests=n,
        wall_s=round(wall_s, 4),
        throughput_rps=round(len(ok) / wall, 3),
        answered_rps=round(len(answered) / wall, 3),
        latency_ms=latency_summary(ok),
        latency_all_ms=latency_summary(answered),
        status_counts=dict(sorted(statuses.items())),
        rate_503=round(statuses.get("503", 0) / n, 4) if n else 0.0,
        error_rate=round(failures / n, 4) if n else 0.0,
        timeouts=statuses.get("timeout", 0),
        sent_rps=_send_rate(samples),
        send_lag_ms=latency_summary([s.lag_s for s in samples]),
    )


def _send_rate(samples: Sequence[Sample]) -> float:
    """Requests sent per second: (n - 1) over the span from the first send to the last."""
    sends = sorted(s.due_s + s.lag_s for s in samples)
    if len(sends) < 2 or sends[-1] <= sends[0]:
        return 0.0
    return round((len(sends) - 1) / (sends[-1] - sends[0]), 3)


async def _send(
    client, url: str, body: bytes, headers: dict[str, str]
) -> tuple[int, str, float | None]:
    """(status, transport error, Retry-After seconds) of one POST."""
    import httpx

    try:
        response = await client.post(url, content=body, headers=headers)
        await response.aread()
    except httpx.TimeoutException:
        return 0, "timeout", None
    except httpx.ConnectError:
        return 0, "connect", None
    except httpx.TransportError as exc:
        return 0, type(exc).__name__, None
    try:
        retry_after = float(response.headers.get("retry-after", ""))
    except ValueError:
        retry_after = None
    return response.status_code, "", retry_after


async def run_level(
    base_url: str,
    frame: Frame,
    concurrency: int,
    max_requests: int,
    max_duration_s: float,
    rate_rps: float | None = None,
    timeout_s: float = 30.0,
    fields: Sequence[tuple[str, str]] = (),
    honor_retry_after: bool = False,
) -> tuple[list[Sample], float]:
    """Send up to ``max_requests`` for at most ``max_duration_s``; (samples, wall seconds).

    No request is started after ``max_duration_s``; those in flight then get at most
    ``timeout_s`` more, so a level ends within ``max_duration_s + timeout_s``. Closed loop,
    a client sends its next request at once after a 503, unless ``honor_retry_after``: then
    it first waits the answer's ``Retry-After``.
    """
    import httpx

    if concurrency < 1 or max_requests < 1 or max_duration_s <= 0:
        raise ValueError("concurrency, requests and duration must be positive")
    if rate_rps is not None and rate_rps <= 0:
        raise ValueError("rate must be positive")
    body, content_type = multipart_body(frame, fields)
    headers = {"content-type": content_type}
    url = f"{base_url}/v1/detect"
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    samples: list[Sample] = []
    async with httpx.AsyncClient(limits=limits, timeout=timeout_s) as client:
        loop = asyncio.get_running_loop()
        start = loop.time()
        stop_at = start + max_duration_s

        async def one(due: float) -> float | None:
            lag = loop.time() - due
            status, error, retry_after = await _send(client, url, body, headers)
            samples.append(Sample(due - start, loop.time() - due, status, error, lag))
            return retry_after if status == 503 else None

        if rate_rps is None:
            issued = 0

            async def worker() -> None:
                nonlocal issued
                while issued < max_requests and loop.time() < stop_at:
                    issued += 1
                    retry_after = await one(loop.time())
                    if honor_retry_after and retry_after:  # a polite client backs off
                        await asyncio.sleep(max(0.0, min(retry_after, stop_at - loop.time())))

            await asyncio.gather(*(worker() for _ in range(concurrency)))
        else:
            in_flight = asyncio.Semaphore(concurrency)

            async def capped(due: float) -> None:
                async with in_flight:
                    await one(due)

            tasks = []
            for i in range(max_requests):
                due = start + i / rate_rps
                if due >= stop_at:
                    break
                await asyncio.sleep(max(0.0, due - loop.time()))
                tasks.append(asyncio.create_task(capped(due)))
            await asyncio.gather(*tasks)
        wall = loop.time() - start
    samples.sort(key=lambda s: s.due_s)
    return samples, wall


async def _scrape(base_url: str, timeout_s: float) -> dict[MetricKey, float] | None:
    import httpx

    try:
        async with httpx.AsyncClient(timeout=timeout_s) as client:
            response = await client.get(f"{base_url}/metrics")
    except httpx.HTTPError:
        return None
    if response.status_code != 200:
        return None
    return parse_metrics(response.text)


async def probe(
    base_url: str, frame: Frame, fields: Sequence[tuple[str, str]] = (), timeout_s: float = 30.0
) -> dict[str, int | None]:
    """One request outside any level: what the frame gives (status, detections, pairs)."""
    import httpx

    body, content_type = multipart_body(frame, fields)
    async with httpx.AsyncClient(timeout=timeout_s) as client:
        response = await client.post(
            f"{base_url}/v1/detect", content=body, headers={"content-type": content_type}
        )
    result: dict[str, int | None] = {"status": response.status_code}
    try:
        answer = response.json()
    except ValueError:
        answer = {}
    for key in ("detections", "pairs"):
        value = answer.get(key) if isinstance(answer, dict) else None
        result[key] = len(value) if isinstance(value, list) else None
    return result


async def wait_ready(base_url: str, timeout_s: float = 60.0) -> None:
    """Poll ``GET /readyz`` until it answers 200; TimeoutError after ``timeout_s``."""
    import httpx

    deadline = time.monotonic() + timeout_s
    async with httpx.AsyncClient(timeout=2.0) as client:
        while True:
            try:
                if (await client.get(f"{base_url}/readyz")).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise TimeoutError(f"{base_url}/readyz not ready after {timeout_s:.0f} s")
            await asyncio.sleep(0.2)


@dataclass(frozen=True)
class LoadConfig:
    """A load test: the levels, their bounds, the arrival model and the client timeout."""

    concurrency: tuple[int, ...] = (1, 2, 4, 8, 16)
    requests: int = 200  # per level
    duration_s: float = 60.0  # per level
    rate_rps: float | None = None
    timeout_s: float = 30.0
    warmup: int = 2  # requests before the first level (not reported)
    fields: tuple[tuple[str, str], ...] = ()  # extra form fields (refine=false, format=kitti)
    honor_retry_after: bool = False  # closed loop: wait Retry-After after a 503


async def run_load(
    base_url: str, frame: Frame, config: LoadConfig, counters: Sequence[str] = ()
) -> list[LevelResult]:
    """Run every level in turn; each with the server stage breakdown from ``/metrics``.

    ``counters`` names extra counter samples to difference per level (besides every
    ``monopair_*_total`` counter, which is always included).
    """
    if config.warmup:
        await run_level(
            base_url, frame, 1, config.warmup, config.duration_s, None, config.timeout_s
        )
    results = []
    for concurrency in config.concurrency:
        before = await _scrape(base_url, config.timeout_s)
        samples, wall = await run_level(
            base_url,
            frame,
            concurrency,
            config.requests,
            config.duration_s,
            config.rate_rps,
            config.timeout_s,
            config.fields,
            config.honor_retry_after,
        )
        after = await _scrape(base_url, config.timeout_s)
        level = summarize(samples, concurrency, config.rate_rps, wall)
        if before is not None and after is not None:
            names = {n for n, _ in after if n.startswith("monopair_") and n.endswith("_total")}
            server_counters = {}
            for name in sorted(names | set(counters)):
                deltas = counter_deltas(before, after, name)
                if deltas:
                    server_counters[name] = deltas
            level = replace(
                level,
                server_stages=stage_breakdown(before, after),
                server_counters=server_counters,
            )
        results.append(level)
    return results


# ----------------------------------------------------------------------------- output


def write_report(report: dict, out_dir: str | Path) -> tuple[Path, Path]:
    """Write ``loadtest.json`` and ``loadtest.png`` into ``out_dir``; their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    json_path = out / "loadtest.json"
    json_path.write_text(json.dumps(report, indent=2) + "\n")
    png_path = out / "loadtest.png"
    plot_levels(report["levels"], png_path, title=report.get("title", "monopair loadtest"))
    return json_path, png_path


def plot_levels(levels: Sequence[dict], path: str | Path, title: str = "") -> None:
    """Latency percentiles (left) and throughput with the 503 share (right) vs concurrency."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conc = [lv["concurrency"] for lv in levels]
    fig, (ax_lat, ax_thr) = plt.subplots(1, 2, figsize=(10, 4))
    for key, style in (("p50", "o-"), ("p95", "s--"), ("p99", "^:")):
        values = [lv["latency_ms"][key] for lv in levels]
        ax_lat.plot(conc, [math.nan if v is None else v for v in values], style, label=key)
    ax_lat.set(xlabel="concurrency (requests in flight)", ylabel="latency of 200s (ms)")
    ax_lat.set_xscale("log", base=2)
    ax_lat.grid(True, alpha=0.3)
    ax_lat.legend()
    ax_thr.plot(conc, [lv["throughput_rps"] for lv in levels], "o-", label="200 / s")
    ax_thr.set(xlabel="concurrency (requests in flight)", ylabel="throughput (200 answers / s)")
    ax_thr.set_xscale("log", base=2)
    ax_thr.set_ylim(bottom=0)
    ax_thr.grid(True, alpha=0.3)
    ax_503 = ax_thr.twinx()
    ax_503.bar(
        conc,
        [100 * lv["rate_503"] for lv in levels],
        width=[c * 0.3 for c in conc],
        alpha=0.3,
        color="tab:red",
        label="503 share",
    )
    ax_503.set(ylabel="503 share (%)", ylim=(0, 100))
    lines = ax_thr.get_legend_handles_labels()
    bars = ax_503.get_legend_handles_labels()
    ax_thr.legend(lines[0] + bars[0], lines[1] + bars[1], loc="upper left")
    for ax in (ax_lat, ax_thr):
        ax.set_xticks(conc, [str(c) for c in conc])
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(args: argparse.Namespace) -> int:
    """``monopair loadtest``: run the levels, print a table, write JSON + PNG."""
    base_url = check_target(args.url, args.allow_remote)
    if args.requests < 1 or args.duration <= 0 or args.timeout <= 0:
        raise ValueError("--requests, --duration and --timeout must be positive")
    if (args.image is None) != (args.calib is None):
        raise ValueError("--image and --calib go together")
    if args.image:
        frame = file_frame(args.image, args.calib)
    elif args.frame == "simple":
        frame = synthetic_frame()
    else:
        frame = scene_frame(args.scene_seed)
    fields = []
    for item in args.field or ():
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise ValueError(f"--field wants NAME=VALUE, got {item!r}")
        fields.append((name, value))
    config = LoadConfig(
        concurrency=tuple(args.concurrency),
        requests=args.requests,
        duration_s=args.duration,
        rate_rps=args.rate,
        timeout_s=args.timeout,
        warmup=args.warmup,
        fields=tuple(fields),
        honor_retry_after=args.honor_retry_after,
    )

    async def go() -> tuple[dict[str, int | None], list[LevelResult]]:
        await wait_ready(base_url, timeout_s=min(60.0, args.timeout * 2))
        answer = await probe(base_url, frame, config.fields, args.timeout)
        return answer, await run_load(base_url, frame, config)

    try:
        answer, results = asyncio.run(go())
    except TimeoutError as exc:  # nothing listening, or a server that never gets ready
        print(f"monopair loadtest: error: {exc}", file=sys.stderr)
        return 2
    levels = [asdict(level) for level in results]
    report = {
        "title": "monopair loadtest",
        "url": base_url,
        "frame": {"source": frame.source, "bytes": len(frame.image), **answer},
        "config": asdict(config),
        "levels": levels,
    }
    json_path, png_path = write_report(report, args.out)
    print(format_table(levels))
    print(f"wrote {json_path} and {png_path}")
    return 0


def format_table(levels: Sequence[dict]) -> str:
    """A Markdown table of the levels (throughput, latency percentiles, 503s, errors)."""
    rows = [
        "| concurrency | requests | 200/s | p50 ms | p95 ms | p99 ms | 503 | errors | timeouts |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]

    def ms(v: float | None) -> str:
        return "-" if v is None else f"{v:.1f}"

    for lv in levels:
        lat = lv["latency_ms"]
        rows.append(
            f"| {lv['concurrency']} | {lv['requests']} | {lv['throughput_rps']:.2f} | "
            f"{ms(lat['p50'])} | {ms(lat['p95'])} | {ms(lat['p99'])} | "
            f"{100 * lv['rate_503']:.1f}% | {100 * lv['error_rate']:.1f}% | {lv['timeouts']} |"
        )
    return "\n".join(rows)
