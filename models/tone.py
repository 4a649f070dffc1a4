"""Tone matching: each input's colour histogram moved toward the renderings' before the network.

Real KITTI photographs have 2.5x the grey-level spread of the renderings the network was trained
on (standard deviation ~80 against ~32: a sky clipped at 255, shadows near 10; the renderings
sit between 30 and 170). Per channel, the monotone map that gives an image the renderings'
histogram (classic histogram matching), blended with the identity at ``strength``, closes
that gap for every image the same way, with no label and nothing learned: renderings, whose
histograms are near the target already, barely move. ``monopair adapt-tone`` measures the
target on a model's training renders and chooses the strength on labelled renders; the
model's metadata carries both (``monopair.tone_match``) and ``Detector.infer`` applies them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

LEVELS = 256


@dataclass(frozen=True)
class ToneMatch:
    """Per-channel target CDFs (3, 256) of RGB grey levels and the blend toward them."""

    target_cdf: NDArray[np.float64]
    strength: float

    def __post_init__(self) -> None:
        cdf = np.asarray(self.target_cdf, dtype=np.float64)
        if cdf.shape != (3, LEVELS) or not np.all(np.isfinite(cdf)):
            raise ValueError(f"target_cdf must be 3 x {LEVELS} finite numbers, got {cdf.shape}")
        if (
            np.any(np.diff(cdf, axis=1) < 0)
            or cdf.min() < 0
            or np.any(np.abs(cdf[:, -1] - 1) > 1e-6)
        ):
            raise ValueError("target_cdf rows must rise from >= 0 to 1")
        if isinstance(self.strength, bool) or not (0.0 <= float(self.strength) <= 1.0):
            raise ValueError(f"strength must be in [0, 1], got {self.strength!r}")
        object.__setattr__(self, "target_cdf", cdf)
        object.__setattr__(self, "strength", float(self.strength))

    def to_json(self, **extra: object) -> str:
        """The metadata entry; ``extra`` keys (provenance, measurements) ride along."""
        cdf = [[round(float(v), 6) for v in row] for row in self.target_cdf]
        cdf = [row[:-1] + [1.0] for row in cdf]  # exact 1 at the top after rounding
        return json.dumps({"strength": self.strength, "target_cdf": cdf} | extra)

    @classmethod
    def from_json(cls, text: str) -> ToneMatch:
        """Parse a ``to_json`` entry; ValueError / KeyError / TypeError when malformed."""
        entry = json.loads(text)
        if not isinstance(entry, dict):
            raise TypeError(f"tone_match must be a JSON object, got {type(entry).__name__}")
        return cls(np.asarray(entry["target_cdf"], dtype=np.float64), entry["strength"])


def channel_cdfs(image: NDArray[np.uint8]) -> NDArray[np.float64]:
    """(3, 256) cumulative histograms of an (H, W, 3) uint8 image's channels."""
    counts = np.stack(
        [cv2.calcHist([image], [c], None, [LEVELS], [0, LEVELS]).reshape(-1) for c in range(3)]
    ).astype(np.float64)
    return np.cumsum(counts, axis=1) / max(counts[0].sum(), 1.0)


def matching_lut(source_cdf: NDArray[np.float64], tone: ToneMatch) -> NDArray[np.uint8]:
    """(1, 256, 3) OpenCV LUT taking levels of an image with ``source_cdf`` to the ones with the
    same rank in ``tone``'s target, blended with the identity at its strength; monotone."""
    levels = np.arange(LEVELS, dtype=np.float64)
    ramp = levels * 1e-12  # strictly rising, so flat stretches of a CDF interpolate defined
    luts = []
    for source, target in zip(source_cdf, tone.target_cdf, strict=True):
        matched = np.interp(source + ramp, target + ramp, levels)  # rank for rank
        luts.append((1.0 - tone.strength) * levels + tone.strength * matched)
    lut = np.clip(np.rint(np.stack(luts, axis=-1)), 0, LEVELS - 1).astype(np.uint8)
    return lut.reshape(1, LEVELS, 3)


def match_tone(
    canvas: NDArray[np.uint8], region: tuple[int, int, int, int], tone: ToneMatch
) -> NDArray[np.uint8]:
    """``canvas`` (H, W, 3) with its ``region`` (x0, y0, x1, y1: the letterboxed image, its
    padding left out) tone-matched by the region's own histogram; the padding unchanged."""
    x0, y0, x1, y1 = region
    if x1 <= x0 or y1 <= y0 or tone.strength == 0.0:
        return canvas
    image = np.ascontiguousarray(canvas[y0:y1, x0:x1])
    out = canvas.copy()
    out[y0:y1, x0:x1] = cv2.LUT(image, matching_lut(channel_cdfs(image), tone))
    return out
