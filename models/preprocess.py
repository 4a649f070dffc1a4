"""Image -> network input: letterbox (uniform scale + centred padding) and normalisation.

The same affine is used by training and serving, so intrinsics always follow the image
(``Calibration.transformed``). Normalisation happens inside the exported graph; the
runtime feeds uint8 RGB.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from . import geometry
from .tone import ToneMatch, match_tone


def letterbox_affine(
    src_size: tuple[int, int], dst_size: tuple[int, int], scale: float = 1.0, shift=(0.0, 0.0)
) -> NDArray[np.float64]:
    """Affine mapping source pixels (w, h) into a dst (w, h) canvas: fit, centre, then zoom.

    ``scale`` > 1 zooms in about the canvas centre and ``shift`` moves the image by a
    fraction of the canvas (training augmentation); the defaults give the plain letterbox.
    """
    sw, sh = src_size
    dw, dh = dst_size
    s = min(dw / sw, dh / sh) * scale
    tx = 0.5 * (dw - s * sw) + shift[0] * dw
    ty = 0.5 * (dh - s * sh) + shift[1] * dh
    return geometry.affine_matrix(s, s, tx, ty)


def warp_image(
    image: NDArray[np.uint8], affine: NDArray[np.float64], dst_size: tuple[int, int]
) -> NDArray[np.uint8]:
    """Apply a 2x3 affine with bilinear filtering; the border is mid-grey (the mean image)."""
    warped = cv2.warpAffine(
        image,
        affine[:2],
        dst_size,
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=(114, 114, 114),
    )
    return np.asarray(warped, dtype=np.uint8)


def image_region(
    affine: NDArray[np.float64], src_size: tuple[int, int], dst_size: tuple[int, int]
) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1): the canvas pixels a letterbox ``affine`` fills from a ``src_size``
    (w, h) image, its padding left out."""
    (x0, x1), (y0, y1) = affine[:2] @ np.array([[0.0, src_size[0]], [0.0, src_size[1]], [1.0, 1.0]])
    inside = lambda low, high, n: (  # noqa: E731
        int(np.clip(np.ceil(low - 1e-6), 0, n)),
        int(np.clip(np.floor(high + 1e-6), 0, n)),
    )
    (x0, x1), (y0, y1) = inside(x0, x1, dst_size[0]), inside(y0, y1, dst_size[1])
    return x0, y0, x1, y1


def to_network_input(
    image_rgb: NDArray[np.uint8], affine, dst_size, tone: ToneMatch | None = None
) -> NDArray[np.uint8]:
    """(1, 3, H, W) uint8 RGB batch for the exported model (which normalises in-graph); with
    ``tone``, the letterboxed image tone-matched first (``models.tone``)."""
    canvas = warp_image(image_rgb, affine, dst_size)
    if tone is not None:
        src_size = (image_rgb.shape[1], image_rgb.shape[0])
        canvas = match_tone(canvas, image_region(affine, src_size, dst_size), tone)
    return np.ascontiguousarray(canvas.transpose(2, 0, 1)[None])
