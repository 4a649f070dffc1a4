"""Request bodies -> validated inputs: size limits enforced while reading, multipart and JSON
parsing, image sniffing, and the camera checks (every problem a ``ServiceError`` 4xx)."""

from __future__ import annotations

import base64
import binascii
import math
from collections.abc import AsyncGenerator, Mapping
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
from pydantic import BaseModel, ValidationError
from starlette.datastructures import UploadFile
from starlette.formparsers import MultiPartException, MultiPartParser
from starlette.requests import Request

from kitti.io import parse_camera
from models.types import Calibration
from monopair.images import image_format

from .errors import ServiceError, bad_request, invalid, too_large, unsupported
from .schemas import IntrinsicsFields

FIELD_OVERHEAD_BYTES = 64 << 10  # room for form fields and multipart framing
MAX_TEXT_FIELD_BYTES = 64 << 10  # a calib file is ~1 KiB
FOCAL_RANGE_PX = (1.0, 1e5)
MAX_TRANSLATION_M = 10.0  # |P[:, 3]| as metres (t = K^-1 P[:, 3]): KITTI's P2 has ~0.06 m

Fields = TypeVar("Fields", bound=BaseModel)


@dataclass(frozen=True)
class Upload:
    """One uploaded image: its bytes and the client's file name."""

    data: bytes
    filename: str


@dataclass(frozen=True)
class MultipartForm:
    files: dict[str, list[Upload]]
    fields: dict[str, str]


def check_declared_length(request: Request, limit: int) -> None:
    """413 before reading a byte when Content-Length already says the body is too large."""
    declared = request.headers.get("content-length")
    if declared is None:
        return
    try:
        length = int(declared)
    except ValueError:
        raise bad_request(f"Content-Length is not a number: {declared[:32]!r}") from None
    if length > limit:
        raise too_large(f"request body of {length} bytes exceeds the limit of {limit} bytes")


async def limited_stream(request: Request, limit: int) -> AsyncGenerator[bytes, None]:
    """The body in chunks, failing with 413 as soon as more than ``limit`` bytes arrived."""
    received = 0
    async for chunk in request.stream():
        received += len(chunk)
        if received > limit:
            raise too_large(f"request body exceeds the limit of {limit} bytes")
        yield chunk


async def read_body(request: Request, limit: int) -> bytes:
    check_declared_length(request, limit)
    return b"".join([chunk async for chunk in limited_stream(request, limit)])


async def read_multipart(
    request: Request,
    limit: int,
    file_fields: frozenset[str],
    text_fields: frozenset[str],
    max_files: int,
) -> MultipartForm:
    """Parse multipart/form-data under ``limit`` bytes; unknown field names are a 422."""
    check_declared_length(request, limit)
    tail = bytearray()
    parser = MultiPartParser(
        request.headers,
        _keep_tail(limited_stream(request, limit), tail),
        max_files=max_files,
        max_fields=len(text_fields) + 8,
        max_part_size=MAX_TEXT_FIELD_BYTES,
    )
    try:
        form = await parser.parse()
    except MultiPartException as exc:
        raise bad_request(f"malformed multipart body: {exc.message}") from None
    boundary = _boundary(request.headers.get("content-type", ""))
    if boundary and b"--" + boundary + b"--" not in bytes(tail):
        await form.close()
        raise bad_request("malformed multipart body: it ends without the closing boundary")
    files: dict[str, list[Upload]] = {}
    fields: dict[str, str] = {}
    try:
        for name, value in form.multi_items():
            if name not in file_fields and name not in text_fields:
                allowed = ", ".join(sorted(file_fields | text_fields))
                raise invalid("unknown_field", f"unknown field {name!r} (allowed: {allowed})", name)
            if name in fields:
                raise invalid("duplicate_field", f"field {name!r} given more than once", name)
            if isinstance(value, UploadFile):
                data = await value.read()
                if name in file_fields:
                    files.setdefault(name, []).append(Upload(data, value.filename or ""))
                else:  # a text field sent as a file (curl -F calib=@calib.txt)
                    fields[name] = _text(data, name)
            elif name in file_fields:
                raise invalid("not_a_file", f"field {name!r} must be a file upload", name)
            else:
                fields[name] = value
    finally:
        await form.close()
    return MultipartForm(files, fields)


TAIL_BYTES = 1024  # the closing boundary (and a short epilogue) must lie in the last bytes


async def _keep_tail(
    stream: AsyncGenerator[bytes, None], tail: bytearray
) -> AsyncGenerator[bytes, None]:
    async for chunk in stream:
        tail.extend(chunk)
        del tail[:-TAIL_BYTES]
        yield chunk


def _boundary(content_type: str) -> bytes | None:
    for part in content_type.split(";")[1:]:
        key, _, value = part.strip().partition("=")
        if key.lower() == "boundary" and value:
            return value.strip('"').encode("latin-1")
    return None


def _text(data: bytes, name: str) -> str:
    if len(data) > MAX_TEXT_FIELD_BYTES:
        raise too_large(f"field {name!r} exceeds {MAX_TEXT_FIELD_BYTES} bytes", name)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        raise invalid("invalid_field", f"field {name!r} is not UTF-8 text", name) from None


def validate_fields(model: type[Fields], data: Mapping[str, Any]) -> Fields:
    """Validate form / JSON / stream fields; the 422 names the first bad field."""
    try:
        return model.model_validate(dict(data))
    except ValidationError as exc:
        raise validation_error(exc) from None


def validate_json(model: type[Fields], body: bytes) -> Fields:
    if not body.strip():
        raise bad_request("empty body")
    try:
        return model.model_validate_json(body)
    except ValidationError as exc:
        raise validation_error(exc) from None


def validation_error(exc: ValidationError) -> ServiceError:
    first = exc.errors()[0]
    # pydantic names union members in the location ("K.list[float]"): keep the field names
    field = ".".join(str(p) for p in first["loc"] if "[" not in str(p)) or None
    kind = first["type"]
    if kind == "extra_forbidden":
        return invalid("unknown_field", f"unknown field {field!r}", field)
    if kind == "missing":
        return invalid("missing_field", f"field {field!r} is required", field)
    if kind in ("json_invalid", "model_type", "model_attributes_type"):
        return bad_request(f"body is not a JSON object: {first['msg']}")
    message = str(first["msg"]).removeprefix("Value error, ")
    return invalid("invalid_field", f"{field}: {message}" if field else message, field)


def decode_base64_image(text: str) -> bytes:
    """The JSON variant's image: base64, optionally a ``data:image/...;base64,`` URL."""
    if text.startswith("data:"):
        _, sep, text = text.partition(",")
        if not sep:
            raise invalid("invalid_image", "image data URL has no ',' before the data", "image")
    try:
        return base64.b64decode("".join(text.split()), validate=True)
    except (binascii.Error, ValueError):
        raise invalid("invalid_image", "image is not valid base64", "image") from None


def sniff_image(data: bytes, field: str = "image") -> None:
    """Cheap checks before queueing: empty (400), not JPEG/PNG (415)."""
    if not data:
        raise bad_request(f"{field} is empty", field)
    if image_format(data) == "unknown":
        raise unsupported(f"{field} is not a JPEG or PNG image", field)


# ----------------------------------------------------------------------------- cameras


def _intrinsics_error(message: str, field: str | None) -> ServiceError:
    return invalid("invalid_intrinsics", message, field)


def resolve_camera(fields: IntrinsicsFields) -> Calibration:
    """The camera of exactly one intrinsics source (calib | K | fx fy cx cy), checked."""
    pinhole = {n: getattr(fields, n) for n in ("fx", "fy", "cx", "cy")}
    sources = [
        name
        for name, given in (
            ("calib", fields.calib is not None),
            ("K", fields.K is not None),
            ("fx/fy/cx/cy", any(v is not None for v in pinhole.values())),
        )
        if given
    ]
    if not sources:
        raise invalid(
            "missing_intrinsics",
            "intrinsics are required: calib (KITTI calib file or 'P2:' line), K (3x3 JSON) "
            "or all of fx, fy, cx, cy",
            "calib",
        )
    if len(sources) > 1:
        raise _intrinsics_error(
            f"give intrinsics one way only, got {' and '.join(sources)}", sources[1]
        )
    if fields.calib is not None:
        try:
            camera = parse_camera(fields.calib, "calib")
        except ValueError as exc:  # KittiFormatError is a ValueError
            raise _intrinsics_error(str(exc), "calib") from None
    elif fields.K is not None:
        camera = _camera_from_k(fields.K)
    else:
        missing = [n for n, v in pinhole.items() if v is None]
        if missing:
            raise _intrinsics_error(
                f"fx, fy, cx, cy go together: missing {', '.join(missing)}", missing[0]
            )
        for name, value in pinhole.items():
            if not math.isfinite(value):
                raise _intrinsics_error(f"{name} is not finite: {value}", name)
        fx, fy, cx, cy = (float(v) for v in pinhole.values())
        _check_focal(fx, fy)
        camera = Calibration.from_K([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    check_camera(camera, sources[0] if sources[0] != "fx/fy/cx/cy" else "fx")
    return camera


def _camera_from_k(raw: list[list[float]] | list[float]) -> Calibration:
    try:
        K = np.asarray(raw, dtype=np.float64)
    except ValueError:
        raise _intrinsics_error("K must be a 3x3 matrix (ragged rows)", "K") from None
    if K.size == 9:
        K = K.reshape(3, 3)
    if K.shape != (3, 3):
        raise _intrinsics_error(f"K must be 3x3 (or 9 numbers), got shape {K.shape}", "K")
    if not np.all(np.isfinite(K)):
        raise _intrinsics_error("K has non-finite entries", "K")
    _check_focal(float(K[0, 0]), float(K[1, 1]))
    return Calibration.from_K(K)


def _check_focal(fx: float, fy: float) -> None:
    lo, hi = FOCAL_RANGE_PX
    for name, value in (("fx", fx), ("fy", fy)):
        if not lo <= value <= hi:
            raise _intrinsics_error(
                f"{name} must be a positive focal length in pixels in [{lo:g}, {hi:g}], "
                f"got {value:g}",
                name,
            )


def check_camera(camera: Calibration, field: str = "calib") -> None:
    """The one check of every intrinsics source (calib P2, K, fx/fy/cx/cy): P = K [I | t]
    with K upper triangular, last row [0, 0, 1], focal lengths in range, |t| in metres
    plausible (a 9e6 translation would put objects millions of metres away)."""
    P = np.asarray(camera.P, dtype=np.float64)
    if P.shape != (3, 4) or not np.all(np.isfinite(P)):
        raise _intrinsics_error("the projection matrix must be 3x4 and finite", field)
    K = P[:, :3]
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise _intrinsics_error(
            "the camera matrix must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] (P2 rows: "
            f"fx s cx tx / 0 fy cy ty / 0 0 1 tz); got rows {K.round(3).tolist()}",
            field,
        )
    _check_focal(float(K[0, 0]), float(K[1, 1]))
    t = np.linalg.solve(K, P[:, 3])
    if float(np.max(np.abs(t))) > MAX_TRANSLATION_M:
        raise _intrinsics_error(
            f"the projection's translation {np.round(t, 3).tolist()} m is implausible "
            f"(limit {MAX_TRANSLATION_M:g} m per axis)",
            field,
        )


def check_principal_point(camera: Calibration, size: tuple[int, int], margin: float) -> None:
    """cx, cy within the image grown by ``margin`` x its size on every side."""
    width, height = size
    for name, value, extent in (("cx", camera.cx, width), ("cy", camera.cy, height)):
        lo, hi = -margin * extent, (1.0 + margin) * extent
        if not lo <= value <= hi:
            raise _intrinsics_error(
                f"principal point {name}={value:g} is far outside the {width}x{height} image "
                f"(allowed [{lo:g}, {hi:g}]): wrong intrinsics for this image?",
                name,
            )
