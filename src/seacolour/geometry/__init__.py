"""Geometry shared by every stage: visibility, sampling, ray casting, rasterising, culling.

The stages (``ranges``, ``evaluate``, ``texture``, ``consistency``, ``multiview``, the
simulator) all ask the same few geometric questions of a survey; the answers live here, in
one module per job, and the stages import them from here rather than from each other:

:mod:`~seacolour.geometry.sampling`
    Points on the surface (:func:`sample_surface_points`, :func:`backproject_points`) and
    bilinear image samples at pixel coordinates (:func:`sample_bilinear`).
:mod:`~seacolour.geometry.visibility`
    Which points a view sees (:func:`visible_points`: in the frame, and the range map agrees
    within :data:`RANGE_TOLERANCE`), and the same for many points with spatial culling
    (:class:`ViewCuller`, :func:`visible_samples`).
:mod:`~seacolour.geometry.footprint`
    Whether all four pixels a bilinear sample reads see the point's surface
    (:func:`clean_footprint`).
:mod:`~seacolour.geometry.surface`
    Vertex normals and surface area of a mesh.
:mod:`~seacolour.geometry.raycast`
    First hits of rays on a mesh with Embree (:class:`RayCaster`, :func:`cast_view`).
:mod:`~seacolour.geometry.raster`
    Exact z-buffer range maps (:class:`Rasteriser`, :class:`MeshRanges`), range maps
    interpolated from sparse points, and texel rasterising for texture atlases.
:mod:`~seacolour.geometry.projection`
    Points projected into views: field-of-view coverage, range-map residuals at SfM points.

Conventions: pixel ``[i, j]`` has its centre at ``(u, v) = (j + 0.5, i + 0.5)`` (COLMAP);
ranges are Euclidean distances from the camera centre, NaN where unknown. Importing this
package loads numpy only: Embree, numba's compiler and scipy load when first used.
"""

from seacolour.geometry.footprint import clean_footprint
from seacolour.geometry.projection import (
    farthest_range,
    mesh_coverage,
    point_residual,
    points_in_view,
)
from seacolour.geometry.raster import (
    ENGINES,
    MeshRanges,
    PixelGrid,
    Rasteriser,
    interpolate_point_ranges,
    rasterise_texels,
)
from seacolour.geometry.raycast import Hits, RayCaster, cast_view, hit_fraction, range_map
from seacolour.geometry.sampling import (
    backproject_points,
    bilinear_corners,
    sample_bilinear,
    sample_surface_points,
)
from seacolour.geometry.surface import surface_area, vertex_normals
from seacolour.geometry.visibility import (
    RANGE_TOLERANCE,
    ImageLoader,
    ViewCuller,
    visible_points,
    visible_samples,
)

__all__ = [
    "ENGINES",
    "RANGE_TOLERANCE",
    "Hits",
    "ImageLoader",
    "MeshRanges",
    "PixelGrid",
    "RayCaster",
    "Rasteriser",
    "ViewCuller",
    "backproject_points",
    "bilinear_corners",
    "cast_view",
    "clean_footprint",
    "farthest_range",
    "hit_fraction",
    "interpolate_point_ranges",
    "mesh_coverage",
    "point_residual",
    "points_in_view",
    "range_map",
    "rasterise_texels",
    "sample_bilinear",
    "sample_surface_points",
    "surface_area",
    "vertex_normals",
    "visible_points",
    "visible_samples",
]
