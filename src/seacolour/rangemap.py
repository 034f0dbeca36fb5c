"""Pure array functions on range maps: depth edges and filling unknown ranges.

A range map is a ``(height, width)`` array of the distance ``d(u, v)`` from the camera to
the scene along each pixel's ray (the ``d`` of Eq. 18-22). Unknown ranges (no mesh behind
the pixel, a hole in the reconstruction) are NaN, zero or negative.

* :func:`depth_edges` marks the pixels near a depth discontinuity. There a range map made
  from an imperfect (smoothed, coarse, slightly misplaced) mesh is least trustworthy: a
  pixel of the far surface can get the near surface's range and vice versa, which a
  range-dependent correction (Eq. 18-20, or the multiview model) turns into a bright or
  dark halo along the silhouette.
* :func:`inpaint_ranges` fills unknown ranges smoothly from their known neighbours, so a
  range-dependent correction can go on across a hole instead of switching to another
  model there (which leaves a visible step at the hole's border).
* :func:`refill_ranges` is the range map a correction (or a fit's normals) uses: depth-edge
  pixels refilled from their surroundings and, unless asked to keep them, unknown ranges
  filled too.
"""

from __future__ import annotations

import cv2
import numpy as np

from seacolour.errors import SeacolourError

__all__ = ["depth_edges", "inpaint_ranges", "known_ranges", "refill_ranges"]

#: Relaxation sweeps after the push-pull fill (see inpaint_ranges).
_RELAX_SWEEPS = 8


def _check_map(range_map: object, name: str = "range_map") -> np.ndarray:
    r = np.asarray(range_map)
    if r.ndim != 2 or r.shape[0] < 1 or r.shape[1] < 1:
        raise SeacolourError(f"{name} must be a non-empty 2-D (height, width) array, "
                             f"got shape {r.shape}")
    if not np.issubdtype(r.dtype, np.number) or np.iscomplexobj(r):
        raise SeacolourError(f"{name} must be a real numeric array, got dtype {r.dtype}")
    return r


def known_ranges(range_map: np.ndarray) -> np.ndarray:
    """Mask of the pixels whose range is known (finite and positive).

    Parameters
    ----------
    range_map : numpy.ndarray
        ``(height, width)`` ranges; NaN, infinite, zero or negative values are unknown.

    Returns
    -------
    numpy.ndarray
        ``(height, width)`` bool, True where the range is known.

    Examples
    --------
    >>> known_ranges(np.array([[1.0, np.nan], [0.0, 2.5]]))
    array([[ True, False],
           [False,  True]])
    """
    r = _check_map(range_map)
    with np.errstate(invalid="ignore"):
        return np.isfinite(r) & (r > 0)


def depth_edges(range_map: np.ndarray, *, threshold: float = 0.05, width: int = 2
                ) -> np.ndarray:
    """Pixels within ``width`` pixels of a depth discontinuity.

    Two 4-neighbours whose ranges ``d1 <= d2`` are both known form a discontinuity when the
    relative jump ``(d2 - d1) / d1`` exceeds ``threshold``; the jump is relative so that the
    mask does not depend on the unit of the ranges (metres or SfM model units) and scales
    with the parallax error a misplaced mesh causes, which grows with range. Both pixels of
    every such pair are marked, then the mask is dilated by ``width`` pixels (a square
    neighbourhood), because the silhouette of a smoothed or misplaced mesh is off by a few
    pixels. A neighbour of unknown range never makes an edge (a hole is not a jump; fill it
    with :func:`inpaint_ranges`), although the dilated mask may cover unknown pixels.

    Parameters
    ----------
    range_map : numpy.ndarray
        ``(height, width)`` ranges ``d(u, v)`` of Eq. 18-22; NaN, zero or negative values
        are unknown.
    threshold : float, optional
        Smallest relative range jump between neighbours counted as a discontinuity (> 0).
        Smooth terrain seen at a grazing angle changes range by a small fraction per pixel;
        5% between adjacent pixels is far more than that at survey resolutions.
    width : int, optional
        Dilation radius in pixels (>= 0); 0 marks only the pixels of the jump itself.

    Returns
    -------
    numpy.ndarray
        ``(height, width)`` bool mask, True near a depth discontinuity.

    Examples
    --------
    A step from 2 m to 3 m between columns 2 and 3:

    >>> r = np.full((3, 6), 2.0)
    >>> r[:, 3:] = 3.0
    >>> depth_edges(r, width=0).astype(int)
    array([[0, 0, 1, 1, 0, 0],
           [0, 0, 1, 1, 0, 0],
           [0, 0, 1, 1, 0, 0]])
    >>> depth_edges(r, width=1)[0].astype(int)
    array([0, 1, 1, 1, 1, 0])

    Scaling every range by the same factor gives the same mask, and a hole is no edge:

    >>> bool(np.array_equal(depth_edges(r * 37.0), depth_edges(r)))
    True
    >>> bool(depth_edges(np.array([[1.0, np.nan, 1.0]])).any())
    False
    """
    r = _check_map(range_map)
    if not (isinstance(threshold, (int, float, np.integer, np.floating))
            and np.isfinite(threshold) and threshold > 0):
        raise SeacolourError(f"threshold must be a positive finite number, got {threshold!r}")
    if (isinstance(width, bool) or not isinstance(width, (int, np.integer)) or width < 0):
        raise SeacolourError(f"width must be a non-negative integer, got {width!r}")
    known = known_ranges(r)
    # Unknown ranges become 0; the pairs with an unknown member are masked out below.
    r = np.where(known, r, 0).astype(np.float32, copy=False)
    limit = np.float32(threshold)
    edge = np.zeros(r.shape, dtype=bool)
    for a, b, ka, kb, ea, eb in (
            (r[:, :-1], r[:, 1:], known[:, :-1], known[:, 1:], edge[:, :-1], edge[:, 1:]),
            (r[:-1], r[1:], known[:-1], known[1:], edge[:-1], edge[1:])):
        # The jump between two neighbours, relative to the nearer one.
        jump = np.abs(a - b)
        nearer = np.minimum(a, b)
        nearer *= limit
        jump = jump > nearer
        jump &= ka
        jump &= kb
        ea |= jump
        eb |= jump
    if width > 0 and edge.any():
        kernel = np.ones((2 * int(width) + 1, 2 * int(width) + 1), np.uint8)
        edge = cv2.dilate(edge.view(np.uint8), kernel).astype(bool)
    return edge


def inpaint_ranges(range_map: np.ndarray, *, unknown: np.ndarray | None = None) -> np.ndarray:
    """Fill unknown ranges smoothly from their known neighbours (push-pull pyramid).

    A weighted image pyramid: each coarser level is the Gaussian-weighted average of the
    known ranges below it (weight 0 where unknown), down to a single pixel, and the fill
    comes back up, each level taking its own average where it has enough weight and the
    interpolated coarser level elsewhere; a few relaxation sweeps (Laplace's equation in
    the unknown pixels) then make the fill meet the known ranges continuously. Known ranges
    are returned unchanged; a pixel in a hole gets a smooth blend of the ranges around the
    hole, nearest ones weighing most, so a range-dependent correction runs on across the
    hole without a step at its border. The cost is a few passes over the image (a 1360 x
    1024 map takes about 30 ms).

    Parameters
    ----------
    range_map : numpy.ndarray
        ``(height, width)`` ranges; NaN, infinite, zero or negative values are unknown.
    unknown : numpy.ndarray, optional
        ``(height, width)`` bool mask of further pixels to treat as unknown and refill
        (e.g. :func:`depth_edges`, so that pixels at a silhouette take the range of their
        surroundings).

    Returns
    -------
    numpy.ndarray
        ``(height, width)`` float ranges (float32 input stays float32, anything else becomes
        float64), all known, except a map with no known range at all, which is returned
        as a float copy, unchanged.

    Examples
    --------
    >>> r = np.array([[1.0, 1.0, np.nan, 3.0, 3.0]])
    >>> out = inpaint_ranges(r)
    >>> out[0, [0, 1, 3, 4]].tolist()
    [1.0, 1.0, 3.0, 3.0]
    >>> bool(1.0 < out[0, 2] < 3.0)
    True
    >>> bool(np.isnan(inpaint_ranges(np.full((2, 2), np.nan))).all())
    True
    """
    r = _check_map(range_map)
    dtype = np.float32 if r.dtype == np.float32 else np.float64
    out = r.astype(dtype, copy=True)
    known = known_ranges(r)
    if unknown is not None:
        unknown = np.asarray(unknown)
        if unknown.shape != r.shape or unknown.dtype != bool:
            raise SeacolourError(f"unknown must be a bool mask of shape {r.shape}, got "
                                 f"{unknown.dtype} of shape {unknown.shape}")
        known = known & ~unknown
    if known.all() or not known.any():
        return out
    # float32 keeps the pyramid fast; its range (down to 1e-38) leaves a usable weight at
    # the coarse levels even for a single known pixel in a large map.
    w = known.astype(np.float32)
    v = np.where(known, r, 0).astype(np.float32)
    weights, values = [w], [v]
    while max(w.shape) > 1:
        w = cv2.pyrDown(w, borderType=cv2.BORDER_REFLECT101)
        v = cv2.pyrDown(v, borderType=cv2.BORDER_REFLECT101)
        weights.append(w)
        values.append(v)
    # Coarsest level (one pixel): the weighted mean, or the plain mean of the known ranges
    # should the weight have underflowed.
    w, v = weights[-1], values[-1]
    est = v / w if w[0, 0] > 0 else np.full_like(w, r[known].mean())
    for w, v in zip(weights[-2:0:-1], values[-2:0:-1], strict=True):
        up = cv2.pyrUp(est, dstsize=(w.shape[1], w.shape[0]), borderType=cv2.BORDER_REFLECT101)
        # A pixel trusts its own average in proportion to its weight (1 in a fully known
        # neighbourhood), the interpolated coarser level for the rest.
        alpha = np.minimum(w, 1.0)
        est = alpha * (v / np.maximum(w, 1e-30)) + (1.0 - alpha) * up
    # Level 0: known pixels keep their range, unknown ones (weight 0) take the pull.
    up = cv2.pyrUp(est, dstsize=(r.shape[1], r.shape[0]), borderType=cv2.BORDER_REFLECT101)
    fill_mask = ~known
    # The pull is a blurred blend, a little off the ranges at a hole's border: a few
    # Jacobi sweeps of Laplace's equation in the unknown pixels (known ones fixed) make the
    # fill meet its border continuously, on the bounding box of the unknown pixels only.
    rows = np.flatnonzero(fill_mask.any(axis=1))
    cols = np.flatnonzero(fill_mask.any(axis=0))
    box = (slice(max(rows[0] - 1, 0), rows[-1] + 2), slice(max(cols[0] - 1, 0), cols[-1] + 2))
    inside = fill_mask[box]
    field = np.where(inside, up[box], r[box]).astype(np.float32)
    for _ in range(_RELAX_SWEEPS):
        smooth = cv2.blur(field, (3, 3), borderType=cv2.BORDER_REFLECT)
        np.copyto(field, smooth, where=inside)
    out[box][inside] = field[inside]
    return out


def refill_ranges(range_map: np.ndarray, *, edges: np.ndarray | None = None,
                  keep_unknown: bool = False) -> np.ndarray:
    """The range map a range-dependent correction uses: depth edges refilled, holes filled.

    Pixels near a depth discontinuity (:func:`depth_edges`) take the range of their
    surroundings (:func:`inpaint_ranges`): a range map from an imperfect mesh puts the near
    surface's range on pixels of the far one (and vice versa) along a silhouette, which
    Eq. 18-20 (or the multiview model) turns into a bright or dark halo. Unknown ranges are
    filled as well unless ``keep_unknown``; a map that is all edge (a very rough scene)
    keeps its ranges rather than none.

    Parameters
    ----------
    range_map : numpy.ndarray
        ``(height, width)`` ranges; NaN, infinite, zero or negative values are unknown.
    edges : numpy.ndarray, optional
        ``(height, width)`` bool mask of the depth edges, if already computed
        (default: :func:`depth_edges` of ``range_map``).
    keep_unknown : bool
        Leave unknown ranges unknown (NaN) instead of filling them.

    Returns
    -------
    numpy.ndarray
        ``(height, width)`` ranges in ``range_map``'s float type (``range_map`` itself when
        nothing needs refilling).

    Examples
    --------
    >>> r = np.ones((8, 8), np.float32)
    >>> r[:, 4:] = 3.0
    >>> r[0, 0] = np.nan
    >>> out = refill_ranges(r)
    >>> bool(np.isfinite(out).all()), float(out[7, 0]), float(out[7, 7])
    (True, 1.0, 3.0)
    >>> bool(np.isnan(refill_ranges(r, keep_unknown=True)[0, 0]))
    True
    """
    r = _check_map(range_map)
    if edges is None:
        edges = depth_edges(r)
    known = known_ranges(r)
    if not edges.any() and (keep_unknown or known.all()):
        return r
    out = inpaint_ranges(r, unknown=edges if (known & ~edges).any() else None)
    if keep_unknown:
        out[~known] = np.nan
    return out
