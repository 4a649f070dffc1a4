"""Handlers of the torch-free subcommands (the torch ones live in models.train/export)."""

from __future__ import annotations

import argparse
from typing import Any


def stats(args: argparse.Namespace) -> int:
    from kitti.stats import dataset_stats

    print(dataset_stats(args.data, args.split).table())
    return 0


def shard(items: list[str], index: int, count: int) -> list[str]:
    """Shard ``index`` of ``count``: every count-th item from ``index`` (each item lands in
    exactly one shard; shard sizes differ by at most one)."""
    if not 0 <= index < count:
        raise ValueError(f"shard {index}/{count}: need 0 <= I < N")
    return items[index::count]


def _detect_video(args: argparse.Namespace, detector: Any, options: Any) -> int:
    import sys
    from pathlib import Path

    from kitti.io import parse_camera, read_calib

    from .video import annotate_video

    if not args.out:
        raise ValueError("--video needs --out OUT.mp4")
    camera = None
    if args.calib:
        camera = read_calib(args.calib).camera
    elif args.P2:
        camera = parse_camera(args.P2, "--P2")
    elif args.fov is None:
        raise ValueError("--video needs intrinsics: --calib FILE, --P2 '...' or --fov DEGREES")
    else:
        print(
            f"warning: intrinsics guessed from --fov {args.fov:g} (principal point at the "
            "centre): depths are only as right as that guess",
            file=sys.stderr,
        )
    n = annotate_video(detector, Path(args.video), Path(args.out), camera, options, args.fov)
    print(f"wrote {n} frames to {args.out}")
    return 0


def detect(args: argparse.Namespace) -> int:
    """``monopair detect``: images (or a KITTI-layout directory) -> label files or JSON."""
    import json
    from pathlib import Path

    from tqdm import tqdm

    from kitti.dataset import KittiDataset
    from kitti.io import parse_camera, read_calib

    from .images import decode_image
    from .pipeline import Detector, PipelineOptions
    from .serialize import result_to_dict, result_to_kitti

    detector = Detector(args.model) if args.model else Detector()
    options = PipelineOptions(
        score_threshold=args.score_threshold,
        refine=False if args.no_refine else (True if args.refine else None),
        focal_correction=args.focal_correction,
        depth_scale=args.depth_scale,
    )
    if getattr(args, "video", None):
        return _detect_video(args, detector, options)
    jobs: list[tuple[str, Path, object]] = []
    if args.data:
        ds = KittiDataset(Path(args.data))
        frames = ds.frames(args.split)
        if args.shard is not None:
            frames = shard(frames, *args.shard)
        for frame in frames:
            jobs.append((frame, ds.image_path(frame), ds.calib_path(frame)))
    else:
        if not args.images:
            raise ValueError("give IMAGES (with --calib or --P2) or --data ROOT")
        if args.calib:
            camera = read_calib(args.calib).camera
        elif args.P2:
            camera = parse_camera(args.P2, "--P2")
        else:
            raise ValueError("images need intrinsics: --calib FILE or --P2 '...'")
        jobs = [(Path(p).stem, Path(p), camera) for p in args.images]
    out = Path(args.out) if args.out else None
    if out:
        out.mkdir(parents=True, exist_ok=True)
    render_dir = Path(args.render) if getattr(args, "render", None) else None
    for name, image_path, cam in tqdm(jobs, desc="detect", unit="image", disable=out is None):
        camera = read_calib(cam).camera if isinstance(cam, Path) else cam
        image = decode_image(Path(image_path).read_bytes())
        result = detector.detect(image, camera, options)
        if args.format == "kitti":
            text = result_to_kitti(result, detector.classes)
            suffix = ".txt"
        else:
            text = (
                json.dumps(
                    result_to_dict(result, detector.classes) | {"timings_ms": result.timings_ms}
                )
                + "\n"
            )
            suffix = ".json"
        if out:
            (out / f"{name}{suffix}").write_text(text)
        else:
            print(f"# {name}\n{text}", end="")
        if render_dir is not None:
            from viz.draw import save_rendering

            save_rendering(render_dir / f"{name}.png", image, result, camera, detector.classes)
    return 0
