"""Bilinear footprints: whether the four pixels a sample reads all see the point's surface."""

from __future__ import annotations

import numpy as np

from seacolour.geometry.sampling import bilinear_corners

__all__ = ["clean_footprint"]


def clean_footprint(ranges: np.ndarray, uv: np.ndarray, distance: np.ndarray,
                     tolerance: float) -> np.ndarray:
    """Samples whose four bilinear source pixels all see the point's surface.

    ``visible_points`` tests the nearest pixel only; at the rim of the mesh, at holes and at
    occlusion edges, bilinear sampling would still mix in pixels of the background (or of
    nothing), which darkens rims and smears silhouettes into the texture. The neighbours may
    disagree by up to 3x the tolerance, which keeps oblique views of steep faces.

    Examples
    --------
    >>> import numpy as np
    >>> ranges = np.full((4, 4), 2.0)
    >>> ranges[0, 0] = np.nan  # unknown: a hole in the range map
    >>> uv = np.array([[2.0, 2.0], [0.6, 0.6]])  # the second reads pixel [0, 0]
    >>> clean_footprint(ranges, uv, np.array([2.0, 2.0]), tolerance=0.02)
    array([ True, False])
    """
    x0, y0, x1, y1, _, _ = bilinear_corners(np.asarray(uv, dtype=np.float64).reshape(-1, 2),
                                            *ranges.shape)
    slack = 3.0 * tolerance * distance
    ok = np.ones(len(uv), bool)
    with np.errstate(invalid="ignore"):  # NaN (unknown) compares False: rejected
        for rows, cols in ((y0, x0), (y0, x1), (y1, x0), (y1, x1)):
            ok &= np.abs(ranges[rows, cols] - distance) <= slack
    return ok
