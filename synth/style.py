"""Render styles: what the flat-shaded renderer adds so that appearance varies the way real
photographs do, while geometry and labels stay exactly those of the layout.

- ``flat`` (style 1): the original renderer, pixel-hashed in the tests.
- ``textured`` (style 2): real photo texture detail on object surfaces, ground and buildings
  (the photographs scikit-image ships), sky reflections and specular highlights on bodies,
  soft cast shadows under objects, dappled shadows over the street, a per-frame light colour
  and intensity, vignetting, and stronger sensor effects (noise, blur, JPEG).
- ``detailed`` (style 3): style 2 with cars shaped like real ones (``synth.shapes.sedan``:
  tucked bumpers and sills, sloping bonnet and boot, wide slanted glass, wheels under the body
  with arches, a dark underbody, the paint colours of real traffic) and a dark contact shadow
  under every object; paint and glass nearly smooth (photo texture at a third of
  style 2's strength). The style-2 model saw real cars 12% short and 8% too far
  (``bench.accuracy --real``), and style 2's cars are boxes on big wheels at the corners.

Every random choice comes from the frame's ``rng``, so a frame is a function of (seed, frame).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

STYLES = ("flat", "textured", "detailed")
STYLE_VERSION = {"flat": 1, "textured": 2, "detailed": 3}
# Strength range of the photo texture on labelled objects, by style (flat draws none).
# Style 3's cars carry their own parts and paint, so texture only roughens them.
OBJECT_TEXTURE = {"textured": (0.04, 0.25), "detailed": (0.01, 0.08)}

# Photographs shipped inside the scikit-image wheel (no download): surface detail sources.
TEXTURE_FILES = (
    "brick.png",
    "grass.png",
    "gravel.png",
    "camera.png",
    "coffee.png",
    "chelsea.png",
    "astronaut.png",
    "rocket.jpg",
    "motorcycle_left.png",
)
TILE = 256

_BANK: list[NDArray[np.float32]] = []


def texture_bank() -> list[NDArray[np.float32]]:
    """Zero-mean, unit-std grey detail tiles (TILE x TILE) cut from the scikit-image photos."""
    if _BANK:
        return _BANK
    try:
        import skimage.data
    except ImportError as exc:
        raise RuntimeError(
            "the textured render style needs scikit-image (its bundled photos are the "
            "texture source): pip install scikit-image, or the project's train extra"
        ) from exc
    folder = Path(skimage.data.__file__).parent
    for name in TEXTURE_FILES:
        grey = cv2.imread(str(folder / name), cv2.IMREAD_GRAYSCALE)
        if grey is None:
            raise RuntimeError(f"scikit-image photo {name} missing from {folder}")
        grey = grey.astype(np.float32)
        h, w = grey.shape
        for y in range(0, h - TILE + 1, TILE):
            for x in range(0, w - TILE + 1, TILE):
                tile = grey[y : y + TILE, x : x + TILE]
                detail = tile - cv2.GaussianBlur(tile, (0, 0), 12.0)
                std = float(detail.std())
                if std > 2.0:
                    _BANK.append(detail / std)
    return _BANK


def _texture_patch(rng: np.random.Generator, width: int, height: int, scale: float) -> NDArray:
    """A random bank tile, randomly flipped, resized so one tile spans ``scale`` x the patch."""
    bank = texture_bank()
    tile = bank[int(rng.integers(len(bank)))]
    if rng.random() < 0.5:
        tile = tile[:, ::-1]
    if rng.random() < 0.5:
        tile = tile.T
    side = max(8, int(max(width, height) * scale))
    big = cv2.resize(np.ascontiguousarray(tile), (side, side), interpolation=cv2.INTER_LINEAR)
    reps = (int(np.ceil(height / side)), int(np.ceil(width / side)))
    return np.tile(big, reps)[:height, :width]


def _low_frequency(rng: np.random.Generator, width: int, height: int, cells: int) -> NDArray:
    """Smooth noise in [0, 1]: a coarse random grid upsampled bicubically."""
    grid = rng.random((max(2, cells * height // width), cells)).astype(np.float32)
    return np.clip(cv2.resize(grid, (width, height), interpolation=cv2.INTER_CUBIC), 0.0, 1.0)


def _footprint_mask(P: FloatArray, footprints: list[FloatArray], shape: tuple[int, int],
                    shift: FloatArray, grow: float) -> NDArray[np.float32]:  # fmt: skip
    """1 inside each footprint (grown about its centre by ``grow``, moved by ``shift``)."""
    mask = np.zeros(shape, dtype=np.float32)
    for corners in footprints:
        centre = corners.mean(axis=0)
        pts = (corners - centre) * grow + centre + shift
        if pts[:, 2].min() < 1.0:
            continue
        uvw = np.c_[pts, np.ones(len(pts))] @ P.T
        uv = uvw[:, :2] / uvw[:, 2:3]
        if not np.all(np.isfinite(uv)) or np.abs(uv).max() > 1e5:
            continue
        cv2.fillConvexPoly(mask, np.round(uv).astype(np.int32), 1.0, cv2.LINE_AA)
    return mask


def _darken(image: NDArray[np.uint8], mask: NDArray[np.float32], sigma: float, strength: float) -> None:  # fmt: skip
    soft = cv2.GaussianBlur(mask, (0, 0), sigma)
    factor = 1.0 - strength * np.clip(soft, 0.0, 1.0)
    image[:] = np.clip(image * factor[..., None], 0, 255).astype(np.uint8)


def cast_shadows(
    image: NDArray[np.uint8],
    P: FloatArray,
    footprints: list[FloatArray],
    rng: np.random.Generator,
) -> None:
    """Darken the ground under each object (its bottom rectangle, widened and shifted away
    from the light), with soft edges; drawn before the objects so they cover it."""
    if not footprints:
        return
    shift = np.array([rng.uniform(-0.6, 0.6), 0.0, rng.uniform(-0.4, 0.6)])
    grow = rng.uniform(1.05, 1.3)
    mask = _footprint_mask(P, footprints, image.shape[:2], shift, grow)
    _darken(image, mask, rng.uniform(1.5, 4.0), rng.uniform(0.35, 0.7))


def contact_shadows(
    image: NDArray[np.uint8],
    P: FloatArray,
    footprints: list[FloatArray],
    rng: np.random.Generator,
) -> None:
    """The dark ground right under each object, where no light reaches (ambient occlusion):
    its footprint, barely blurred, darkened strongly; drawn before the objects."""
    if not footprints:
        return
    mask = _footprint_mask(P, footprints, image.shape[:2], np.zeros(3), rng.uniform(0.9, 1.0))
    _darken(image, mask, rng.uniform(0.7, 1.5), rng.uniform(0.55, 0.85))


def surface_detail(image: NDArray[np.uint8], ids: NDArray[np.uint16], rng: np.random.Generator,
                   object_texture: tuple[float, float]) -> NDArray[np.uint8]:  # fmt: skip
    """Texture (strength drawn from ``object_texture``), reflections and highlights on each
    labelled object; texture on the background; dappled light over everything below the
    horizon; the frame's light colour."""
    height, width = image.shape[:2]
    out = image.astype(np.float32)
    background = ids == 0
    # Background: photo detail at a random scale and strength (buildings, trees, road wear).
    detail = _texture_patch(rng, width, height, rng.uniform(0.08, 0.3))
    amp = rng.uniform(0.03, 0.14)
    out[background] *= (1.0 + amp * detail[background])[:, None]
    # Objects: per-object texture, a sky reflection (brighter top, darker bottom), highlights.
    for object_id in np.unique(ids[~background]):
        ys, xs = np.nonzero(ids == object_id)
        y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
        h, w = int(y1 - y0), int(x1 - x0)
        region = ids[y0:y1, x0:x1] == object_id
        patch = _texture_patch(rng, w, h, rng.uniform(0.3, 1.5))
        gain = 1.0 + rng.uniform(*object_texture) * patch
        rows = np.linspace(-1.0, 1.0, h, dtype=np.float32)[:, None]
        gain = gain + rng.uniform(0.0, 0.35) * -rows * np.ones((1, w), np.float32)
        n_spots = int(rng.integers(0, 4))
        for _ in range(n_spots):
            cy, cx = rng.uniform(0, h), rng.uniform(0, w)
            r = max(1.0, rng.uniform(0.05, 0.25) * max(h, w))
            yy, xx = np.ogrid[:h, :w]
            gain = gain + rng.uniform(0.2, 0.9) * np.exp(
                -((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * r * r)
            ).astype(np.float32)
        block = out[y0:y1, x0:x1]
        block[region] *= gain[region][:, None]
    # Dappled light (tree shadows, clouds) over the lower part of the frame.
    if rng.random() < 0.6:
        light = _low_frequency(rng, width, height, int(rng.integers(8, 40)))
        threshold = rng.uniform(0.35, 0.65)
        shade = cv2.GaussianBlur((light > threshold).astype(np.float32), (0, 0), 2.0)
        horizon = rng.uniform(0.3, 0.5) * height
        ramp = np.clip((np.arange(height, dtype=np.float32) - horizon) / (0.1 * height), 0, 1)
        shade *= ramp[:, None]
        out *= (1.0 - rng.uniform(0.25, 0.55) * shade)[..., None]
    # Light colour and intensity of the frame (BGR gains).
    warm = rng.uniform(-0.12, 0.12)
    out *= np.array([1.0 - warm, 1.0, 1.0 + warm], np.float32) * rng.uniform(0.7, 1.3)
    return np.clip(out, 0, 255).astype(np.uint8)


def vignette(image: NDArray[np.uint8], rng: np.random.Generator) -> NDArray[np.uint8]:
    """Radial fall-off of brightness towards the corners (lens vignetting)."""
    height, width = image.shape[:2]
    yy, xx = np.ogrid[:height, :width]
    r2 = ((xx - width / 2) / (width / 2)) ** 2 + ((yy - height / 2) / (height / 2)) ** 2
    factor = 1.0 - rng.uniform(0.0, 0.35) * np.clip(r2 / 2.0, 0, 1)
    return np.clip(image * factor[..., None].astype(np.float32), 0, 255).astype(np.uint8)
