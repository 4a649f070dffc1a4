"""Image bytes -> RGB arrays, with clear errors and a decompression-bomb guard.

EXIF orientation is never applied, on any decode path: the intrinsics describe the sensor's
pixel grid, and a rotated image would no longer match them (docs/api.md).
"""

from __future__ import annotations

import zlib

import cv2
import numpy as np
from numpy.typing import NDArray

try:  # libjpeg-turbo via simplejpeg: the fastest JPEG decode available here
    import simplejpeg
except ImportError:  # pragma: no cover - optional speed-up
    simplejpeg = None

JPEG_MAGIC = b"\xff\xd8\xff"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
DECODER_MAX_SIDE = 1 << 20  # OpenCV's CV_IO_MAX_IMAGE_WIDTH / HEIGHT defaults


class ImageError(ValueError):
    """Bytes that are not a usable image; ``unsupported`` marks a format we do not take."""

    def __init__(self, message: str, unsupported: bool = False, too_large: bool = False) -> None:
        super().__init__(message)
        self.unsupported, self.too_large = unsupported, too_large


def image_format(data: bytes) -> str:
    if data.startswith(JPEG_MAGIC):
        return "jpeg"
    if data.startswith(PNG_MAGIC):
        return "png"
    return "unknown"


def _declared_size(data: bytes, fmt: str) -> tuple[int, int] | None:
    """(width, height) from the header, before decoding (to refuse decompression bombs)."""
    if fmt == "png":
        # 8-byte signature, then the IHDR chunk: length 13, type, 13 bytes of data, CRC
        if len(data) < 33 or data[8:16] != b"\x00\x00\x00\x0dIHDR":
            raise ImageError("corrupt PNG: no IHDR header chunk after the signature")
        if zlib.crc32(data[12:29]) != int.from_bytes(data[29:33], "big"):
            raise ImageError("corrupt PNG: the IHDR header chunk fails its CRC check")
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    if fmt == "jpeg" and simplejpeg is not None:
        try:
            h, w, _, _ = simplejpeg.decode_jpeg_header(data)
            return int(w), int(h)
        except ValueError:
            return None
    return None


def _decode_jpeg_fast(data: bytes) -> NDArray[np.uint8] | None:
    """libjpeg-turbo decode; None when unavailable or when it refuses (OpenCV then tries)."""
    if simplejpeg is None:
        return None
    try:
        return np.asarray(simplejpeg.decode_jpeg(data, colorspace="RGB"), dtype=np.uint8)
    except ValueError:
        return None


def decode_image(data: bytes, max_pixels: int = 4096 * 4096) -> NDArray[np.uint8]:
    """Decode JPEG or PNG bytes to an (H, W, 3) uint8 RGB array."""
    if not data:
        raise ImageError("empty image")
    fmt = image_format(data)
    if fmt == "unknown":
        raise ImageError("not a JPEG or PNG image", unsupported=True)
    size = _declared_size(data, fmt)
    if size is not None and size[0] * size[1] > max_pixels:
        raise ImageError(
            f"image of {size[0]}x{size[1]} pixels exceeds the limit of {max_pixels}", too_large=True
        )
    if size is not None and max(size) > DECODER_MAX_SIDE:
        raise ImageError(
            f"image of {size[0]}x{size[1]} pixels: a side over {DECODER_MAX_SIDE} pixels is "
            "beyond the image decoder's limit"
        )
    image = _decode_jpeg_fast(data) if fmt == "jpeg" else None
    if image is None:
        flags = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION  # as simplejpeg: no EXIF
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
        if bgr is None:
            raise ImageError(f"corrupt or truncated {fmt.upper()} image")
        image = np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)
    if image.shape[0] * image.shape[1] > max_pixels:
        raise ImageError(
            f"image of {image.shape[1]}x{image.shape[0]} pixels exceeds the limit of {max_pixels}",
            too_large=True,
        )
    if image.shape[0] < 8 or image.shape[1] < 8:
        raise ImageError(f"image of {image.shape[1]}x{image.shape[0]} pixels is too small")
    return image
