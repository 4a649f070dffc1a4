"""``/v1/stream``: intrinsics once, then binary frames; answers in order, oldest frames dropped.

Protocol (JSON text messages from the server):
1. client -> one text message: a JSON object of intrinsics and options (``StreamConfig``);
   server -> ``{"ready": true, "queue_frames": N, "model": {...}}``.
2. client -> binary messages, each a JPEG or PNG frame, numbered 0, 1, 2, ... on arrival.
3. server -> per answered frame, in frame order: the ``/v1/detect`` JSON plus ``"frame": i``
   and ``"dropped": [...]`` (frames dropped since the previous answer, never answered), or
   ``{"frame": i, "dropped": [...], "error": {...}}`` for a bad frame (the stream goes on).
At most one frame runs per stream and N wait; a frame arriving at a full queue pushes out the
OLDEST waiting one. A protocol error (no config first, bad config, a second text message)
gets ``{"error": {...}}`` and close code 1008; a model that is not ready, 1013.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING

from starlette.websockets import WebSocket, WebSocketDisconnect

from models.types import Calibration
from monopair.pipeline import PipelineOptions

from .errors import ServiceError, bad_request, too_large
from .inputs import resolve_camera, sniff_image, validate_fields
from .metrics import Metrics
from .predictor import Job, ModelState
from .schemas import StreamConfig
from .settings import ServiceSettings

if TYPE_CHECKING:
    from .predictor import Predictor

POLICY_VIOLATION = 1008
TRY_AGAIN_LATER = 1013
# what sending to / reading from a closed socket raises (uvicorn's ClientDisconnected is an OSError)
CLIENT_GONE = (WebSocketDisconnect, OSError, RuntimeError)


@dataclass(frozen=True)
class Frame:
    index: int
    data: bytes
    received_at: float


async def _refuse(websocket: WebSocket, error: ServiceError, code: int) -> None:
    """Say what is wrong, then close (quietly, if the client has already gone)."""
    with contextlib.suppress(*CLIENT_GONE):
        await websocket.send_text(error.to_json().decode())
        await websocket.close(code)


async def _read_config(websocket: WebSocket) -> tuple[Calibration, PipelineOptions] | None:
    message = await websocket.receive()
    if message["type"] == "websocket.disconnect":
        return None
    text = message.get("text")
    if text is None:
        raise bad_request("the first message must be JSON text with the intrinsics", "config")
    try:
        raw = json.loads(text)
    except (ValueError, RecursionError):
        raise bad_request("the first message is not valid JSON", "config") from None
    if not isinstance(raw, dict):
        raise bad_request("the first message must be a JSON object", "config")
    config = validate_fields(StreamConfig, raw)
    camera = resolve_camera(config)
    return camera, config.to_options()


async def run_stream(
    websocket: WebSocket, predictor: Predictor, settings: ServiceSettings, metrics: Metrics
) -> None:
    """Serve one WebSocket stream until the client leaves (or breaks the protocol)."""
    await websocket.accept()
    if predictor.state is not ModelState.READY:
        await _refuse(
            websocket, ServiceError(503, "model_unavailable", predictor.reason), TRY_AGAIN_LATER
        )
        return
    if predictor.streams >= settings.max_streams:
        busy = ServiceError(
            503,
            "too_many_streams",
            f"{predictor.streams} streams are open, the limit is {settings.max_streams}; "
            "try again later",
        )
        await _refuse(websocket, busy, TRY_AGAIN_LATER)
        return
    predictor.streams += 1
    try:
        await _serve_stream(websocket, predictor, settings, metrics)
    finally:
        predictor.streams -= 1


async def _serve_stream(
    websocket: WebSocket, predictor: Predictor, settings: ServiceSettings, metrics: Metrics
) -> None:
    try:
        config = await _read_config(websocket)
    except ServiceError as exc:
        await _refuse(websocket, exc, POLICY_VIOLATION)
        return
    if config is None:
        return
    camera, options = config
    limit = settings.stream_queue_frames
    await websocket.send_json(
        {"ready": True, "queue_frames": limit, "model": predictor.model_summary}
    )
    pending: deque[Frame] = deque()
    dropped: list[int] = []
    arrived = asyncio.Event()
    state = websocket.scope.setdefault("state", {})
    counts = {"frames": 0, "dropped": 0}

    async def receive_frames() -> ServiceError | None:
        index = 0
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return None
            data = message.get("bytes")
            if data is None:
                return bad_request(
                    "send the intrinsics once; frames after it must be binary", "frame"
                )
            metrics.stream_frames.inc()
            counts["frames"] += 1
            if len(pending) >= limit:
                oldest = pending.popleft()
                dropped.append(oldest.index)
                metrics.stream_dropped.inc()
                counts["dropped"] += 1
            pending.append(Frame(index, data, time.perf_counter()))
            index += 1
            arrived.set()

    async def answer_frames() -> None:
        while True:
            while not pending:
                arrived.clear()
                await arrived.wait()
            frame = pending.popleft()
            text = await _answer(frame)
            await websocket.send_text(text)

    async def _answer(frame: Frame) -> str:
        try:
            if len(frame.data) > settings.max_upload_bytes:
                raise too_large(
                    f"frame of {len(frame.data)} bytes exceeds {settings.max_upload_bytes}",
                    "frame",
                )
            sniff_image(frame.data, "frame")
            job = Job(
                image=frame.data,
                camera=camera,
                options=options,
                output="json",
                received_at=frame.received_at,
                deadline=frame.received_at + settings.request_timeout_s,
            )
            outcome = await predictor.run(job, wait_for_slot=True)
        except ServiceError as exc:
            head = {"frame": frame.index, "dropped": _take(dropped)}
            return json.dumps(head | exc.to_dict())
        return outcome.json_with({"frame": frame.index, "dropped": _take(dropped)}).decode()

    receiving = asyncio.create_task(receive_frames())
    answering = asyncio.create_task(answer_frames())
    try:
        done, _ = await asyncio.wait({receiving, answering}, return_when=asyncio.FIRST_COMPLETED)
        if answering in done:  # it only ends by failing: the client left, or a real error
            failure = answering.exception()
            if failure is not None and not isinstance(failure, CLIENT_GONE):
                raise failure
        else:
            protocol_error = receiving.result()
            if protocol_error is not None:
                answering.cancel()
                await _refuse(websocket, protocol_error, POLICY_VIOLATION)
    except CLIENT_GONE:
        pass
    finally:
        for task in (receiving, answering):
            task.cancel()
        await asyncio.gather(receiving, answering, return_exceptions=True)
        state["frames"], state["dropped"] = counts["frames"], counts["dropped"]


def _take(dropped: list[int]) -> list[int]:
    taken = list(dropped)
    dropped.clear()
    return taken
