"""The model behind the routes: loading and warm-up, a bounded worker pool with admission
control, per-request deadlines, and the one place where stage timings are measured."""

from __future__ import annotations

import asyncio
import concurrent.futures as cf
import enum
import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from models.runtime import ModelError, RuntimeOptions, describe
from models.types import Calibration
from monopair.images import ImageError, decode_image
from monopair.pipeline import DetectionResult, Detector, PipelineOptions
from monopair.serialize import result_to_dict, result_to_kitti

from .errors import (
    ServiceError,
    deadline_exceeded,
    invalid,
    overloaded,
    too_large,
    unavailable,
    unsupported,
)
from .inputs import check_principal_point
from .metrics import Metrics
from .settings import ServiceSettings, ThreadPlan

log = logging.getLogger("monopair.service")

Renderer = Callable[..., NDArray[np.uint8]]
KITTI_K = [[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]]


class ModelState(enum.Enum):
    LOADING = "loading"
    READY = "ready"
    FAILED = "failed"


class Cancelled(Exception):
    """The job's deadline passed (or its caller gave up) between two stages."""


@dataclass
class Job:
    """One image to detect on; ``timings`` arrives holding ``upload_read``."""

    image: bytes
    camera: Calibration
    options: PipelineOptions
    output: str  # "json" | "kitti" | "png"
    received_at: float  # time.perf_counter() when the request began
    deadline: float  # time.perf_counter() past which the answer is useless
    timings: dict[str, float] = field(default_factory=dict)
    renderer: Renderer | None = None
    admitted_at: float = 0.0
    cancelled: threading.Event = field(default_factory=threading.Event)

    def check(self) -> None:
        if self.cancelled.is_set() or time.perf_counter() > self.deadline:
            raise Cancelled


@dataclass
class Outcome:
    """A finished job. JSON output keeps the encoded object so fields can be appended."""

    media_type: str
    body: bytes
    timings: dict[str, float]
    detections: int

    def json_with(self, extra: dict[str, Any] | None = None) -> bytes:
        """The JSON body with ``timings_ms`` (and ``extra``) appended to the object."""
        tail = {"timings_ms": {k: round(v, 3) for k, v in self.timings.items()}} | (extra or {})
        return self.body[:-1] + b"," + json.dumps(tail, separators=(",", ":")).encode()[1:]


def _lap(timings: dict[str, float], stage: str, tic: float) -> float:
    now = time.perf_counter()
    timings[stage] = (now - tic) * 1000.0
    return now


class Predictor:
    """Owns the Detector and the worker pool; all CPU work runs through :meth:`run`."""

    def __init__(self, settings: ServiceSettings, plan: ThreadPlan, metrics: Metrics) -> None:
        self.settings, self.plan, self.metrics = settings, plan, metrics
        self.state = ModelState.LOADING
        self.reason = "model is loading and warming up"
        self.detector: Detector | None = None
        self.model_summary: dict[str, str] = {}
        self.capacity = plan.workers + settings.queue_limit
        # Streams together hold at most half the slots: HTTP clients always find the rest.
        self.stream_capacity = max(1, self.capacity // 2)
        self._stream_admitted = 0
        self.streams = 0  # open WebSocket streams (service.stream counts them)
        self._pool = cf.ThreadPoolExecutor(plan.workers, thread_name_prefix="monopair-worker")
        self._admitted = 0  # touched on the event loop only
        self._waiters: list[asyncio.Future[None]] = []
        self._loop: asyncio.AbstractEventLoop | None = None

    # ------------------------------------------------------------------ lifecycle

    def load(self) -> None:
        """Load the ONNX model and warm it up (blocking; the lifespan runs it in a thread)."""
        exact_int8 = self.settings.exact_int8
        try:
            runtime = RuntimeOptions(
                intra_op_threads=self.plan.intra_op_threads,
                inter_op_threads=1,
                allow_spinning=self.settings.allow_spinning,
                exact_int8=None if exact_int8 == "auto" else exact_int8,
            )
            detector = Detector(self.settings.model_path, runtime)
            self._warm_up(detector)
        except ModelError as exc:
            self._fail(str(exc))
            return
        except Exception as exc:  # a model that loads but cannot run is just as unusable
            self._fail(f"model {Path(self.settings.model_path).name} failed warm-up: {exc!r}")
            return
        info = detector.model.info
        self.model_summary = {
            "name": Path(info.path).name,
            "version": info.metadata.get("version", ""),
            "sha256": info.sha256,
            "layout_hash": info.layout.hash,
        }
        self.detector = detector
        self.state, self.reason = ModelState.READY, "ready"
        self.metrics.ready.set(1)
        log.info("model ready", extra={"fields": {"event": "model_ready", **self.model_summary}})

    def _warm_up(self, detector: Detector) -> None:
        rng = np.random.default_rng(0)
        image = rng.integers(0, 256, (375, 1242, 3), dtype=np.uint8)
        camera = Calibration.from_K(KITTI_K)
        for _ in range(self.settings.warmup_runs):
            detector.detect(image, camera, PipelineOptions(score_threshold=0.0))

    def _fail(self, reason: str) -> None:
        self.state, self.reason = ModelState.FAILED, reason
        log.error("model failed", extra={"fields": {"event": "model_failed", "reason": reason}})

    def describe(self) -> dict[str, Any]:
        if self.detector is None:
            raise unavailable(self.reason, self._retry_after())
        return describe(self.detector.model.info) | {
            "runtime": {
                "workers": self.plan.workers,
                "intra_op_threads": self.plan.intra_op_threads,
                "cpus": self.plan.cpus,
                "queue_limit": self.settings.queue_limit,
                "exact_int8": self.detector.model.exact_int8,  # as the session runs
                "exact_int8_setting": self.settings.exact_int8,
            }
        }

    @property
    def classes(self) -> tuple[str, ...]:
        assert self.detector is not None
        return self.detector.classes

    async def shutdown(self) -> None:
        """Finish admitted work (queued included), then stop the workers."""
        await asyncio.to_thread(self._pool.shutdown, wait=True)

    # ------------------------------------------------------------------ admission

    def _retry_after(self) -> int | None:
        return self.settings.retry_after_s if self.state is ModelState.LOADING else None

    def ensure_ready(self) -> None:
        if self.state is not ModelState.READY:
            raise unavailable(self.reason, self._retry_after())

    def has_capacity(self) -> bool:
        return self._admitted < self.capacity

    def ensure_capacity(self) -> None:
        """Fail fast (503 + Retry-After) when the workers and the queue are full."""
        self.ensure_ready()
        if not self.has_capacity():
            raise overloaded(self.settings.retry_after_s)

    def _stream_may_run(self) -> bool:
        return self.has_capacity() and self._stream_admitted < self.stream_capacity

    async def _wait_for_slot(self) -> None:
        """A stream frame's wait: a free slot within the streams' share."""
        while not self._stream_may_run():
            waiter = asyncio.get_running_loop().create_future()
            self._waiters.append(waiter)
            try:
                await waiter
            finally:
                if waiter in self._waiters:
                    self._waiters.remove(waiter)

    def _release(self, future: cf.Future[Outcome], stream: bool) -> None:
        self._admitted -= 1
        self._stream_admitted -= int(stream)
        if future.cancelled():  # never reached a worker
            self.metrics.queued.dec()
        while self._waiters:
            waiter = self._waiters.pop(0)
            if not waiter.done():
                waiter.set_result(None)
                break

    async def run(self, job: Job, wait_for_slot: bool = False) -> Outcome:
        """Run ``job`` on a worker under its deadline: 503 when full (unless waiting), 504 late.

        ``wait_for_slot`` (stream frames) waits for a slot within the streams' share
        (``stream_capacity``) instead of failing.

        A job past its deadline is cancelled if still queued and stops at its next stage
        boundary if running; its slot stays taken until the worker lets go of it.
        """
        self.ensure_ready()
        if wait_for_slot:
            await self._wait_for_slot()
        elif not self.has_capacity():
            raise overloaded(self.settings.retry_after_s)
        loop = asyncio.get_running_loop()
        self._admitted += 1
        self._stream_admitted += int(wait_for_slot)
        self.metrics.queued.inc()
        job.admitted_at = time.perf_counter()
        future = self._pool.submit(self._execute, job)
        future.add_done_callback(
            lambda f: loop.call_soon_threadsafe(self._release, f, wait_for_slot)
        )
        waiting = asyncio.wrap_future(future)
        waiting.add_done_callback(_consume)
        try:
            remaining = max(job.deadline - time.perf_counter(), 0.0)
            return await asyncio.wait_for(asyncio.shield(waiting), timeout=remaining)
        except (TimeoutError, asyncio.CancelledError) as exc:
            job.cancelled.set()
            future.cancel()
            if isinstance(exc, TimeoutError):
                raise deadline_exceeded(self.settings.request_timeout_s) from None
            raise
        except Cancelled:
            raise deadline_exceeded(self.settings.request_timeout_s) from None

    # ------------------------------------------------------------------ the work

    def _execute(self, job: Job) -> Outcome:
        """Decode, detect, serialize (on a worker thread); stage timings measured here."""
        self.metrics.queued.dec()
        self.metrics.in_flight.inc()
        try:
            detector = self.detector
            assert detector is not None
            timings = job.timings
            tic = _lap(timings, "queue_wait", job.admitted_at)
            job.check()
            image = _decode(job.image, self.settings.max_pixels)
            height, width = image.shape[:2]
            check_principal_point(job.camera, (width, height), self.settings.principal_point_margin)
            tic = _lap(timings, "image_decode", tic)
            job.check()
            result = detector.detect(image, job.camera, job.options)
            timings.update(result.timings_ms)
            tic = time.perf_counter()
            job.check()
            outcome = self._serialize(job, image, result, tic)
            timings["total"] = (time.perf_counter() - job.received_at) * 1000.0
            self.metrics.observe_stages(timings)
            return outcome
        finally:
            self.metrics.in_flight.dec()

    def _serialize(
        self, job: Job, image: NDArray[np.uint8], result: DetectionResult, tic: float
    ) -> Outcome:
        assert self.detector is not None
        classes = self.detector.classes
        timings = job.timings
        n = len(result.detections)
        if job.output == "png":
            assert job.renderer is not None
            drawing = job.renderer(image, result, job.camera, classes)
            tic = _lap(timings, "render", tic)
            body = encode_png(drawing)
            _lap(timings, "serialize", tic)
            return Outcome("image/png", body, timings, n)
        if job.output == "kitti":
            text = result_to_kitti(result, classes)
            _lap(timings, "serialize", tic)
            return Outcome("text/plain; charset=utf-8", text.encode(), timings, n)
        payload = result_to_dict(result, classes) | {"model": self.model_summary}
        try:
            body = json.dumps(payload, allow_nan=False, separators=(",", ":")).encode()
        except ValueError:
            raise invalid(
                "non_finite_result",
                "these intrinsics make the 3D boxes non-finite: check fx, fy, cx, cy",
            ) from None
        _lap(timings, "serialize", tic)
        return Outcome("application/json", body, timings, n)


def _consume(future: asyncio.Future[Outcome]) -> None:
    """Retrieve the exception of an abandoned job so asyncio does not log it as lost."""
    if not future.cancelled():
        future.exception()


def _decode(data: bytes, max_pixels: int) -> NDArray[np.uint8]:
    try:
        return decode_image(data, max_pixels)
    except ImageError as exc:
        if exc.unsupported:
            raise unsupported(str(exc), "image") from None
        if exc.too_large:
            raise too_large(str(exc), "image") from None
        raise invalid("invalid_image", str(exc), "image") from None


def encode_png(rgb: NDArray[np.uint8]) -> bytes:
    """PNG bytes of an (H, W, 3) uint8 RGB array."""
    array = np.asarray(rgb)
    if array.dtype != np.uint8 or array.ndim != 3 or array.shape[2] != 3:
        raise ServiceError(
            500, "render_failed", f"renderer returned {array.dtype} {array.shape}, not RGB uint8"
        )
    ok, buf = cv2.imencode(".png", cv2.cvtColor(array, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ServiceError(500, "render_failed", "PNG encoding failed")
    return buf.tobytes()
