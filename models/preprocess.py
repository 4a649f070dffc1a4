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


def to_network_input(image_rgb: NDArray[np.uint8], affine, dst_size) -> NDArray[np.uint8]:
    """(1, 3, H, W) uint8 RGB batch for the exported model (which normalises in-graph)."""
    canvas = warp_image(image_rgb, affine, dst_size)
    return np.ascontiguousarray(canvas.transpose(2, 0, 1)[None])
