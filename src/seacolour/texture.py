"""Photo-textured surface models: project an image set onto the survey mesh.

Bryson et al. (Sec. IV-V, Figs. 8-9) judge a colour correction by texturing the
structure-from-motion surface with the corrected images: uncorrected attenuation shows up as
banding that follows the vehicle's altitude, a good correction removes it. This module builds
those models for any image set of a survey (the raw images or a correction's output folder).

Per surface point (a mesh vertex, or a texel of a texture atlas):

* **Visibility** is that of :func:`seacolour.geometry.visible_points`: the point projects
  into the frame and the view's range map agrees with its distance within 2%, which rejects
  occluded points. :class:`~seacolour.geometry.ViewCuller` only skips, per view, the spatial
  tiles of points that cannot pass that test (outside the view cone or the range map's span
  of ranges); what it returns equals ``visible_points`` on all points.
* **Sampling** is :func:`seacolour.geometry.sample_bilinear` at the projected position; for
  texturing, a sample also needs all four of its bilinear source pixels to see the point's
  surface (range within 3x the tolerance), so that rims, holes and occlusion edges do not
  mix the background into the texture.
* **Weight** of a view: ``|cos(angle between view ray and surface normal)| / distance**2``:
  oblique views smear the texture and far views are dimmer, blurrier and more attenuated.
  The absolute cosine makes the weight independent of the mesh's normal orientation.
* **Robust average** (one streaming pass, one image in memory at a time): each point keeps the
  samples of its ``max_views`` best-weighted views (a fixed-size per-point reservoir: a new
  sample replaces the point's lowest-weight sample when its weight is higher), and counts all
  views that saw it. At the end, per point: the weighted median of the kept samples'
  luminance (mean of R, G, B) is the robust centre, samples whose luminance is farther from it
  than ``max(4.4 * MAD, 10% of the median, 0.01)`` are rejected (``4.4 * MAD = 3`` robust
  sigmas; the floors keep a few nearly equal samples from rejecting one another over noise),
  and the colour is the weighted mean of the remaining samples' RGB. Rejection works on
  luminance, so a sample is kept or dropped in all channels together and colours stay
  consistent. A weighted median needs all samples, a running approximation would depend on
  the image order; the bounded reservoir is exact for the views it keeps, deterministic and
  needs a single pass. Memory: about ``10 * max_views + 80`` bytes per point (uint16
  colours and float32 weights of the reservoir, positions, normals, the culling index); the
  reduction runs in chunks, and the chunks of views merge in order as they finish, so about
  one reservoir per thread is alive. Measured by ``benchmarks/bench_texture.py`` (200 images
  of 340x256): 4.2M faces (2.1M vertices) in 27 s and 1.67 GB peak RSS as PLY, 71 s and
  3.26 GB as an OBJ atlas of 2.4M texels.

Points seen by no image get colour 0 and are counted (:attr:`SurfaceColours.unseen`).

Outputs (:func:`texture_survey` / :func:`texture_model`, by the suffix of ``out``):

``.ply``
    The mesh with uint8 per-vertex colours.
``.obj``
    A texture-atlas model for meshes too coarse for vertex colours: ``NAME.obj`` with UVs,
    ``NAME.mtl`` and ``NAME_texture.png`` (8-bit RGB). The UV atlas comes from xatlas; each
    texel inside a chart becomes the 3D point its barycentrics give on its face, and is
    coloured exactly as a vertex would be. Texels outside the charts are filled from their
    neighbours for a few texels, so that bilinear filtering at chart borders does not bleed
    black.
``.glb``
    The same atlas model as one binary glTF file (texture embedded).

Colours are the images' linear values written as they are (``round(255 * value)``), without
an sRGB transfer function: the model shows what the image set holds, and a raw set and its
corrections stay comparable. All files are written atomically.
"""

from __future__ import annotations

import io
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from seacolour.checks import check_int_between, check_new_files
from seacolour.errors import SeacolourError
from seacolour.geometry import (
    RANGE_TOLERANCE,
    ImageLoader,
    ViewCuller,
    clean_footprint,
    rasterise_texels,
    sample_bilinear,
    surface_area,
    vertex_normals,
    visible_samples,
)
from seacolour.guard import check_output_folder, check_outputs, output_lock
from seacolour.progress import Progress
from seacolour.scheduler import Scheduler, job_chunks
from seacolour.sfm.mesh import check_mesh, read_mesh
from seacolour.sfm.model import View
from seacolour.survey.images import SurveyImages
from seacolour.survey.io import ImageOptions, SurveyError, write_bytes_atomic

DEFAULT_MAX_VIEWS = 8
"""Best-weighted views kept per surface point for the robust average."""
MAX_TEXTURE_SIZE = 2048
"""Default cap on the atlas side in texels (automatic sizing)."""
SUFFIXES = (".ply", ".obj", ".glb")

_MAD_SIGMAS = 3.0 * 1.4826  # 3 robust standard deviations, in units of the MAD
_REL_FLOOR = 0.10
_ABS_FLOOR = 0.01
_CHUNK = 1 << 18  # points per chunk of the final reduction
_ATLAS_BLOCK_FACES = 4000  # faces per xatlas sub-mesh (chart growing is superlinear)
_ATLAS_CHART_FACES = 1000  # a chart's area is capped at that of this many average faces
_ATLAS_FILL = 0.5  # typical atlas utilisation, for choosing the texel density
_GUTTER = 4  # texels the colours are extended beyond the charts

__all__ = [
    "DEFAULT_MAX_VIEWS",
    "SUFFIXES",
    "Atlas",
    "SurfaceColours",
    "TextureResult",
    "build_atlas",
    "point_colours",
    "texture_model",
    "texture_survey",
    "vertex_colours",
]


# --------------------------------------------------------------------------------------------
# Robust per-point colours
# --------------------------------------------------------------------------------------------

@dataclass(eq=False)
class SurfaceColours:
    """Robust per-point colours of an image set.

    Attributes
    ----------
    colours : numpy.ndarray
        ``(N, 3)`` float32 linear RGB in [0, 1]; 0 where no image saw the point.
    views : numpy.ndarray
        ``(N,)`` int32 number of images that saw each point and gave a clean sample (all of
        them, not only the ``max_views`` kept for the average).
    images : int
        Images that took part (had an image and a range map).
    """

    colours: np.ndarray = field(repr=False)
    views: np.ndarray = field(repr=False)
    images: int = 0

    @property
    def unseen(self) -> int:
        """Number of points no image saw (coloured 0)."""
        return int(np.count_nonzero(self.views == 0))

    def __len__(self) -> int:
        return len(self.views)

    def to_uint8(self) -> np.ndarray:
        """``(N, 3)`` uint8 colours, ``round(255 * value)`` of the linear values."""
        return np.round(np.clip(self.colours, 0.0, 1.0) * 255.0).astype(np.uint8)


class _Reservoir:
    """The ``k`` best-weighted samples per point, and the number of views per point."""

    def __init__(self, n: int, k: int) -> None:
        self.weight = np.zeros((n, k), np.float32)
        self.colour = np.zeros((n, k, 3), np.uint16)
        self.views = np.zeros(n, np.int32)
        self.used = 0  # images that took part

    def add(self, index: np.ndarray, samples: np.ndarray, weight: np.ndarray) -> None:
        # One image sees a point once, so the indices are unique and fancy assignment is safe.
        self.views[index] += 1
        slot = np.argmin(self.weight[index], axis=1)
        better = weight > self.weight[index, slot]
        index, slot = index[better], slot[better]
        self.weight[index, slot] = weight[better]
        self.colour[index, slot] = np.round(
            np.clip(samples[better], 0.0, 1.0) * 65535.0).astype(np.uint16)

    @staticmethod
    def merge(a: _Reservoir, b: _Reservoir) -> _Reservoir:
        """The reservoir of both view sets: per point the ``k`` best of the ``2k`` samples."""
        n, k = a.weight.shape
        out = _Reservoir(0, k)
        out.weight = np.empty_like(a.weight)
        out.colour = np.empty_like(a.colour)
        # In chunks of points: the 2k-wide temporaries of all points at once would take
        # several times the reservoirs' own memory.
        for start in range(0, n, _CHUNK):
            rows = slice(start, start + _CHUNK)
            weight = np.concatenate([a.weight[rows], b.weight[rows]], axis=1)
            colour = np.concatenate([a.colour[rows], b.colour[rows]], axis=1)
            # Stable on the negated weights: equal weights keep a's sample first, as the
            # streaming add (strictly better replaces) would.
            best = np.argsort(-weight, axis=1, kind="stable")[:, :k]
            out.weight[rows] = np.take_along_axis(weight, best, axis=1)
            out.colour[rows] = np.take_along_axis(colour, best[:, :, None], axis=1)
        out.views = a.views + b.views
        out.used = a.used + b.used
        return out

    def reduce(self) -> np.ndarray:
        out = np.zeros((len(self.views), 3), np.float32)
        seen = np.flatnonzero(self.views > 0)  # unseen points stay black
        for start in range(0, len(seen), _CHUNK):
            rows = seen[start:start + _CHUNK]
            out[rows] = _robust_mean(self.weight[rows], self.colour[rows])
        return out


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Lower weighted median along axis 1; rows without weight give ``values``' largest."""
    order = np.argsort(values, axis=1, kind="stable")
    v = np.take_along_axis(values, order, axis=1)
    cw = np.cumsum(np.take_along_axis(weights, order, axis=1), axis=1)
    k = np.minimum((cw < 0.5 * cw[:, -1:]).sum(axis=1), values.shape[1] - 1)
    return v[np.arange(len(v)), k]


def _robust_mean(weights: np.ndarray, colours16: np.ndarray) -> np.ndarray:
    """Weighted mean of the samples near the weighted median luminance (module docstring)."""
    colours = colours16.astype(np.float32) * np.float32(1.0 / 65535.0)
    valid = weights > 0
    lum = colours.mean(axis=2)
    median = _weighted_median(np.where(valid, lum, np.inf), weights)
    dev = np.where(valid, np.abs(lum - median[:, None]), np.inf)
    mad = _weighted_median(dev, weights)
    with np.errstate(invalid="ignore"):  # rows of unseen points hold inf
        tol = np.maximum(np.maximum(_MAD_SIGMAS * mad, _REL_FLOOR * median), _ABS_FLOOR)
        w = np.where(valid & (dev <= tol[:, None]), weights, 0.0).astype(np.float32)
    total = w.sum(axis=1)
    sums = np.einsum("nk,nkc->nc", w, colours)
    out = np.zeros_like(sums)
    np.divide(sums, total[:, None], out=out, where=total[:, None] > 0)
    return out


def point_colours(points: np.ndarray, normals: np.ndarray | None, views: Sequence[View],
                  image_loader: ImageLoader, *, max_views: int = DEFAULT_MAX_VIEWS,
                  tolerance: float = RANGE_TOLERANCE, progress: Progress | None = None,
                  scheduler: Scheduler | str | None = None) -> SurfaceColours:
    """Robust, view-weighted colours of surface points from a stream of images.

    Parameters
    ----------
    points : numpy.ndarray
        ``(N, 3)`` world positions on the surface.
    normals : numpy.ndarray or None
        ``(N, 3)`` surface normals (any length, either orientation; zero = unknown, taken as
        facing every view); ``None`` weights by range only.
    views : sequence of View
        The views to stream, in order.
    image_loader : callable
        ``image_loader(view)`` returns ``(image, ranges)``: ``(H, W, 3)`` linear RGB in [0, 1]
        and the ``(H, W)`` range map (NaN = unknown) of that view, or ``None`` to skip it.
        Called once per view; only one image is held at a time.
    max_views : int
        Best-weighted views kept per point for the robust average (1..255).
    tolerance : float
        Relative range agreement for visibility (default 2%).
    progress : callable, optional
        ``progress(done, len(views))`` as chunks of views finish.
    scheduler : Scheduler or str, optional
        Where the chunks of views run (:mod:`seacolour.scheduler`; default ``local``). Each
        chunk keeps its own reservoir of the best samples per point, merged in chunk order
        (a left fold), so the colours are bit for bit the same on every scheduler.

    Returns
    -------
    SurfaceColours
    """
    points = np.asarray(points, dtype=np.float64)
    max_views = check_int_between("max_views", max_views, 1, 255)
    culler = ViewCuller(points, tolerance)  # validates points
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float32)
        if normals.shape != points.shape:
            raise SeacolourError(f"normals must have the shape of points {points.shape}, "
                                 f"got {normals.shape}")
        length = np.linalg.norm(normals, axis=1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            normals = np.where(length > 0, normals / length, 0.0).astype(np.float32)
    views = list(views)
    if not views:
        return SurfaceColours(np.zeros((len(points), 3), np.float32),
                              np.zeros(len(points), np.int32), 0)
    jobs = [views[r.start:r.stop] for r in job_chunks(len(views), least=16)]
    # A left fold, as for the statistics: about one reservoir per worker alive at a time
    # (a 4-way tree held up to five, 84 bytes per point each).
    reservoir = Scheduler.of(scheduler).reduce(
        _colour_job, jobs, _Reservoir.merge,
        shared=(points, normals, image_loader, culler, max_views, tolerance),
        weights=[len(job) for job in jobs], progress=progress, split_every=None)
    return SurfaceColours(reservoir.reduce(), reservoir.views, reservoir.used)


def _colour_job(views: Sequence[View], points: np.ndarray, normals: np.ndarray | None,
                image_loader: ImageLoader, culler: ViewCuller, max_views: int,
                tolerance: float) -> _Reservoir:
    """The reservoir of one chunk of views (a job of :func:`point_colours`)."""
    reservoir = _Reservoir(len(points), max_views)
    for view, image, ranges, index, uv in visible_samples(views, image_loader, culler):
        ray = points[index] - view.centre
        dist = np.linalg.norm(ray, axis=1)
        clean = clean_footprint(np.asarray(ranges), uv, dist, tolerance)
        index, uv, ray, dist = index[clean], uv[clean], ray[clean], dist[clean]
        if len(index):
            weight = 1.0 / (dist * dist)
            if normals is not None:
                n = normals[index]
                cos = np.abs(np.einsum("ij,ij->i", ray, n)) / dist
                # A point without a normal counts as seen face-on.
                weight *= np.where(np.any(n != 0, axis=1), cos, 1.0)
            # A grazing view still counts as a view, but with a tiny positive weight
            # so that the reservoir keeps it only when nothing better exists.
            weight = np.maximum(weight, 1e-30).astype(np.float32)
            reservoir.add(index, sample_bilinear(image, uv), weight)
        reservoir.used += 1
    return reservoir


def vertex_colours(vertices: np.ndarray, faces: np.ndarray, views: Sequence[View],
                   image_loader: ImageLoader, *, max_views: int = DEFAULT_MAX_VIEWS,
                   tolerance: float = RANGE_TOLERANCE, progress: Progress | None = None,
                   scheduler: Scheduler | str | None = None) -> SurfaceColours:
    """Robust per-vertex colours of a mesh from a stream of images.

    The vertices are the surface points of :func:`point_colours`, weighted with their
    area-weighted vertex normals (:func:`vertex_normals`).

    Parameters
    ----------
    vertices : numpy.ndarray
        ``(V, 3)`` positions in the SfM world frame.
    faces : numpy.ndarray
        ``(F, 3)`` vertex indices.
    views, image_loader, max_views, tolerance, progress, scheduler
        As for :func:`point_colours`.

    Returns
    -------
    SurfaceColours
        One colour per vertex.
    """
    vertices, faces = check_mesh(vertices, faces)
    return point_colours(vertices, vertex_normals(vertices, faces), views, image_loader,
                         max_views=max_views, tolerance=tolerance, progress=progress,
                         scheduler=scheduler)


# --------------------------------------------------------------------------------------------
# Texture atlas
# --------------------------------------------------------------------------------------------

@dataclass(eq=False)
class Atlas:
    """A UV-unwrapped copy of a mesh and the texels of its texture.

    Attributes
    ----------
    vertices : numpy.ndarray
        ``(V', 3)`` float64 positions (mesh vertices split along chart seams).
    faces : numpy.ndarray
        ``(F, 3)`` int64 indices into ``vertices``, in the order of the input faces.
    source : numpy.ndarray
        ``(V',)`` int64 index of the input vertex each atlas vertex copies.
    uv : numpy.ndarray
        ``(V', 2)`` float64 texture coordinates in texels: ``x`` to the right, ``y`` down
        from the top-left corner of the texture (texel ``[i, j]`` has its centre at
        ``(j + 0.5, i + 0.5)``).
    width, height : int
        Texture size in texels.
    texel_face : numpy.ndarray
        ``(height, width)`` int32 face whose UV triangle holds each texel centre, -1 outside
        the charts.
    texel_bary : numpy.ndarray
        ``(height, width, 3)`` float32 barycentric coordinates of the texel centres.
    """

    vertices: np.ndarray = field(repr=False)
    faces: np.ndarray = field(repr=False)
    source: np.ndarray = field(repr=False)
    uv: np.ndarray = field(repr=False)
    width: int = 0
    height: int = 0
    texel_face: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.int32),
                                   repr=False)
    texel_bary: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 3), np.float32),
                                   repr=False)

    @property
    def texcoords(self) -> np.ndarray:
        """``(V', 2)`` UVs in the OBJ/trimesh convention: [0, 1], ``v`` up from the bottom."""
        return np.column_stack([self.uv[:, 0] / self.width, 1.0 - self.uv[:, 1] / self.height])

    def texel_points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The texels inside the charts: flat indices, 3D points and barycentric normals.

        Returns
        -------
        flat : numpy.ndarray
            ``(T,)`` int64 indices into the flattened ``(height * width)`` texture.
        points : numpy.ndarray
            ``(T, 3)`` float64 positions on the mesh.
        face : numpy.ndarray
            ``(T,)`` int64 face of each texel.
        """
        flat = np.flatnonzero(self.texel_face.ravel() >= 0)
        face = self.texel_face.ravel()[flat].astype(np.int64)
        # Centres on an edge pass the rasteriser's test within a small epsilon: clip and
        # renormalise, so that every point lies on its face.
        bary = np.maximum(self.texel_bary.reshape(-1, 3)[flat].astype(np.float64), 0.0)
        bary /= bary.sum(axis=1, keepdims=True)
        corners = self.faces[face]
        points = sum(bary[:, k:k + 1] * self.vertices[corners[:, k]] for k in range(3))
        return flat, points, face


def build_atlas(vertices: np.ndarray, faces: np.ndarray, *, texels_per_unit: float
                ) -> Atlas:
    """UV-unwrap a mesh with xatlas and rasterise its texels.

    xatlas grows charts in time superlinear in their size (minutes for 10^5 faces of rough
    terrain in one piece), so the mesh is cut into spatial blocks of about 4000 faces, each
    unwrapped as its own sub-mesh with charts of at most about 1000 faces' area, and all
    charts are packed into one atlas (about half of it is covered by charts). Block borders
    become chart seams, which texturing does not mind. Measured: 140k faces of boulder field
    in ~10 s, a 2M-face smooth heightfield in ~7 s.

    Parameters
    ----------
    vertices : numpy.ndarray
        ``(V, 3)`` positions.
    faces : numpy.ndarray
        ``(F, 3)`` vertex indices.
    texels_per_unit : float
        Texture resolution: texels per unit of length on the surface.

    Returns
    -------
    Atlas
    """
    import xatlas

    vertices, faces = check_mesh(vertices, faces)
    if not texels_per_unit > 0 or not math.isfinite(texels_per_unit):
        raise SeacolourError(f"texels_per_unit must be positive, got {texels_per_unit!r}")
    area = surface_area(vertices, faces)
    if not area > 0:
        raise SeacolourError("faces: the mesh has zero surface area")
    centroid = vertices[faces].mean(axis=1)
    # Blocks on a grid over the two largest extents (survey meshes are 2.5D).
    extent = centroid.max(axis=0) - centroid.min(axis=0)
    axes = np.sort(np.argsort(extent)[-2:])
    n_blocks = max(1, int(math.ceil(math.sqrt(len(faces) / _ATLAS_BLOCK_FACES))))
    lo = centroid[:, axes].min(axis=0)
    span = np.maximum(extent[axes], 1e-12)
    ij = np.minimum(((centroid[:, axes] - lo) / span * n_blocks).astype(np.int64),
                    n_blocks - 1)
    key = ij[:, 0] * n_blocks + ij[:, 1]
    order = np.argsort(key, kind="stable")
    bounds = np.searchsorted(key[order], np.arange(n_blocks * n_blocks + 1))
    atlas = xatlas.Atlas()
    blocks: list[tuple[np.ndarray, np.ndarray]] = []
    for b in range(n_blocks * n_blocks):
        block_faces = order[bounds[b]:bounds[b + 1]]
        if not len(block_faces):
            continue
        used, local = np.unique(faces[block_faces], return_inverse=True)
        atlas.add_mesh(np.ascontiguousarray(vertices[used], dtype=np.float32),
                       np.ascontiguousarray(local.reshape(-1, 3), dtype=np.uint32))
        blocks.append((block_faces, used))
    chart_options = xatlas.ChartOptions()
    if len(faces) > _ATLAS_CHART_FACES:
        chart_options.max_chart_area = float(area * _ATLAS_CHART_FACES / len(faces))
    pack_options = xatlas.PackOptions()
    pack_options.padding = 1
    pack_options.bilinear = True
    pack_options.blockAlign = True
    pack_options.resolution = 0  # one atlas, sized by texels_per_unit
    pack_options.texels_per_unit = float(texels_per_unit)
    try:
        atlas.generate(chart_options, pack_options)
    except Exception as exc:
        raise SeacolourError(f"xatlas could not unwrap the mesh ({exc})") from None
    width, height = int(atlas.width), int(atlas.height)
    if atlas.atlas_count != 1 or width < 1 or height < 1:
        raise SeacolourError(f"xatlas produced {atlas.atlas_count} atlases of {width}x{height}; "
                             "expected one")
    out_faces = np.empty_like(faces)
    sources, uvs = [], []
    offset = 0
    for b, (block_faces, used) in enumerate(blocks):
        vmapping, indices, uv = atlas.get_mesh(b)
        # xatlas keeps the sub-mesh's face order, so row k is face block_faces[k].
        out_faces[block_faces] = indices.astype(np.int64).reshape(-1, 3) + offset
        sources.append(used[vmapping.astype(np.int64)])
        uvs.append(np.asarray(uv, dtype=np.float64))
        offset += len(vmapping)
    source = np.concatenate(sources)
    uv = np.concatenate(uvs) * [width, height]
    texel_face = np.full((height, width), -1, np.int32)
    texel_bary = np.zeros((height, width, 3), np.float32)
    rasterise_texels(uv, out_faces, texel_face, texel_bary)
    return Atlas(vertices[source], out_faces, source, uv, width, height, texel_face,
                 texel_bary)


def _fill_gutter(texture: np.ndarray, mask: np.ndarray, steps: int = _GUTTER) -> np.ndarray:
    """Extend the colours of ``mask`` texels into empty neighbours, ``steps`` texels deep."""
    import cv2

    texture = texture.copy()
    mask = mask.copy()
    for _ in range(steps):
        weight = mask.astype(np.float32)
        sums = cv2.boxFilter(texture * weight[..., None], -1, (3, 3), normalize=False,
                             borderType=cv2.BORDER_CONSTANT)
        count = cv2.boxFilter(weight, -1, (3, 3), normalize=False,
                              borderType=cv2.BORDER_CONSTANT)
        grow = ~mask & (count > 0)
        if not grow.any():
            break
        texture[grow] = sums[grow] / count[grow][:, None]
        mask |= grow
    return texture


def _encode_png(rgb8: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb8[..., ::-1]))
    if not ok:  # pragma: no cover - OpenCV always encodes uint8 RGB
        raise SeacolourError("could not encode the texture as PNG")
    return buf.tobytes()


def _obj_text(vertices: np.ndarray, texcoords: np.ndarray, faces: np.ndarray,
              mtl_name: str, note: str = "") -> bytes:
    """OBJ text: one UV per vertex, so face corners are ``v/vt`` with equal indices."""
    out = io.BytesIO()  # encoded chunk by chunk: no second full-size copy of the text
    out.write(f"# seacolour texture atlas model\n# {note}\nmtllib {mtl_name}\n".encode())
    step = 100_000
    for array, line in ((vertices, "v %.6f %.6f %.6f\n"), (texcoords, "vt %.7f %.7f\n")):
        for start in range(0, len(array), step):
            block = array[start:start + step]
            out.write(((line * len(block)) % tuple(block.ravel())).encode())
    out.write(b"usemtl seacolour\n")
    one = faces + 1
    for start in range(0, len(one), step):
        block = np.repeat(one[start:start + step], 2, axis=1)
        out.write((("f %d/%d %d/%d %d/%d\n" * len(block)) % tuple(block.ravel())).encode())
    return out.getvalue()


def _ply_bytes(vertices: np.ndarray, faces: np.ndarray, colours: np.ndarray,
               note: str) -> bytes:
    """Binary PLY with uint8 vertex colours and ``note`` as a header comment."""
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, vertex_colors=colours, process=False)
    buf = io.BytesIO()
    mesh.export(buf, file_type="ply", encoding="binary")
    data = buf.getvalue()
    # The header is ASCII; a comment may follow the format line.
    cut = data.index(b"\n", data.index(b"format ")) + 1
    return data[:cut] + f"comment {note}\n".encode("ascii") + data[cut:]


def _mtl_text(texture_name: str) -> bytes:
    return ("# seacolour texture atlas material\n"
            "newmtl seacolour\n"
            "Ka 1.000 1.000 1.000\n"
            "Kd 1.000 1.000 1.000\n"
            "Ks 0.000 0.000 0.000\n"
            "d 1.0\n"
            "illum 1\n"
            f"map_Kd {texture_name}\n").encode()


def _glb_bytes(atlas: Atlas, texture8: np.ndarray) -> bytes:
    import trimesh
    from PIL import Image  # pillow comes with matplotlib and trimesh's texture support

    material = trimesh.visual.material.PBRMaterial(
        baseColorTexture=Image.fromarray(texture8), metallicFactor=0.0, roughnessFactor=1.0,
        doubleSided=True)
    visual = trimesh.visual.TextureVisuals(uv=atlas.texcoords, material=material)
    mesh = trimesh.Trimesh(atlas.vertices, atlas.faces, visual=visual, process=False)
    return mesh.export(file_type="glb")


# --------------------------------------------------------------------------------------------
# File orchestration
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class TextureResult:
    """What :func:`texture_model` wrote.

    Attributes
    ----------
    path : Path
        The model file (``out``).
    files : tuple of Path
        Every file written (the model, and for ``.obj`` its ``.mtl`` and texture PNG).
    kind : str
        ``"vertex"`` (PLY vertex colours) or ``"atlas"`` (textured OBJ/GLB).
    points : int
        Surface points coloured: vertices, or texels inside the atlas charts.
    unseen : int
        Of those, points no image saw (coloured black).
    images : int
        Images projected.
    texture_size : tuple of int or None
        ``(width, height)`` of the atlas texture.
    """

    path: Path
    files: tuple[Path, ...]
    kind: str
    points: int
    unseen: int
    images: int
    texture_size: tuple[int, int] | None = None


def _output_files(out: Path) -> list[Path]:
    suffix = out.suffix.lower()
    if suffix not in SUFFIXES:
        raise SeacolourError(f"{out}: unsupported model format {out.suffix!r} "
                             f"(supported: {', '.join(SUFFIXES)})")
    if suffix == ".obj":
        return [out, out.with_suffix(".mtl"), out.with_name(f"{out.stem}_texture.png")]
    return [out]



def _texels_per_unit(views: Sequence[View], loader_ranges: Callable[[View], np.ndarray],
                     area: float, texture_size: int | None) -> float:
    """Texel density: the images' ground sampling distance, capped by the texture size."""
    side = MAX_TEXTURE_SIZE if texture_size is None else texture_size
    cap = math.sqrt(_ATLAS_FILL * side * side / area)
    if texture_size is not None:
        return cap
    # A few range maps give the typical pixel footprint: median range over focal length.
    step = max(1, len(views) // 8)
    footprints = []
    for view in list(views)[::step][:8]:
        ranges = loader_ranges(view)
        with np.errstate(invalid="ignore"):
            known = ranges[np.isfinite(ranges) & (ranges > 0)]
        if known.size:
            footprints.append(float(np.median(known)) / float(view.camera.params[0]))
    if not footprints:
        return cap
    return min(1.0 / float(np.median(footprints)), cap)


def _require_seen(colours: SurfaceColours, image_set: SurveyImages, mesh: Path) -> None:
    """A model no image saw would be all black: refuse it rather than write it."""
    if len(colours) and colours.unseen == len(colours):
        raise SurveyError(f"{image_set.images_dir}: none of the {colours.images} images sees "
                          f"any point of {mesh} (do the range maps and poses belong to this "
                          "mesh?); nothing written")


def texture_model(survey: str | os.PathLike, images_dir: str | os.PathLike,
                  out: str | os.PathLike, *, mesh: str | os.PathLike | None = None,
                  max_views: int = DEFAULT_MAX_VIEWS, texture_size: int | None = None,
                  options: ImageOptions | None = None, progress: Progress | None = None,
                  scheduler: Scheduler | str | None = None, workers: int | None = None,
                  strict: bool = False, overwrite: bool = False) -> TextureResult:
    """Texture the survey mesh with an image set, and say what was written.

    :func:`texture_survey` is the same, returning the model's path only. The number of
    points no image saw is also recorded in the PLY header (``comment seacolour ...``) and
    the OBJ's first lines.

    Parameters
    ----------
    survey : path-like
        The survey folder: poses from ``sfm/``, range maps from ``ranges/`` (visibility) and
        the mesh ``mesh.ply``/``mesh.obj`` unless ``mesh`` is given.
    images_dir : path-like
        The image set, ``<stem>.png|.tif|.tiff|.jpg|.jpeg`` per view (the survey's
        ``images/`` or a correction's output); views without an image or range map are
        skipped.
    out : path-like
        The model to write: ``.ply`` (vertex colours), ``.obj`` (with ``.mtl`` and
        ``<stem>_texture.png``) or ``.glb`` (texture atlas).
    mesh : path-like, optional
        A mesh in the SfM world frame to texture instead of the survey's.
    max_views : int
        Best-weighted views kept per surface point for the robust average.
    texture_size : int, optional
        Atlas models: the texture's approximate side in texels. By default the images'
        ground sampling distance decides, capped at 2048.
    options : ImageOptions, optional
        How to read the images (the raw set may need a bit depth or Bayer pattern).
    progress : callable, optional
        ``progress(done, total)`` in images.
    scheduler : Scheduler or str, optional
        Where the chunks of images run (:mod:`seacolour.scheduler`; default ``local``).
    workers : int, optional
        Local workers.
    strict : bool
        Raise on an unreadable image or range map instead of skipping its view with a
        warning (``TextureResult.images`` counts the views used).
    overwrite : bool
        Replace existing output files.

    Returns
    -------
    TextureResult

    Raises
    ------
    SurveyError
        No SfM model, no mesh or one of zero area, a missing or empty ``images_dir``, no range
        maps, an image or range map whose size does not match its camera, or no point of the
        mesh seen by any image; the message names the path.
    ValueError
        An unsupported suffix, bad parameters, or an output file that exists (without
        ``overwrite``).
    """
    out = Path(out)
    files = _output_files(out)
    max_views = check_int_between("max_views", max_views, 1, 255)
    if texture_size is not None and (isinstance(texture_size, bool)
                                     or not isinstance(texture_size, (int, np.integer))
                                     or not 16 <= texture_size <= 16384):
        raise SeacolourError(f"texture_size must be an integer from 16 to 16384, "
                             f"got {texture_size!r}")
    check_new_files(files, overwrite)
    scheduler = Scheduler.of(scheduler, workers)
    image_set = SurveyImages.open(survey, images_dir, options, strict)
    views = image_set.views
    mesh_path = Path(mesh) if mesh is not None else image_set.survey.mesh
    if mesh_path is None:
        raise SurveyError(f"{image_set.survey.root}: no mesh.ply or mesh.obj; pass a mesh "
                          "to texture")
    # Never over the survey's inputs (its mesh.ply above all), the images or the mesh read.
    check_output_folder(out.parent)
    check_outputs(files, image_set.survey, inputs=[images_dir, mesh_path],
                  what="a textured model")
    # One job per output folder; the outputs checked again under the lock (another job
    # may have written them since).
    with output_lock(out.parent, "texture"):
        check_new_files(files, overwrite)
        vertices, faces = read_mesh(mesh_path)
        area = surface_area(vertices, faces)
        if not area > 0:
            raise SurveyError(f"{mesh_path}: mesh has zero surface area")

        if out.suffix.lower() == ".ply":
            colours = vertex_colours(vertices, faces, views, image_set, max_views=max_views,
                                     progress=progress, scheduler=scheduler)
            _require_seen(colours, image_set, mesh_path)
            note = (f"seacolour texture: {colours.unseen} of {len(colours)} vertices seen by no "
                    f"image (black); {colours.images} images")
            write_bytes_atomic(out, _ply_bytes(vertices, faces, colours.to_uint8(), note))
            return TextureResult(out, (out,), "vertex", len(colours), colours.unseen,
                                 colours.images)

        density = _texels_per_unit(views, image_set.load_ranges, area, texture_size)
        try:
            atlas = build_atlas(vertices, faces, texels_per_unit=density)
        except ValueError as exc:
            raise SurveyError(f"{mesh_path}: {exc}") from None
        flat, points, face = atlas.texel_points()
        normals = vertex_normals(vertices, faces)
        bary = atlas.texel_bary.reshape(-1, 3)[flat]
        corners = atlas.source[atlas.faces[face]]
        texel_normals = sum(bary[:, k:k + 1] * normals[corners[:, k]] for k in range(3))
        colours = point_colours(points, texel_normals, views, image_set, max_views=max_views,
                                progress=progress, scheduler=scheduler)
        _require_seen(colours, image_set, mesh_path)
        texture = np.zeros((atlas.height * atlas.width, 3), np.float32)
        texture[flat] = colours.colours
        mask = np.zeros(atlas.height * atlas.width, bool)
        mask[flat] = True
        texture = _fill_gutter(texture.reshape(atlas.height, atlas.width, 3),
                               mask.reshape(atlas.height, atlas.width))
        texture8 = np.round(np.clip(texture, 0.0, 1.0) * 255.0).astype(np.uint8)
        if out.suffix.lower() == ".obj":
            obj, mtl, png = files
            write_bytes_atomic(png, _encode_png(texture8))
            write_bytes_atomic(mtl, _mtl_text(png.name))
            note = (f"seacolour texture: {colours.unseen} of {len(colours)} texels seen by no "
                    f"image (black); {colours.images} images")
            write_bytes_atomic(obj, _obj_text(atlas.vertices, atlas.texcoords, atlas.faces,
                                              mtl.name, note))
        else:
            write_bytes_atomic(out, _glb_bytes(atlas, texture8))
        return TextureResult(out, tuple(files), "atlas", len(colours), colours.unseen,
                             colours.images, (atlas.width, atlas.height))


def texture_survey(survey: str | os.PathLike, images_dir: str | os.PathLike,
                   out: str | os.PathLike, *, mesh: str | os.PathLike | None = None,
                   max_views: int = DEFAULT_MAX_VIEWS, texture_size: int | None = None,
                   options: ImageOptions | None = None, progress: Progress | None = None,
                   scheduler: Scheduler | str | None = None, workers: int | None = None,
                   strict: bool = False, overwrite: bool = False) -> Path:
    """Texture the survey mesh with an image set (the ``texture`` stage).

    Parameters and errors are those of :func:`texture_model`, which does the work and also
    reports the points no image saw.

    Returns
    -------
    pathlib.Path
        The model file (``out``).
    """
    return texture_model(survey, images_dir, out, mesh=mesh, max_views=max_views,
                         texture_size=texture_size, options=options, progress=progress,
                         scheduler=scheduler, workers=workers, strict=strict,
                         overwrite=overwrite).path
