"""The pair matching rule of paper section 3.4, shared by training targets and inference.

Two objects of the same class form a pair when the circle whose diameter joins their 2D box
centres contains no other centre of that class. Counting only same-class centres as
blockers is what reproduces the paper's Table 1 (docs/pairs.md compares the variants).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


def match_pairs(centers: ArrayLike, classes: ArrayLike) -> NDArray[np.int64]:
    """Index pairs (M, 2), i < j, of same-class objects whose diameter circle is empty.

    ``centers`` (N, 2) are 2D box centres, ``classes`` (N,) their class ids. A pair is
    dropped when another centre of the same class lies strictly inside its circle, and when
    the two centres coincide (a zero-diameter circle carries no geometry).
    """
    c = np.asarray(centers, dtype=np.float64).reshape(-1, 2)
    cls = np.asarray(classes).reshape(-1)
    n = c.shape[0]
    if cls.shape[0] != n:
        raise ValueError(f"{n} centres but {cls.shape[0]} classes")
    if n < 2:
        return np.zeros((0, 2), dtype=np.int64)
    i, j = np.triu_indices(n, k=1)
    same = cls[i] == cls[j]
    i, j = i[same], j[same]
    mid = 0.5 * (c[i] + c[j])  # (M, 2)
    r2 = 0.25 * np.sum((c[i] - c[j]) ** 2, axis=1)
    d2 = np.sum((c[None, :, :] - mid[:, None, :]) ** 2, axis=2)  # (M, N)
    idx = np.arange(n)[None, :]
    blocks = (d2 < r2[:, None] * (1.0 - 1e-12)) & (cls[None, :] == cls[i][:, None])
    blocks &= (idx != i[:, None]) & (idx != j[:, None])
    valid = ~blocks.any(axis=1) & (r2 > 0)
    return np.stack([i[valid], j[valid]], axis=1).astype(np.int64)
