"""3-D summed-area tables: sums of a grid over any axis-aligned box in O(1).

``summed_area(mask)`` builds the table once (three cumulative sums); ``box_sum(table, lo, hi)``
then sums any half-open box ``[lo, hi)`` of voxel indices with eight look-ups
(inclusion-exclusion), vectorized over many boxes.
"""

from __future__ import annotations

import numpy as np


def summed_area(mask: np.ndarray) -> np.ndarray:
    """Summed-area table (nx+1, ny+1, nz+1) int64 of a grid (nx, ny, nz), with a zero border:
    ``table[i, j, k]`` is the sum of ``mask[:i, :j, :k]``."""
    table = np.zeros(tuple(s + 1 for s in mask.shape), dtype=np.int64)
    inner = table[1:, 1:, 1:]
    # The three cumulative sums written straight into the table (a running sum along an
    # axis may overwrite its input), without temporaries of the table's size.
    np.cumsum(mask, axis=0, dtype=np.int64, out=inner)
    np.cumsum(inner, axis=1, out=inner)
    np.cumsum(inner, axis=2, out=inner)
    return table


def box_sum(table: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Sums over half-open boxes ``[lo, hi)`` from a :func:`summed_area` table.

    ``lo``, ``hi``: integer corners (..., 3) with 0 <= lo <= hi <= shape. Returns (...) int64.
    """
    x0, y0, z0 = lo[..., 0], lo[..., 1], lo[..., 2]
    x1, y1, z1 = hi[..., 0], hi[..., 1], hi[..., 2]
    return (
        table[x1, y1, z1]
        - table[x0, y1, z1]
        - table[x1, y0, z1]
        - table[x1, y1, z0]
        + table[x0, y0, z1]
        + table[x0, y1, z0]
        + table[x1, y0, z0]
        - table[x0, y0, z0]
    )
