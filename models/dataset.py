"""Training samples from any KITTI-layout directory (real images or rendered ones), numpy only.

Frames are letterboxed once to the network input and kept in memory as uint8; each sample
then gets the paper's augmentation (section 4.1): random horizontal flip for everything, and
random scale/shift for the 2D branches only (3D and pair targets masked on those samples).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from kitti.dataset import KittiDataset
from kitti.io import KittiObject

from . import geometry
from .layout import Layout
from .preprocess import letterbox_affine, warp_image
from .targets import encode, flip_horizontal
from .tone import ToneMatch, channel_cdfs, match_tone
from .types import Objects3D


def objects_from_labels(
    rows: Sequence[KittiObject], classes: Sequence[str]
) -> tuple[Objects3D, NDArray]:
    """The rows of the layout's classes as Objects3D, plus DontCare boxes (K, 4)."""
    kept = [r for r in rows if r.type in classes]
    dontcare = np.array([r.bbox for r in rows if r.is_dontcare], dtype=np.float64).reshape(-1, 4)
    n = len(kept)
    objects = Objects3D(
        cls=np.array([classes.index(r.type) for r in kept], dtype=np.int64),
        score=np.ones(n),
        bbox=np.array([r.bbox for r in kept], dtype=np.float64).reshape(n, 4),
        dims=np.array([r.dims for r in kept], dtype=np.float64).reshape(n, 3),
        location=np.array([r.location for r in kept], dtype=np.float64).reshape(n, 3),
        rotation_y=np.array([r.rotation_y for r in kept], dtype=np.float64),
        alpha=np.array([r.alpha for r in kept], dtype=np.float64),
    )
    return objects, dontcare


@dataclass
class Frame:
    image: NDArray[np.uint8]  # (H, W, 3) RGB, letterboxed to the input size
    objects: Objects3D  # bboxes in input pixels
    dontcare: NDArray  # (K, 4) input pixels
    P: NDArray  # input image's projection matrix
    with_3d: bool = True  # False: 2D labels only (pseudo labels), 3D and pair targets masked


@dataclass(frozen=True)
class Augment:
    flip: float = 0.5  # probability of a horizontal flip
    scale_shift: float = 0.3  # probability of a 2D-only random scale/shift
    scale_range: tuple[float, float] = (0.75, 1.25)
    shift_range: float = 0.1  # fraction of the input size
    photometric: float = 0.0  # probability of brightness/contrast/saturation/blur/noise jitter
    # probability of blending a crop of an unlabelled real frame over the image, and real
    # detail into the labelled boxes (needs TrainConfig.real_frames); a style adaptation
    real_blend: float = 0.0
    # probability of giving the image a real frame's low-frequency amplitude spectrum
    # (``fourier_style``; needs TrainConfig.real_frames), and the window's half-size as a
    # fraction of the shorter side, drawn uniformly from this range
    fourier_style: float = 0.0
    fourier_band: tuple[float, float] = (0.005, 0.02)  # b = 1-3 at 192 rows (docs/data.md)
    # probability of giving the image a random real frame's colour histogram (``real_tone``;
    # needs TrainConfig.real_frames): real photographs' grey-level spread, 2.5x the renders'
    real_tone: float = 0.0

    def __post_init__(self) -> None:
        for name in ("scale_range", "fourier_band"):  # JSON configs give lists
            object.__setattr__(self, name, tuple(getattr(self, name)))


def read_letterboxed(path: Path, size: tuple[int, int]) -> tuple[NDArray[np.uint8], NDArray]:
    """An image file as RGB letterboxed to ``size`` (w, h), and the original -> input affine."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise FileNotFoundError(f"cannot read image {path}")
    A = letterbox_affine((bgr.shape[1], bgr.shape[0]), size)
    rgb = np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), np.uint8)
    return warp_image(rgb, A, size), A


# threads that decode frames, one per CPU this process may use (affinity), at most 16: a lent
# GPU's 16 cores load 7,424 frames in seconds, not minutes
LOAD_THREADS = min(
    16, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
)


def load_frames(
    root: str | Path,
    split: str | None,
    layout: Layout,
    limit: int | None = None,
    progress: bool = True,
    with_3d: bool = True,
) -> list[Frame]:
    """Read, letterbox and cache a split's frames (images must exist under image_2);
    ``with_3d=False`` trains only the 2D branches on them."""
    ds = KittiDataset(Path(root))
    frames = ds.frames(split, limit)
    size = (layout.input_width, layout.input_height)

    def load(frame: str) -> Frame:
        image, A = read_letterboxed(ds.image_path(frame), size)
        objects, dontcare = objects_from_labels(ds.label(frame), layout.classes)
        return Frame(
            image=image,
            objects=replace(objects, bbox=geometry.apply_affine_boxes(A, objects.bbox)),
            dontcare=geometry.apply_affine_boxes(A, dontcare),
            P=geometry.transform_projection(A, ds.calib(frame).camera.P),
            with_3d=with_3d,
        )

    bar = tqdm(total=len(frames), desc=f"load {split or 'all'}", unit="frame", disable=not progress)
    with bar, ThreadPoolExecutor(LOAD_THREADS) as pool:  # decoding releases the GIL
        out = []
        for frame in pool.map(load, frames):  # in split order
            out.append(frame)
            bar.update()
    return out


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")  # image files of a folder (any case)


def image_files(folder: str | Path) -> list[Path]:
    """The .png/.jpg/.jpeg files under ``folder`` (recursively), sorted; none is an error."""
    paths = sorted(p for p in Path(folder).rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES)
    if not paths:
        raise FileNotFoundError(f"{folder}: no .png/.jpg/.jpeg images")
    return paths


def load_real_frames(
    folder: str | Path,
    layout: Layout,
    progress: bool = True,
    limit: int | None = None,
    desc: str = "load real frames",
) -> NDArray[np.uint8]:
    """Every image under ``folder`` (recursively; the first ``limit`` in name order),
    letterboxed to the input size: (N, H, W, 3) RGB."""
    paths = image_files(folder)[:limit]
    size = (layout.input_width, layout.input_height)
    bar = tqdm(paths, desc=desc, unit="frame", disable=not progress)
    return np.stack([read_letterboxed(path, size)[0] for path in bar])


def photometric_jitter(image: NDArray[np.uint8], rng: np.random.Generator) -> NDArray[np.uint8]:
    """Brightness, contrast, saturation, blur and sensor noise, each at random strength."""
    x: NDArray = image.astype(np.float32)
    grey = x.mean(axis=2, keepdims=True)
    x = grey + (x - grey) * rng.uniform(0.6, 1.4)  # saturation
    mean = x.mean()
    x = (x - mean) * rng.uniform(0.7, 1.3) + mean * rng.uniform(0.7, 1.3)
    sigma = rng.uniform(0.0, 1.2)
    if sigma > 0.3:
        x = cv2.GaussianBlur(x, (0, 0), sigma)
    noise = rng.uniform(0.0, 6.0)
    x += noise * rng.standard_normal(x.shape, dtype=np.float32)
    return np.clip(x, 0, 255, out=x).astype(np.uint8)


def real_blend(
    image: NDArray[np.uint8], boxes: NDArray, real: NDArray[np.uint8], rng: np.random.Generator
) -> NDArray[np.uint8]:
    """Blend a random real frame over the image (alpha 0.05-0.3) and add the zero-mean detail
    of another real crop inside most labelled boxes (alpha 0.2-0.8): real surface statistics
    the renderer lacks (``../shared/notes/sim2real-probe.md``)."""
    x = image.astype(np.float32)
    other = real[int(rng.integers(len(real)))].astype(np.float32)
    if rng.random() < 0.5:
        other = other[:, ::-1]
    alpha = rng.uniform(0.05, 0.3)
    x = (1 - alpha) * x + alpha * other
    source = real[int(rng.integers(len(real)))].astype(np.float32)
    detail = source - cv2.GaussianBlur(source, (0, 0), 4.0)
    H, W = image.shape[:2]
    for x0, y0, x1, y1 in np.round(boxes).astype(int):
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1 + 1, W), min(y1 + 1, H)
        if x1 - x0 < 2 or y1 - y0 < 2 or rng.random() > 0.7:
            continue
        sy, sx = int(rng.integers(0, H - (y1 - y0) + 1)), int(rng.integers(0, W - (x1 - x0) + 1))
        patch = detail[sy : sy + y1 - y0, sx : sx + x1 - x0]
        x[y0:y1, x0:x1] += rng.uniform(0.2, 0.8) * patch
    return np.clip(x, 0, 255).astype(np.uint8)


def fourier_style(
    image: NDArray[np.uint8],
    real: NDArray[np.uint8],
    rng: np.random.Generator,
    band: tuple[float, float],
) -> NDArray[np.uint8]:
    """Fourier domain adaptation (Yang and Soatto, CVPR 2020): the image's amplitude spectrum
    within b frequencies of DC (b = ``band`` x the shorter side, per channel, below half of
    either side) replaced by a random real frame's, its phase kept. Global colour, light and
    haze become a real frame's; edges and geometry stay the rendering's.

    Only that window of ``rfft2`` changes, so only it is computed (products with the DFT's
    rows and columns there) and the inverse transform of the change is added to the image:
    the full FFTs' result to float rounding, ~4x faster (it was most of a sample's cost)."""
    H, W = image.shape[:2]
    b = min(max(1, int(rng.uniform(*band) * min(H, W))), H // 2 - 1, W // 2 - 1)
    target = real[int(rng.integers(len(real)))]
    # low frequencies: rows 0..b and H-b..H-1 (negative ones), columns 0..b of the half spectrum
    rows, cols = np.r_[0 : b + 1, H - b : H], np.arange(b + 1)
    down = np.exp(-2j * np.pi * np.outer(rows, np.arange(H)) / H)  # (K, H)
    across = np.exp(-2j * np.pi * np.outer(np.arange(W), cols) / W)  # (W, L)

    def window(x: NDArray[np.uint8]) -> NDArray[np.complex128]:
        """rfft2(x, axes=(0, 1)) at (rows, cols): (K, C, L)."""
        return np.tensordot(down, x.astype(np.float64).transpose(0, 2, 1) @ across, axes=(1, 0))

    spectrum = window(image)
    amplitude = np.abs(spectrum)
    unit = np.divide(spectrum, amplitude, out=np.ones_like(spectrum), where=amplitude > 0)
    # the change, weighted as irfft2 weighs a half spectrum (columns 1..b stand for two)
    change = (np.abs(window(target)) * unit - spectrum) * (np.where(cols == 0, 1, 2) / (H * W))
    styled = (np.tensordot(down.conj().T, change, axes=(1, 0)) @ across.conj().T).real
    return np.clip(np.rint(image + styled.transpose(0, 2, 1)), 0, 255).astype(np.uint8)


def real_tone(
    image: NDArray[np.uint8], real: NDArray[np.uint8], rng: np.random.Generator
) -> NDArray[np.uint8]:
    """The image's per-channel histogram matched to a random real frame's, blended with the
    image at a strength drawn from 0.5-1 (``models.tone``): a clipped sky's and deep shadows'
    tones on the rendering's geometry."""
    target = channel_cdfs(real[int(rng.integers(len(real)))])
    H, W = image.shape[:2]
    return match_tone(image, (0, 0, W, H), ToneMatch(target, rng.uniform(0.5, 1.0)))


def make_sample(
    frame: Frame,
    layout: Layout,
    rng: np.random.Generator,
    augment: Augment | None,
    real: NDArray[np.uint8] | None = None,
) -> dict[str, NDArray]:
    """One training sample: CHW uint8 image plus all targets (``real``: unlabelled real
    frames from ``load_real_frames`` for ``Augment.real_blend``)."""
    image, objects, dontcare, P = frame.image, frame.objects, frame.dontcare, frame.P
    W, H = layout.input_width, layout.input_height
    with_3d = frame.with_3d
    if augment is not None:
        if real is not None and len(real):
            if rng.random() < augment.real_blend:
                image = real_blend(image, objects.bbox, real, rng)
            if rng.random() < augment.fourier_style:
                image = fourier_style(image, real, rng, augment.fourier_band)
            if rng.random() < augment.real_tone:
                image = real_tone(image, real, rng)
        if rng.random() < augment.photometric:
            image = photometric_jitter(image, rng)
        if rng.random() < augment.flip:
            image = np.ascontiguousarray(image[:, ::-1])
            objects, P = flip_horizontal(objects, P, W)
            dontcare = dontcare.copy()
            dontcare[:, [0, 2]] = W - 1.0 - dontcare[:, [2, 0]]
        if rng.random() < augment.scale_shift:
            s = rng.uniform(*augment.scale_range)
            tx, ty = rng.uniform(-augment.shift_range, augment.shift_range, 2)
            A = geometry.affine_matrix(s, s, 0.5 * W * (1 - s) + tx * W, 0.5 * H * (1 - s) + ty * H)
            image = warp_image(image, A, (W, H))
            boxes = geometry.clip_boxes(geometry.apply_affine_boxes(A, objects.bbox), (W, H))
            objects = replace(objects, bbox=boxes)
            dontcare, P, with_3d = geometry.apply_affine_boxes(A, dontcare), A @ P, False
    targets = encode(objects, P, layout, with_3d=with_3d, ignore_boxes=dontcare)
    targets["image"] = np.ascontiguousarray(image.transpose(2, 0, 1))
    return targets
