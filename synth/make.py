"""``monopair synth``: write a KITTI-layout data set of rendered frames.

``--layouts ROOT`` renders the scenes of an existing label + calib set (labels, calibs and
ImageSets are copied byte for byte); otherwise ``--frames N`` procedural scenes are sampled
and labelled exactly (see ``synth.scene``). Frames are rendered by a process pool; each
frame's randomness is seeded by (seed, frame number), so output does not depend on the
number of workers or their order.
"""

from __future__ import annotations

import argparse
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from multiprocessing import Pool
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from kitti.io import read_calib, read_label

from .render import SceneObject, render_frame
from .style import STYLE_VERSION

KITTI_SIZE = (1242, 375)  # width, height used for every real layout
PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1]


def frame_rng(seed: int, frame: str, stream: int = 0) -> np.random.Generator:
    """The generator of one frame: a function of (seed, frame number, stream) only."""
    return np.random.default_rng(np.random.SeedSequence([seed, int(frame), stream]))


def render_layout(label_path: Path, calib_path: Path, frame: str, seed: int,
                  size: tuple[int, int] = KITTI_SIZE, style: str = "flat") -> np.ndarray:  # fmt: skip
    """The rendered BGR image of a real layout (its label rows drawn through its P2)."""
    rows = read_label(label_path)
    P = read_calib(calib_path).camera.P
    objects = [
        SceneObject(o.type, o.dims, o.location, o.rotation_y, k + 1)
        for k, o in enumerate(rows)
        if not o.is_dontcare
    ]
    dontcare = [o.bbox for o in rows if o.is_dontcare]
    image, _, _ = render_frame(P, size, objects, dontcare, frame_rng(seed, frame), style=style)
    return image


@dataclass(frozen=True)
class LayoutJob:
    root: Path
    out: Path
    seed: int
    style: str = "flat"

    def __call__(self, frame: str) -> str:
        src = self.root / "training"
        dst = self.out / "training"
        label, calib = src / "label_2" / f"{frame}.txt", src / "calib" / f"{frame}.txt"
        shutil.copyfile(label, dst / "label_2" / f"{frame}.txt")
        shutil.copyfile(calib, dst / "calib" / f"{frame}.txt")
        image = render_layout(label, calib, frame, self.seed, style=self.style)
        cv2.imwrite(str(dst / "image_2" / f"{frame}.png"), image, PNG_PARAMS)
        return frame


def prepare_output(out: Path) -> None:
    for sub in ("image_2", "label_2", "calib"):
        (out / "training" / sub).mkdir(parents=True, exist_ok=True)
    (out / "ImageSets").mkdir(parents=True, exist_ok=True)


def run_pool(job: Callable[[Any], str], frames: Sequence[Any], workers: int, desc: str) -> None:
    """Run ``job`` on every frame, in a pool of ``workers`` processes, with a progress bar."""
    if workers <= 1:
        for frame in tqdm(frames, desc=desc, unit="frame"):
            job(frame)
        return
    with Pool(workers) as pool:
        for _ in tqdm(pool.imap_unordered(job, frames, chunksize=8), total=len(frames),
                      desc=desc, unit="frame"):  # fmt: skip
            pass


def synth_layouts(root: Path, out: Path, seed: int = 0, workers: int = 2,
                  limit: int | None = None, style: str = "flat",
                  frames: Sequence[str] | None = None) -> list[str]:  # fmt: skip
    """Render the labelled frames of ``root`` (all, or ``frames``) into ``out`` in a render
    style; copy labels, calibs, ImageSets; record the style in ``out/STYLE``."""
    label_dir = root / "training" / "label_2"
    if not label_dir.is_dir():
        raise FileNotFoundError(f"{label_dir}: no KITTI label directory")
    if frames is None:
        frames = sorted(p.stem for p in label_dir.glob("*.txt"))
    frames = list(frames)
    if limit is not None:
        frames = frames[:limit]
    prepare_output(out)
    image_sets = root / "ImageSets"
    if image_sets.is_dir():
        for split in sorted(image_sets.glob("*.txt")):
            shutil.copyfile(split, out / "ImageSets" / split.name)
    (out / "STYLE").write_text(f"{style} {STYLE_VERSION[style]} seed {seed}\n")
    run_pool(LayoutJob(root, out, seed, style), frames, workers, f"synth layouts ({style})")
    return frames


def main(args: argparse.Namespace) -> int:
    """Handler of ``monopair synth``."""
    out = Path(args.out)
    if args.layouts:
        split = None
        if args.split:
            split = (Path(args.layouts) / "ImageSets" / f"{args.split}.txt").read_text().split()
        frames = synth_layouts(
            Path(args.layouts), out, args.seed, args.workers, args.limit, args.style, split
        )
        print(f"rendered {len(frames)} real layouts into {out}")
        return 0
    from .scene import ProceduralConfig, synth_procedural

    config = ProceduralConfig(
        image_size=args.image_size,
        focal=args.focal,
        camera_height=args.camera_height,
        val_fraction=args.val_fraction,
    )
    frames = synth_procedural(out, args.frames, args.seed, config, args.workers)
    print(f"rendered {len(frames)} procedural frames into {out}")
    return 0
