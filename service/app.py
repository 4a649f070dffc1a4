"""The FastAPI app: ``create_app(settings)``. Routes validate, hand the work to the
:class:`~service.predictor.Predictor` and map the outcome to HTTP; nothing CPU-heavy runs on
the event loop."""

from __future__ import annotations

import asyncio
import concurrent.futures as cf
import json
import logging
import time
from collections.abc import AsyncIterator, Awaitable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any, NoReturn, TypeVar

from fastapi import FastAPI, Request, WebSocket
from fastapi.exceptions import RequestValidationError
from fastapi.responses import (
    HTMLResponse,
    JSONResponse,
    PlainTextResponse,
    Response,
    StreamingResponse,
)
from prometheus_client import CONTENT_TYPE_LATEST
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.staticfiles import StaticFiles

from .access import AccessMiddleware
from .errors import ServiceError, bad_request, invalid, unsupported
from .inputs import (
    FIELD_OVERHEAD_BYTES,
    Upload,
    check_declared_length,
    decode_base64_image,
    read_body,
    read_multipart,
    resolve_camera,
    sniff_image,
    validate_fields,
    validate_json,
)
from .limits import BodyBudgetMiddleware, HeaderLimitMiddleware
from .metrics import Metrics
from .predictor import Job, ModelState, Outcome, Predictor
from .render import load_renderer
from .schemas import (
    QUERY_OPTIONS,
    BatchFields,
    DetectFields,
    DetectJsonRequest,
    DetectResponse,
    ErrorResponse,
    QueryOptions,
)
from .settings import ServiceSettings, available_cpus, plan_threads
from .stream import run_stream

T = TypeVar("T")
log = logging.getLogger("monopair.service")
STATIC = Path(__file__).parent / "static"
DETECT_FIELDS = frozenset(DetectFields.model_fields)
BATCH_FIELDS = frozenset(BatchFields.model_fields)

DESCRIPTION = """MonoPair monocular 3D object detection (CVPR 2020) on CPU: an image plus the
camera intrinsics in, KITTI-style 3D boxes with uncertainties, the pair constraints and
per-stage latency out. Errors are JSON: `{"error": {"status", "code", "message", "field"}}`.
Stage timings are in the body (`timings_ms`), the `Server-Timing` header and `/metrics`."""


def create_app(settings: ServiceSettings | None = None) -> FastAPI:
    """The service app; the model loads and warms up in the lifespan (see ``/readyz``)."""
    settings = settings or ServiceSettings()
    plan = plan_threads(settings.workers, settings.intra_op_threads, available_cpus())
    metrics = Metrics()
    predictor = Predictor(settings, plan, metrics)

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        # A thread of its own, gone after the load: ORT's denormal-as-zero option changes the
        # floating-point mode of the thread that creates a session, which no pooled thread keeps.
        loader = cf.ThreadPoolExecutor(1, thread_name_prefix="monopair-loader")
        loading = asyncio.get_running_loop().run_in_executor(loader, predictor.load)
        loader.shutdown(wait=False)
        try:
            yield
        finally:
            await loading
            await predictor.shutdown()
            log.info("shutdown", extra={"fields": {"event": "shutdown", "drained": True}})

    app = FastAPI(
        title="monopair",
        version="1",
        description=DESCRIPTION,
        lifespan=lifespan,
        docs_url="/docs",
        redoc_url=None,
    )
    app.state.settings, app.state.predictor, app.state.metrics = settings, predictor, metrics
    app.add_middleware(
        BodyBudgetMiddleware,
        budget=settings.max_inflight_bytes,
        unknown_length=settings.max_upload_bytes,
        retry_after_s=settings.retry_after_s,
    )
    app.add_middleware(HeaderLimitMiddleware, max_bytes=settings.max_header_bytes)
    app.add_middleware(AccessMiddleware, metrics=metrics)  # outermost: logs the limits' errors
    _add_error_handlers(app)

    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    @app.get("/", include_in_schema=False)
    async def index() -> HTMLResponse:
        return HTMLResponse((STATIC / "index.html").read_text(encoding="utf-8"))

    @app.get("/healthz", tags=["ops"], summary="Liveness: the process answers")
    async def healthz() -> dict[str, str]:
        return {"status": "ok"}

    @app.get(
        "/readyz",
        tags=["ops"],
        summary="Readiness: the model is loaded and warmed up",
        responses={503: {"description": "loading, or the model is unusable (see reason)"}},
    )
    async def readyz() -> JSONResponse:
        ready = predictor.state is ModelState.READY
        body = {"ready": ready, "state": predictor.state.value, "reason": predictor.reason}
        return JSONResponse(body, status_code=200 if ready else 503)

    @app.get(
        "/v1/model",
        tags=["model"],
        summary="Model metadata: layout, classes, input size, hashes, runtime threads",
        responses={503: {"model": ErrorResponse}},
    )
    async def model() -> dict[str, Any]:
        return predictor.describe()

    @app.get(
        "/metrics",
        tags=["ops"],
        summary="Prometheus metrics (text exposition format)",
        response_class=PlainTextResponse,
        responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}}}},
    )
    async def prometheus() -> Response:
        return Response(metrics.render(), media_type=CONTENT_TYPE_LATEST)

    detect_doc: dict[str, Any] = {
        "tags": ["detect"],
        "summary": "3D detection on one image",
        "description": (
            "multipart/form-data (`image` file plus fields) or application/json (`image` as "
            "base64). Intrinsics one way: `calib` (KITTI calib file or 'P2:' line), `K` "
            "(3x3 JSON) or `fx`, `fy`, `cx`, `cy`. `format=kitti` answers KITTI label lines "
            "(text/plain); `render=true` answers the drawing (image/png). The options "
            "`format`, `refine`, `render`, `score_threshold` may also be query parameters; "
            "one given both ways with different values is a 422."
        ),
        "openapi_extra": {
            "requestBody": _detect_request_body(),
            "parameters": _query_option_parameters(),
        },
        "responses": _detect_responses(),
    }

    @app.post("/v1/detect", **detect_doc)
    @app.post("/detect", operation_id="detect_design_card", **detect_doc)
    async def detect(request: Request) -> Response:
        received = time.perf_counter()
        query = _query_options(request)
        predictor.ensure_capacity()
        fields, image = await _within(settings, _read_detect(request, settings, query))
        upload_ms = (time.perf_counter() - received) * 1000.0
        sniff_image(image)
        camera = resolve_camera(fields)
        renderer = load_renderer() if fields.render else None
        job = Job(
            image=image,
            camera=camera,
            options=fields.to_options(),
            output="png" if fields.render else fields.format,
            received_at=received,
            deadline=received + settings.request_timeout_s,
            timings={"upload_read": upload_ms},
            renderer=renderer,
        )
        outcome = await predictor.run(job)
        request.state.timings_ms = _rounded(outcome.timings)
        request.state.detections = outcome.detections
        body = outcome.json_with() if outcome.media_type == "application/json" else outcome.body
        return Response(
            body,
            media_type=outcome.media_type,
            headers={"Server-Timing": server_timing(outcome.timings)},
        )

    @app.post(
        "/v1/detect/batch",
        tags=["detect"],
        summary="3D detection on many images of one camera, streamed as NDJSON",
        description=(
            "multipart/form-data with one or more `images` files and one set of intrinsics "
            "and options. Answers application/x-ndjson: one line per image as it finishes "
            "(`index`, `filename`, then the /v1/detect JSON or an `error`), then a "
            "`summary` line. Problems with the request itself are a 4xx before streaming; "
            "a bad image is an `error` line with its status, the others still run."
        ),
        openapi_extra={"requestBody": _batch_request_body(settings.max_batch_images)},
        responses=_batch_responses(),
    )
    async def detect_batch(request: Request) -> Response:
        received = time.perf_counter()
        _reject_query(request)
        predictor.ensure_capacity()
        if _mime(request) == "application/x-www-form-urlencoded":
            raise invalid("missing_field", "field 'images' is required (files)", "images")
        if _mime(request) != "multipart/form-data":
            _empty_or_unsupported(request, "multipart/form-data")
        form = await _within(
            settings,
            read_multipart(
                request,
                settings.max_batch_bytes,
                frozenset({"images"}),
                BATCH_FIELDS,
                max_files=settings.max_batch_images + 2,
            ),
        )
        uploads = form.files.get("images", [])
        if not uploads:
            raise invalid(
                "missing_field", "field 'images' is required (one or more files)", "images"
            )
        if len(uploads) > settings.max_batch_images:
            raise invalid(
                "too_many_images",
                f"{len(uploads)} images exceed the batch limit of {settings.max_batch_images}",
                "images",
            )
        fields = validate_fields(BatchFields, form.fields)
        camera = resolve_camera(fields)
        upload_ms = (time.perf_counter() - received) * 1000.0
        lines = _batch_lines(predictor, settings, uploads, camera, fields, upload_ms, received)
        return StreamingResponse(lines, media_type="application/x-ndjson")

    @app.websocket("/v1/stream")
    async def stream(websocket: WebSocket) -> None:
        await run_stream(websocket, predictor, settings, metrics)

    return app


async def _within(settings: ServiceSettings, reading: Awaitable[T]) -> T:
    """The upload, read under the request deadline (408: a client too slow to send it)."""
    try:
        return await asyncio.wait_for(reading, timeout=settings.request_timeout_s)
    except TimeoutError:
        raise ServiceError(
            408,
            "request_timeout",
            f"the upload took longer than {settings.request_timeout_s:g} s",
        ) from None


def _rounded(timings: dict[str, float]) -> dict[str, float]:
    return {k: round(v, 3) for k, v in timings.items()}


def server_timing(timings: dict[str, float]) -> str:
    """The W3C Server-Timing header value: ``stage;dur=ms, ...``."""
    return ", ".join(f"{stage};dur={ms:.3f}" for stage, ms in timings.items())


def _mime(request: Request) -> str:
    return request.headers.get("content-type", "").split(";")[0].strip().lower()


def _query_option_parameters() -> list[dict[str, Any]]:
    schema = QueryOptions.model_json_schema()["properties"]
    return [
        {"name": name, "in": "query", "required": False, "schema": schema[name]}
        for name in QUERY_OPTIONS
    ]


def _query_options(request: Request) -> dict[str, str]:
    """The options given as query parameters (only those; each at most once)."""
    out: dict[str, str] = {}
    for name, value in request.query_params.multi_items():
        if name not in QUERY_OPTIONS:
            raise invalid(
                "unknown_field",
                f"unknown query parameter {name!r} (options allowed in the query: "
                f"{', '.join(QUERY_OPTIONS)})",
                name,
            )
        if name in out:
            raise invalid("duplicate_field", f"query parameter {name!r} given twice", name)
        out[name] = value
    return out


def _merge_query(fields: DetectFields, given: set[str], query: dict[str, str]) -> DetectFields:
    """Body fields (``given``: the names the body set) plus the query's options, validated
    alike; one option with two different values is a 422."""
    options = validate_fields(QueryOptions, query).model_dump(exclude_unset=True)
    for name, value in options.items():
        if name in given and getattr(fields, name) != value:
            raise invalid(
                "conflicting_field",
                f"{name!r} is {value!r} in the query but {getattr(fields, name)!r} in the body",
                name,
            )
    return fields.model_copy(update=options)


def _reject_query(request: Request) -> None:
    if request.query_params:
        name = next(iter(request.query_params.keys()))
        raise invalid(
            "unknown_field",
            f"unknown query parameter {name!r}: options are body fields",
            name,
        )


def _empty_or_unsupported(request: Request, expected: str) -> NoReturn:
    if request.headers.get("content-length") in (None, "0") and not _mime(request):
        raise bad_request(f"empty body: send {expected}")
    mime = _mime(request) or "none"
    raise unsupported(f"Content-Type {mime!r} is not supported: send {expected}")


async def _read_detect(
    request: Request, settings: ServiceSettings, query: dict[str, str]
) -> tuple[DetectFields, bytes]:
    """(fields, image bytes) from a multipart or JSON body plus the query's options."""
    if request.headers.get("content-length") == "0":
        raise bad_request("empty body: send multipart/form-data or application/json")
    mime = _mime(request)
    if mime == "multipart/form-data":
        form = await read_multipart(
            request,
            settings.max_upload_bytes + FIELD_OVERHEAD_BYTES,
            frozenset({"image"}),
            DETECT_FIELDS,
            max_files=3,
        )
        images = form.files.get("image", [])
        if len(images) != 1:
            raise invalid(
                "missing_field" if not images else "duplicate_field",
                "exactly one 'image' file is required",
                "image",
            )
        fields = validate_fields(DetectFields, form.fields)
        fields = _merge_query(fields, set(form.fields), query)
        image = images[0].data
    elif mime == "application/json":
        limit = settings.max_upload_bytes * 4 // 3 + FIELD_OVERHEAD_BYTES
        check_declared_length(request, limit)
        request_json = validate_json(DetectJsonRequest, await read_body(request, limit))
        image = decode_base64_image(request_json.image)
        fields = _merge_query(request_json, set(request_json.model_fields_set), query)
    elif mime == "application/x-www-form-urlencoded":  # a form without a file in it
        raise invalid(
            "missing_field", "field 'image' is required: send it as multipart/form-data", "image"
        )
    else:
        _empty_or_unsupported(request, "multipart/form-data or application/json")
    if len(image) > settings.max_upload_bytes:
        raise ServiceError(
            413,
            "too_large",
            f"image of {len(image)} bytes exceeds the limit of {settings.max_upload_bytes} bytes",
            "image",
        )
    return fields, image


async def _batch_lines(
    predictor: Predictor,
    settings: ServiceSettings,
    uploads: list[Upload],
    camera: Any,
    fields: BatchFields,
    upload_ms: float,
    received: float,
) -> AsyncIterator[bytes]:
    """NDJSON lines in completion order; at most ``workers`` of this batch in flight."""
    gate = asyncio.Semaphore(predictor.plan.workers)
    options = fields.to_options()

    async def one(index: int, upload: Upload) -> tuple[bool, bytes]:
        head = {"index": index, "filename": upload.filename}
        async with gate:
            try:
                sniff_image(upload.data, "images")
                start = time.perf_counter()
                job = Job(
                    image=upload.data,
                    camera=camera,
                    options=options,
                    output=fields.format,
                    received_at=start,
                    deadline=start + settings.request_timeout_s,
                )
                outcome = await predictor.run(job, wait_for_slot=True)
            except ServiceError as exc:
                return False, json.dumps(head | exc.to_dict()).encode()
        return True, _batch_line(outcome, head)

    tasks = [asyncio.create_task(one(i, u)) for i, u in enumerate(uploads)]
    ok = 0
    try:
        for next_done in asyncio.as_completed(tasks):
            succeeded, line = await next_done
            ok += succeeded
            yield line + b"\n"
        summary = {
            "images": len(uploads),
            "ok": ok,
            "failed": len(uploads) - ok,
            "upload_read_ms": round(upload_ms, 3),
            "total_ms": round((time.perf_counter() - received) * 1000.0, 3),
        }
        yield json.dumps({"summary": summary}).encode() + b"\n"
    finally:
        for task in tasks:
            task.cancel()


def _batch_line(outcome: Outcome, head: dict[str, Any]) -> bytes:
    if outcome.media_type == "application/json":
        body = outcome.json_with(head)
    else:
        body = json.dumps(
            head | {"kitti": outcome.body.decode(), "timings_ms": _rounded(outcome.timings)}
        ).encode()
    return body


def _add_error_handlers(app: FastAPI) -> None:
    def respond(request: Request, error: ServiceError) -> JSONResponse:
        request.state.error = error.code
        return JSONResponse(error.to_dict(), status_code=error.status, headers=error.headers)

    @app.exception_handler(ServiceError)
    async def service_error(request: Request, exc: ServiceError) -> JSONResponse:
        return respond(request, exc)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
        error = ServiceError(
            exc.status_code, code, str(exc.detail), headers=dict(exc.headers or {})
        )
        return respond(request, error)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        first = exc.errors()[0] if exc.errors() else {"loc": (), "msg": "invalid request"}
        field = ".".join(str(p) for p in first.get("loc", ()))
        return respond(request, invalid("invalid_field", f"{field}: {first['msg']}", field))


# ----------------------------------------------------------------------------- OpenAPI


def _multipart_properties(model: type[BatchFields]) -> dict[str, Any]:
    """The model's fields as multipart form fields (all text; K as a JSON string)."""
    properties: dict[str, Any] = {}
    for name, schema in model.model_json_schema()["properties"].items():
        schema = dict(schema)
        variants = [s for s in schema.pop("anyOf", []) if s.get("type") != "null"]
        if variants:
            schema.update(variants[0])
        if name == "K":
            schema = {"type": "string", "description": schema.get("description", "")}
            schema["example"] = "[[721.5377,0,609.5593],[0,721.5377,172.854],[0,0,1]]"
        schema.pop("title", None)
        if "examples" in schema:
            schema["example"] = schema.pop("examples")[0]
        properties[name] = schema
    return properties


PINHOLE_FIELDS = ("fx", "fy", "cx", "cy")
# Exactly one intrinsics source: calib, K, or all four pinhole numbers (the others absent).
INTRINSICS_ONE_OF = [
    {"required": ["calib"], "not": {"anyOf": [{"required": [n]} for n in ("K", *PINHOLE_FIELDS)]}},
    {"required": ["K"], "not": {"anyOf": [{"required": [n]} for n in ("calib", *PINHOLE_FIELDS)]}},
    {"required": list(PINHOLE_FIELDS), "not": {"anyOf": [{"required": ["calib"]}, {"required": ["K"]}]}},
]  # fmt: skip


def _detect_request_body() -> dict[str, Any]:
    json_schema = DetectJsonRequest.model_json_schema()
    json_schema["additionalProperties"] = False
    json_schema["oneOf"] = INTRINSICS_ONE_OF
    return {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["image"],
                    "additionalProperties": False,
                    "oneOf": INTRINSICS_ONE_OF,
                    "properties": {
                        "image": {
                            "type": "string",
                            "format": "binary",
                            "minLength": 1,
                            "description": "JPEG or PNG",
                        },
                        **_multipart_properties(DetectFields),
                    },
                }
            },
            "application/json": {"schema": json_schema},
        },
    }


def _batch_request_body(max_images: int) -> dict[str, Any]:
    return {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["images"],
                    "additionalProperties": False,
                    "oneOf": INTRINSICS_ONE_OF,
                    "properties": {
                        "images": {
                            "type": "array",
                            "items": {"type": "string", "format": "binary", "minLength": 1},
                            "minItems": 1,
                            "maxItems": max_images,
                        },
                        **_multipart_properties(BatchFields),
                    },
                }
            }
        },
    }


_ERRORS: dict[int | str, dict[str, Any]] = {
    400: {"model": ErrorResponse, "description": "empty or malformed body"},
    408: {"model": ErrorResponse, "description": "the upload outlived the request deadline"},
    413: {"model": ErrorResponse, "description": "upload over the byte or pixel limit"},
    415: {"model": ErrorResponse, "description": "not JPEG/PNG, or an unsupported body type"},
    422: {"model": ErrorResponse, "description": "bad intrinsics, options or unknown fields"},
    503: {"model": ErrorResponse, "description": "overloaded (Retry-After) or model not ready"},
    504: {"model": ErrorResponse, "description": "the per-request deadline passed"},
}


def _detect_responses() -> dict[int | str, dict[str, Any]]:
    kitti_line = (
        "Car 0.00 0 -1.57 570.12 170.33 650.90 220.41 1.52 1.63 3.88 -1.20 1.71 20.15 -1.63 0.91\n"
    )
    return {
        200: {
            "model": DetectResponse,
            "description": "detections (JSON), KITTI label lines, or the drawing",
            "content": {
                "text/plain": {"schema": {"type": "string"}, "example": kitti_line},
                "image/png": {"schema": {"type": "string", "format": "binary"}},
            },
        },
        **_ERRORS,
        501: {"model": ErrorResponse, "description": "render=true but viz.draw is not built in"},
    }


def _batch_responses() -> dict[int | str, dict[str, Any]]:
    return {
        200: {
            "description": "one JSON line per image as it finishes, then a summary line",
            "content": {"application/x-ndjson": {"schema": {"type": "string"}}},
        },
        **_ERRORS,
    }
