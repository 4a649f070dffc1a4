"""Detection results as JSON-ready dicts and KITTI label text (one shape for CLI and service)."""

from __future__ import annotations

import math
from dataclasses import asdict

from kitti.io import format_label_line
from models.types import sigma_per_axis

from .pipeline import DetectionResult, to_kitti_objects


def _r(x: float, nd: int = 4) -> float:
    return round(float(x), nd)


def _finite_or_none(value: object) -> object:
    return None if isinstance(value, float) and not math.isfinite(value) else value


def result_to_dict(result: DetectionResult, classes: tuple[str, ...]) -> dict:
    """The detections (KITTI fields + uncertainty + refined), pairs and refinement summary."""
    d = result.detections
    detections = []
    for n in range(len(d)):
        detections.append(
            {
                "type": classes[int(d.cls[n])],
                "truncated": 0.0,
                "occluded": 0,
                "alpha": _r(d.alpha[n]),
                "bbox": [_r(v, 2) for v in d.bbox[n]],
                "dimensions": {
                    "h": _r(d.dims[n, 0], 3),
                    "w": _r(d.dims[n, 1], 3),
                    "l": _r(d.dims[n, 2], 3),
                },
                "location": [_r(v, 3) for v in d.location[n]],
                "rotation_y": _r(d.rotation_y[n]),
                "score": _r(d.score[n]),
                "uncertainty": {
                    "sigma_z": _r(d.sigma_depth[n]),
                    "sigma_uv": _r(d.sigma_uv[n]),
                    "location_sigma": [_r(v) for v in d.sigma_location[n]],
                },
                "refined": bool(d.refined[n]),
            }
        )
    p = result.pairs
    sigma_k = sigma_per_axis(p.sigma, len(p))
    pairs = [
        {
            "i": int(p.i[m]),
            "j": int(p.j[m]),
            "k": [_r(v) for v in p.distance[m]],
            "sigma_k": [_r(v) for v in sigma_k[m]],
        }
        for m in range(len(p))
    ]
    summary = None
    if result.refine_summary is not None:  # costs are NaN when nothing was solved: JSON null
        summary = {k: _finite_or_none(v) for k, v in asdict(result.refine_summary).items()}
    return {
        "image_size": {"width": result.image_size[0], "height": result.image_size[1]},
        "detections": detections,
        "pairs": pairs,
        "refinement": summary,
    }


def result_to_kitti(result: DetectionResult, classes: tuple[str, ...]) -> str:
    """KITTI label text (16 columns, with score), one line per detection."""
    return "".join(
        format_label_line(o) + "\n" for o in to_kitti_objects(result.detections, classes)
    )
