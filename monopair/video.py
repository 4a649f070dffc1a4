"""Frames in, annotated frames out: ``monopair detect --video IN --out OUT.mp4``.

IN is a video file OpenCV can decode or a folder of JPEG/PNG frames (sorted by name); OUT is
an MP4 (``mp4v``) of the drawings (3D boxes beside the bird's-eye view strip, ``viz.draw``).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from models.dataset import IMAGE_SUFFIXES
from models.types import Calibration

from .images import decode_image
from .pipeline import Detector, PipelineOptions

FOLDER_FPS = 10.0  # frames of a folder play at this rate (KITTI's camera runs at 10 Hz)


def camera_from_fov(width: int, height: int, fov_deg: float) -> Calibration:
    """A pinhole camera with the given horizontal field of view, principal point centred."""
    if not 1.0 <= fov_deg <= 179.0:
        raise ValueError(
            f"--fov must be a horizontal field of view in (1, 179) degrees, got {fov_deg}"
        )
    fx = 0.5 * width / math.tan(math.radians(fov_deg) / 2)
    return Calibration.from_K([[fx, 0.0, width / 2], [0.0, fx, height / 2], [0.0, 0.0, 1.0]])


def read_frames(source: Path) -> tuple[Iterator[NDArray[np.uint8]], int, float]:
    """RGB frames of a video file or an image folder, their count (0 if unknown), and fps."""
    if source.is_dir():
        paths = sorted(p for p in source.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not paths:
            raise FileNotFoundError(f"{source}: no {'/'.join(IMAGE_SUFFIXES)} frames")
        return (decode_image(p.read_bytes()) for p in paths), len(paths), FOLDER_FPS
    capture = cv2.VideoCapture(str(source))
    if not capture.isOpened():
        raise FileNotFoundError(f"{source}: not a video OpenCV can open")
    count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    fps = float(capture.get(cv2.CAP_PROP_FPS) or 0) or FOLDER_FPS

    def frames() -> Iterator[NDArray[np.uint8]]:
        try:
            while True:
                ok, bgr = capture.read()
                if not ok:
                    return
                yield np.ascontiguousarray(bgr[:, :, ::-1])
        finally:
            capture.release()

    return frames(), max(count, 0), fps


def annotate_video(
    detector: Detector,
    source: Path,
    out: Path,
    camera: Calibration | None,
    options: PipelineOptions,
    fov_deg: float | None = None,
    progress: bool = True,
) -> int:
    """Detect on every frame of ``source`` and write the drawings to ``out``; returns the
    number of frames written. Without ``camera`` it comes from ``fov_deg`` and frame size."""
    from viz.draw import render_result

    frames, count, fps = read_frames(source)
    out.parent.mkdir(parents=True, exist_ok=True)
    writer: cv2.VideoWriter | None = None
    written = 0
    try:
        for rgb in tqdm(
            frames, total=count or None, desc="video", unit="frame", disable=not progress
        ):
            if camera is None:
                assert fov_deg is not None
                camera = camera_from_fov(rgb.shape[1], rgb.shape[0], fov_deg)
            result = detector.detect(rgb, camera, options)
            drawing = render_result(rgb, result, camera, detector.classes)
            if writer is None:
                size = (drawing.shape[1], drawing.shape[0])
                writer = cv2.VideoWriter(str(out), cv2.VideoWriter.fourcc(*"mp4v"), fps, size)
                if not writer.isOpened():
                    raise OSError(f"cannot write an MP4 video to {out}")
            writer.write(np.ascontiguousarray(drawing[:, :, ::-1]))
            written += 1
    finally:
        if writer is not None:
            writer.release()
    if written == 0:
        raise ValueError(f"{source}: no frames decoded")
    return written
