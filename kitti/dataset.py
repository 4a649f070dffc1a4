"""The KITTI object layout on disk: ``ROOT/training/{image_2,label_2,calib}`` and
``ROOT/ImageSets/{train,val}.txt``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .io import CalibFile, KittiObject, read_calib, read_label


@dataclass(frozen=True)
class KittiDataset:
    root: Path

    @property
    def training(self) -> Path:
        return self.root / "training"

    def label_path(self, frame: str) -> Path:
        return self.training / "label_2" / f"{frame}.txt"

    def calib_path(self, frame: str) -> Path:
        return self.training / "calib" / f"{frame}.txt"

    def image_path(self, frame: str) -> Path:
        for ext in (".png", ".jpg"):
            path = self.training / "image_2" / f"{frame}{ext}"
            if path.exists():
                return path
        return self.training / "image_2" / f"{frame}.png"

    def frames(self, split: str | Path | None = None, limit: int | None = None) -> list[str]:
        """Frame ids of a split: a name under ImageSets (``train``), a file, or all labels;
        with ``limit``, its first ``limit`` frames."""
        if split is None:
            ids = sorted(p.stem for p in (self.training / "label_2").glob("*.txt"))
        else:
            path = Path(split)
            if not path.exists():
                path = self.root / "ImageSets" / f"{split}.txt"
            if not path.exists():
                raise FileNotFoundError(f"split {split!r}: no such file (looked for {path})")
            ids = [line.strip() for line in path.read_text().splitlines() if line.strip()]
        return ids[:limit] if limit else ids

    def label(self, frame: str) -> list[KittiObject]:
        return read_label(self.label_path(frame))

    def calib(self, frame: str) -> CalibFile:
        return read_calib(self.calib_path(frame))
