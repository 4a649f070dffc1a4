"""Read and write KITTI object labels and calibration files.

Label rows have 15 columns (16 with a score), written with KITTI's own formatting (%.2f,
an integer occlusion level, and the short ``DontCare`` form), so files round-trip byte for
byte. Parse errors name the file, the line and the field.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from models.types import Calibration

LABEL_FIELDS = (
    "type", "truncated", "occluded", "alpha", "x1", "y1", "x2", "y2",
    "h", "w", "l", "x", "y", "z", "rotation_y", "score",
)  # fmt: skip


class KittiFormatError(ValueError):
    """A malformed KITTI file; the message says where and what."""

    def __init__(self, source: str, line: int | None, message: str) -> None:
        where = f"{source}:{line}" if line is not None else source
        super().__init__(f"{where}: {message}")
        self.source, self.line = source, line


@dataclass(frozen=True)
class KittiObject:
    """One label row. ``location`` is the bottom centre (x, y, z); dims are (h, w, l)."""

    type: str
    truncated: float
    occluded: int
    alpha: float
    bbox: tuple[float, float, float, float]
    dims: tuple[float, float, float]
    location: tuple[float, float, float]
    rotation_y: float
    score: float | None = None

    @property
    def is_dontcare(self) -> bool:
        return self.type == "DontCare"


def parse_label_line(text: str, source: str = "<label>", line: int | None = None) -> KittiObject:
    parts = text.split()
    if len(parts) not in (15, 16):
        raise KittiFormatError(source, line, f"expected 15 or 16 columns, found {len(parts)}")
    values: list[float] = []
    for name, raw in zip(LABEL_FIELDS[1:], parts[1:], strict=False):
        try:
            value = float(raw)
        except ValueError:
            raise KittiFormatError(
                source, line, f"field {name!r} is not a number: {raw!r}"
            ) from None
        if not math.isfinite(value):
            raise KittiFormatError(source, line, f"field {name!r} is not finite: {raw!r}")
        values.append(value)
    if values[1] != int(values[1]):
        raise KittiFormatError(source, line, f"field 'occluded' must be an integer: {parts[2]!r}")
    return KittiObject(
        type=parts[0],
        truncated=values[0],
        occluded=int(values[1]),
        alpha=values[2],
        bbox=(values[3], values[4], values[5], values[6]),
        dims=(values[7], values[8], values[9]),
        location=(values[10], values[11], values[12]),
        rotation_y=values[13],
        score=values[14] if len(values) == 15 else None,
    )


def read_label(path: str | Path) -> list[KittiObject]:
    """All rows of a label file (blank lines skipped)."""
    path = Path(path)
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise KittiFormatError(str(path), None, "not a text file") from None
    return [
        parse_label_line(row, str(path), n)
        for n, row in enumerate(text.splitlines(), start=1)
        if row.strip()
    ]


def _f(value: float) -> str:
    return f"{value:.2f}"  # as C's printf: -0.001 -> "-0.00", exactly as KITTI's files have it


def format_label_line(obj: KittiObject) -> str:
    """One label row in KITTI's formatting (no newline)."""
    if obj.is_dontcare:
        head = "DontCare -1 -1 -10"
        tail = "-1 -1 -1 -1000 -1000 -1000 -10"
        row = f"{head} {' '.join(_f(v) for v in obj.bbox)} {tail}"
    else:
        numbers = [*obj.bbox, *obj.dims, *obj.location, obj.rotation_y]
        row = " ".join(
            [obj.type, _f(obj.truncated), str(int(obj.occluded)), _f(obj.alpha)]
            + [_f(v) for v in numbers]
        )
    if obj.score is not None:
        row += f" {obj.score:.4f}"
    return row


def write_label(path: str | Path, objects: Iterable[KittiObject]) -> None:
    Path(path).write_text("".join(format_label_line(o) + "\n" for o in objects))


# --- calibration ----------------------------------------------------------------------

CALIB_SHAPES = {
    "P0": (3, 4), "P1": (3, 4), "P2": (3, 4), "P3": (3, 4),
    "R0_rect": (3, 3), "Tr_velo_to_cam": (3, 4), "Tr_imu_to_velo": (3, 4),
}  # fmt: skip


@dataclass(frozen=True)
class CalibFile:
    """The matrices of a KITTI calib file, by name."""

    matrices: dict[str, NDArray[np.float64]]

    @property
    def camera(self) -> Calibration:
        """The left colour camera (P2), which the labels' 2D boxes are drawn in."""
        return Calibration(self.matrices["P2"])


def _parse_matrix(name: str, raw: Sequence[str], source: str, line: int) -> NDArray[np.float64]:
    shape = CALIB_SHAPES.get(name)
    try:
        values = np.array([float(v) for v in raw], dtype=np.float64)
    except ValueError:
        bad = next(v for v in raw if not _is_float(v))
        raise KittiFormatError(source, line, f"{name}: not a number: {bad!r}") from None
    if not np.all(np.isfinite(values)):
        raise KittiFormatError(source, line, f"{name}: non-finite value")
    if shape is None:
        return values
    if values.size != shape[0] * shape[1]:
        raise KittiFormatError(
            source, line, f"{name}: expected {shape[0] * shape[1]} numbers, found {values.size}"
        )
    return values.reshape(shape)


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def parse_calib_text(text: str, source: str = "<calib>", require_p2: bool = True) -> CalibFile:
    """Parse calib text: ``NAME: v v v ...`` lines (KITTI's P0..P3, R0_rect, Tr_*)."""
    matrices: dict[str, NDArray[np.float64]] = {}
    for n, row in enumerate(text.splitlines(), start=1):
        if not row.strip():
            continue
        if ":" not in row:
            raise KittiFormatError(source, n, f"expected 'NAME: values', found {row[:40]!r}")
        name, _, rest = row.partition(":")
        matrices[name.strip()] = _parse_matrix(name.strip(), rest.split(), source, n)
    if require_p2 and "P2" not in matrices:
        raise KittiFormatError(source, None, "no P2 matrix (need a 'P2:' line with 12 numbers)")
    if "P2" in matrices:
        try:
            Calibration(matrices["P2"])
        except ValueError as exc:
            raise KittiFormatError(source, None, f"P2: {exc}") from None
    return CalibFile(matrices)


def read_calib(path: str | Path) -> CalibFile:
    path = Path(path)
    return parse_calib_text(path.read_text(), str(path))


def format_calib(calib: CalibFile) -> str:
    """Calib text in KITTI's formatting (%.12e), keys in the given order."""
    return "".join(
        f"{name}: {' '.join(f'{v:.12e}' for v in m.ravel())}\n"
        for name, m in calib.matrices.items()
    )


def write_calib(path: str | Path, calib: CalibFile) -> None:
    Path(path).write_text(format_calib(calib))


def parse_camera(text: str, source: str = "<calib>") -> Calibration:
    """A camera from a calib file's text, a bare ``P2:`` line, 12 numbers (P2), or 9 (K)."""
    stripped = text.strip()
    if not stripped:
        raise KittiFormatError(source, None, "empty calibration")
    if ":" in stripped:
        return parse_calib_text(stripped, source).camera
    raw = stripped.replace(",", " ").replace("[", " ").replace("]", " ").split()
    if len(raw) == 12:
        return Calibration(_parse_matrix("P2", raw, source, 1))
    if len(raw) == 9:
        K = _parse_matrix("K", raw, source, 1).reshape(3, 3)
        return Calibration.from_K(K)
    raise KittiFormatError(source, None, f"expected a P2 (12 numbers) or K (9), found {len(raw)}")
