"""Dataset statistics in the layout of the paper's Table 1 (objects, pairs, paired objects)."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from models.layout import CLASSES
from models.pairs import match_pairs

from .dataset import KittiDataset
from .io import KittiObject


@dataclass
class PairStats:
    frames: int = 0
    objects: Counter[str] = field(default_factory=Counter)
    pairs: Counter[str] = field(default_factory=Counter)
    paired_objects: Counter[str] = field(default_factory=Counter)
    occluded: Counter[str] = field(default_factory=Counter)
    truncated: Counter[str] = field(default_factory=Counter)
    other_types: Counter[str] = field(default_factory=Counter)

    def add_frame(self, objects: list[KittiObject], classes: tuple[str, ...] = CLASSES) -> None:
        self.frames += 1
        kept = [o for o in objects if o.type in classes]
        for o in objects:
            if o.type not in classes:
                self.other_types[o.type] += 1
        for o in kept:
            self.objects[o.type] += 1
            self.occluded[o.type] += int(o.occluded >= 1)
            self.truncated[o.type] += int(o.truncated > 0.15)
        if len(kept) < 2:
            return
        centers = np.array(
            [[(o.bbox[0] + o.bbox[2]) / 2, (o.bbox[1] + o.bbox[3]) / 2] for o in kept]
        )
        cls = np.array([classes.index(o.type) for o in kept])
        pairs = match_pairs(centers, cls)
        for k, name in enumerate(classes):
            sel = pairs[cls[pairs[:, 0]] == k]
            self.pairs[name] += len(sel)
            self.paired_objects[name] += len(np.unique(sel))

    def table(self, classes: tuple[str, ...] = CLASSES) -> str:
        rows = [
            f"{self.frames} frames",
            f"{'class':<12}{'objects':>9}{'pairs':>8}{'paired':>8}{'occluded':>10}{'truncated':>11}",
        ]
        for name in classes:
            rows.append(
                f"{name:<12}{self.objects[name]:>9}{self.pairs[name]:>8}"
                f"{self.paired_objects[name]:>8}{self.occluded[name]:>10}{self.truncated[name]:>11}"
            )
        if self.other_types:
            rows.append(
                "other rows: " + ", ".join(f"{k} {v}" for k, v in sorted(self.other_types.items()))
            )
        return "\n".join(rows)


def dataset_stats(root: str | Path, split: str | None = None, progress: bool = True) -> PairStats:
    """Table-1 counts for a KITTI-layout directory (optionally one split)."""
    ds = KittiDataset(Path(root))
    stats = PairStats()
    for frame in tqdm(ds.frames(split), desc="stats", unit="frame", disable=not progress):
        stats.add_frame(ds.label(frame))
    return stats
