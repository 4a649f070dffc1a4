"""``monopair detect --video`` (MP4 out, decoded back) and ``--shard`` (an exact partition)."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from models.runtime import DEFAULT_MODEL
from monopair.cli import main
from monopair.commands import shard
from monopair.video import camera_from_fov, read_frames
from synth.scene import ProceduralConfig, render_procedural

MODEL = Path(os.environ.get("MONOPAIR_TEST_MODEL", DEFAULT_MODEL))
KITTI_P2 = "P2: 721.5377 0 609.5593 44.85728 0 721.5377 172.854 0.2163791 0 0 1 0.002745884"


@pytest.mark.parametrize("n", [1, 3, 7])
def test_shards_partition_the_frames_exactly(n: int) -> None:
    frames = [f"{k:06d}" for k in range(100)]
    parts = [shard(frames, i, n) for i in range(n)]
    assert sorted(f for part in parts for f in part) == frames  # every frame exactly once
    assert max(map(len, parts)) - min(map(len, parts)) <= 1
    with pytest.raises(ValueError):
        shard(frames, n, n)


def test_shard_flag_is_validated(capsys: pytest.CaptureFixture[str]) -> None:
    for bad in ("3/3", "a/b", "-1/2", "2"):
        with pytest.raises(SystemExit):
            main(["detect", "--data", ".", "--shard", bad])
    assert "expected I/N" in capsys.readouterr().err


def test_fov_camera() -> None:
    cam = camera_from_fov(1242, 375, 81.0)
    assert cam.cx == 621 and cam.cy == 187.5
    assert cam.fx == pytest.approx(621 / np.tan(np.radians(40.5)))
    with pytest.raises(ValueError, match="field of view"):
        camera_from_fov(100, 100, 0.0)


@pytest.mark.skipif(not MODEL.is_file(), reason=f"model {MODEL} not built")
def test_video_in_video_out(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A 5-frame MP4 in, an MP4 of drawings (image + BEV strip) out, decodable, same count."""
    rng = np.random.default_rng(3)
    config = ProceduralConfig(image_size=(640, 192), focal=372.0)
    frames = [render_procedural(config, rng).image for _ in range(5)]
    source = tmp_path / "in.mp4"
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(source), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (w, h))
    for bgr in frames:
        writer.write(bgr)
    writer.release()
    out = tmp_path / "out.mp4"
    code = main(
        ["detect", "--model", str(MODEL), "--video", str(source), "--out", str(out), "--fov", "81"]
    )
    assert code == 0 and "guessed from --fov" in capsys.readouterr().err
    decoded, count, fps = read_frames(out)
    images = list(decoded)
    assert len(images) == count == 5 and fps == pytest.approx(10.0)
    assert images[0].shape[0] >= h and images[0].shape[1] > w  # the BEV strip is beside
    folder = tmp_path / "frames"
    folder.mkdir()
    for k, bgr in enumerate(frames[:3]):
        cv2.imwrite(str(folder / f"{k:04d}.png"), bgr)
    out2 = tmp_path / "out2.mp4"
    assert main(["detect", "--model", str(MODEL), "--video", str(folder), "--out", str(out2),
                 "--P2", KITTI_P2]) == 0  # fmt: skip
    assert len(list(read_frames(out2)[0])) == 3
