"""Photo-textured models: vertex colours, texture atlases and the texture stage."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from seacolour.evaluate import visible_points
from seacolour.geometry import RayCaster, ViewCuller, cast_view, vertex_normals
from seacolour.sfm import Camera, View, read_mesh, write_colmap_text, write_ply
from seacolour.survey import SurveyError, write_image, write_range
from seacolour.texture import (
    SurfaceColours,
    build_atlas,
    point_colours,
    texture_model,
    texture_survey,
    vertex_colours,
)

DOWN = Rotation.from_euler("x", 180, degrees=True).as_matrix()  # camera +z = world -z
CAMERA = Camera("PINHOLE", 64, 48, (50.0, 50.0, 32.0, 24.0))


def _grid(half: float, n: int, z: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    g = np.linspace(-half, half, n)
    xx, yy = np.meshgrid(g, g)
    vertices = np.column_stack([xx.ravel(), yy.ravel(), np.full(n * n, z)])
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = (idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(),
                  idx[1:, 1:].ravel())
    return vertices, np.concatenate([np.column_stack([a, b, c]), np.column_stack([b, d, c])])


def _down(name: str, centre, camera: Camera = CAMERA) -> View:
    return View(name, camera, DOWN, -DOWN @ np.asarray(centre, float))


def _look_at(name: str, centre, target, camera: Camera = CAMERA) -> View:
    centre = np.asarray(centre, float)
    forward = np.asarray(target, float) - centre
    forward /= np.linalg.norm(forward)
    right = np.cross([0.0, -1.0, 0.0], forward)  # image "down" is world -y, as for _down
    right /= np.linalg.norm(right)
    rotation = np.stack([right, np.cross(forward, right), forward])
    return View(name, camera, rotation, -rotation @ centre)


def _albedo(points: np.ndarray) -> np.ndarray:
    """A linear RGB albedo in [0.1, 0.9] on |x|, |y| <= 2: bilinear sampling reproduces it."""
    x, y = points[..., 0], points[..., 1]
    return np.stack([0.5 + 0.1 * x + 0.05 * y, 0.4 - 0.08 * x + 0.1 * y,
                     0.6 + 0.05 * x - 0.05 * y], axis=-1)


class PlaneScene:
    """A 4 x 4 m plane with a linear albedo, seen by five cameras at 1.8-3 m."""

    def __init__(self) -> None:
        self.vertices, self.faces = _grid(2.0, 21)
        self.views = [_down("a.png", (0.0, 0.0, 2.0)), _down("b.png", (0.4, -0.3, 2.6)),
                      _down("c.png", (-0.3, 0.4, 3.0)), _down("d.png", (0.2, 0.3, 1.8)),
                      _look_at("e.png", (1.5, 0.0, 2.2), (0.0, 0.0, 0.0))]
        caster = RayCaster(self.vertices, self.faces)
        self.ranges, self.albedo = [], []
        for view in self.views:
            ranges, _ = cast_view(view, caster)
            hits = view.centre + np.nan_to_num(ranges)[..., None] * view.world_rays()
            self.ranges.append(ranges)
            self.albedo.append(np.where(np.isfinite(ranges)[..., None], _albedo(hits), 0.0))

    def loader(self, images):
        table = {view.name: (image, ranges) for view, image, ranges
                 in zip(self.views, images, self.ranges, strict=True)}
        return lambda view: table[view.name]

    def write(self, root, images=None):
        """The scene as a survey folder (16-bit PNG images, TIFF ranges, COLMAP text, PLY)."""
        images = self.albedo if images is None else images
        write_ply(root / "mesh.ply", self.vertices, self.faces)
        write_colmap_text(root / "sfm", self.views)
        for view, image, ranges in zip(self.views, images, self.ranges, strict=True):
            write_image(root / "images" / f"{view.stem}.png", image)
            write_range(root / "ranges" / f"{view.stem}.tif", ranges)
        return root


@pytest.fixture(scope="module")
def plane():
    return PlaneScene()


@pytest.fixture(scope="module")
def plane_survey(plane, tmp_path_factory):
    return plane.write(tmp_path_factory.mktemp("plane") / "survey")


# --- vertex colours --------------------------------------------------------------------------

def test_vertex_colours_of_a_textured_plane_equal_its_albedo(plane):
    calls = []
    colours = vertex_colours(plane.vertices, plane.faces, plane.views,
                             plane.loader(plane.albedo), progress=lambda d, t: calls.append(d))
    assert isinstance(colours, SurfaceColours) and len(colours) == len(plane.vertices)
    assert calls[-1] == 5 and colours.images == 5  # progress in views, per chunk of views
    seen = colours.views > 0
    assert 50 < seen.sum() < len(seen)  # the plane's rim is outside every view
    # Exact up to 16-bit quantisation, and the perspective of the oblique view.
    np.testing.assert_allclose(colours.colours[seen], _albedo(plane.vertices[seen]), atol=5e-3)
    assert np.abs(colours.colours[seen] - _albedo(plane.vertices[seen])).mean() < 5e-4
    # Unseen vertices are black and counted.
    assert colours.unseen == int((~seen).sum())
    assert not colours.colours[~seen].any()
    assert colours.to_uint8().dtype == np.uint8
    np.testing.assert_array_equal(colours.to_uint8()[seen],
                                  np.round(colours.colours[seen] * 255).astype(np.uint8))


def test_an_outlier_image_is_rejected(plane):
    images = list(plane.albedo)
    images[1] = np.ones_like(images[1])  # a saturated frame (a fish, a strobe reflection)
    colours = vertex_colours(plane.vertices, plane.faces, plane.views, plane.loader(images))
    index, _ = visible_points(plane.vertices, plane.views[1], plane.ranges[1])
    many = np.zeros(len(plane.vertices), bool)
    many[index] = True
    many &= colours.views >= 4
    assert many.sum() > 20
    np.testing.assert_allclose(colours.colours[many], _albedo(plane.vertices[many]), atol=2e-3)


def test_views_are_weighted_by_angle_and_range():
    vertices, faces = _grid(10.0, 3)
    caster = RayCaster(vertices, faces)
    views = [_down("near.png", (0.0, 0.0, 1.0)), _down("far.png", (0.0, 0.0, 2.0)),
             _look_at("oblique.png", (1.0, 0.0, 1.0), (0.0, 0.0, 0.0))]
    ranges = {v.name: cast_view(v, caster)[0] for v in views}
    point = np.zeros((1, 3))
    normal = np.array([[0.0, 0.0, -3.0]])  # any length, either orientation

    def run(values):
        table = {v.name: (np.full((48, 64, 3), value), ranges[v.name])
                 for v, value in zip(views, values, strict=True)}
        return point_colours(point, normal, views, lambda v: table[v.name])

    # Agreeing samples (within 10%): the weighted mean with w = |cos| / d^2.
    values = [0.50, 0.52, 0.51]
    weights = np.array([1.0, 1.0 / 4.0, (1.0 / np.sqrt(2.0)) / 2.0])
    result = run(values)
    np.testing.assert_array_equal(result.views, [3])
    np.testing.assert_allclose(result.colours[0], np.full(3, weights @ values / weights.sum()),
                               atol=2e-5)
    # Disagreeing samples: the robust centre is the best view's, the others are rejected.
    np.testing.assert_allclose(run([0.2, 0.8, 0.5]).colours[0], 0.2, atol=2e-5)
    # max_views=1 keeps only the best-weighted view.
    table = {v.name: (np.full((48, 64, 3), value), ranges[v.name])
             for v, value in zip(views, [0.3, 0.31, 0.32], strict=True)}
    one = point_colours(point, normal, views, lambda v: table[v.name], max_views=1)
    np.testing.assert_allclose(one.colours[0], 0.3, atol=2e-5)
    np.testing.assert_array_equal(one.views, [3])


def test_occluded_vertices_get_no_colour_from_views_that_cannot_see_them():
    floor_v, floor_f = _grid(2.0, 41)
    plate_v, plate_f = _grid(0.3, 2, z=1.0)
    vertices = np.concatenate([floor_v, plate_v])
    faces = np.concatenate([floor_f, plate_f + len(floor_v)])
    above = _down("above.png", (0.0, 0.0, 3.0))
    # Low and to the side: it sees the floor under the plate.
    side = _look_at("side.png", (2.5, 0.0, 1.2), (0.0, 0.0, 0.0))
    caster = RayCaster(vertices, faces)
    table = {above.name: (np.full((48, 64, 3), 0.2), cast_view(above, caster)[0]),
             side.name: (np.full((48, 64, 3), 0.7), cast_view(side, caster)[0])}
    colours = vertex_colours(vertices, faces, [above, side], lambda v: table[v.name])
    under = (np.abs(vertices[:, 0]) < 0.28) & (np.abs(vertices[:, 1]) < 0.28) \
        & (vertices[:, 2] == 0)
    assert under.sum() > 20
    assert colours.views[under].max() <= 1
    hidden_from_above, _ = visible_points(vertices, above, table[above.name][1])
    assert not under[hidden_from_above].any()
    seen = under & (colours.views == 1)
    assert seen.sum() > 5  # the side camera does see some of them ...
    np.testing.assert_allclose(colours.colours[seen], 0.7, atol=1e-4)  # ... and only it
    assert not colours.colours[under & (colours.views == 0)].any()
    plate = np.arange(len(floor_v), len(vertices))
    np.testing.assert_allclose(colours.colours[plate][colours.views[plate] == 1], 0.2,
                               atol=1e-4)


def test_vertex_normals_are_unit_and_area_weighted():
    vertices, faces = _grid(1.0, 5)
    normals = vertex_normals(vertices, faces)
    np.testing.assert_allclose(np.abs(normals), np.tile([0, 0, 1.0], (25, 1)), atol=1e-6)
    lonely = vertex_normals(np.concatenate([vertices, [[5.0, 5, 5]]]), faces)
    assert not lonely[-1].any()


def test_culling_gives_exactly_the_visible_points(sim_survey):
    from seacolour.survey.images import SurveyImages

    images = SurveyImages.open(sim_survey.survey, sim_survey.survey / "images")
    vertices, _ = read_mesh(sim_survey.survey / "mesh.ply")
    culler = ViewCuller(vertices)
    assert culler.n_tiles > 10
    skipped = 0
    for view in images.views:
        ranges = images.load_ranges(view)
        expected, uv = visible_points(vertices, view, ranges)
        index, uv2 = culler.visible(view, ranges)
        np.testing.assert_array_equal(index, expected)
        np.testing.assert_array_equal(uv2, uv)
        skipped += len(vertices) - len(culler.candidates(view, ranges))
    assert skipped > 0.5 * len(vertices) * len(images.views)  # culling does cull


def test_point_colours_validate(plane):
    with pytest.raises(ValueError, match="max_views must be an integer from 1 to 255"):
        point_colours(plane.vertices, None, plane.views, plane.loader(plane.albedo),
                      max_views=0)
    with pytest.raises(ValueError, match="normals must have the shape of points"):
        point_colours(plane.vertices, np.zeros((3, 3)), plane.views,
                      plane.loader(plane.albedo))
    with pytest.raises(ValueError, match=r"image of a.png must have shape \(48, 64, 3\)"):
        point_colours(plane.vertices, None, plane.views[:1],
                      lambda v: (np.zeros((4, 4, 3)), plane.ranges[0]))
    skipped = point_colours(plane.vertices, None, plane.views, lambda v: None)
    assert skipped.images == 0 and skipped.unseen == len(plane.vertices)


# --- texture atlas ---------------------------------------------------------------------------

def test_atlas_keeps_the_geometry_and_covers_every_face(plane):
    atlas = build_atlas(plane.vertices, plane.faces, texels_per_unit=40.0)
    np.testing.assert_array_equal(atlas.vertices[atlas.faces], plane.vertices[plane.faces])
    np.testing.assert_array_equal(atlas.vertices, plane.vertices[atlas.source])
    assert (atlas.uv >= 0).all() and (atlas.uv[:, 0] <= atlas.width).all() \
        and (atlas.uv[:, 1] <= atlas.height).all()
    flat, points, face = atlas.texel_points()
    # 16 m^2 at 40 texels per metre is about 25600 texels (xatlas scales charts a little).
    assert 0.6 * 25600 < len(flat) <= 25600 * 1.2
    assert set(np.unique(face)) == set(range(len(plane.faces)))
    assert np.abs(points[:, 2]).max() == 0 and np.abs(points[:, :2]).max() <= 2.0 + 1e-6
    with pytest.raises(ValueError, match="texels_per_unit must be positive"):
        build_atlas(plane.vertices, plane.faces, texels_per_unit=0.0)


def _texture_at(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Nearest texel of an OBJ-convention UV (v up from the bottom row)."""
    height, width = image.shape[:2]
    cols = np.clip((uv[:, 0] * width).astype(int), 0, width - 1)
    rows = np.clip(((1.0 - uv[:, 1]) * height).astype(int), 0, height - 1)
    return image[rows, cols, :3].astype(np.float64) / 255.0


@pytest.mark.parametrize("suffix", [".obj", ".glb"])
def test_atlas_models_round_trip(plane, plane_survey, tmp_path, suffix):
    import trimesh

    out = tmp_path / f"model{suffix}"
    result = texture_model(plane_survey, plane_survey / "images", out, texture_size=256)
    assert result.kind == "atlas" and result.path == out and result.images == 5
    if suffix == ".obj":
        assert result.files == (out, tmp_path / "model.mtl", tmp_path / "model_texture.png")
        assert "map_Kd model_texture.png" in (tmp_path / "model.mtl").read_text()
        assert f"# seacolour texture: {result.unseen} of {result.points} texels seen by no " \
            "image" in out.read_text()
    assert all(path.is_file() for path in result.files)
    assert 0 < result.unseen < result.points
    width, height = result.texture_size
    assert 150 < max(width, height) <= 300
    mesh = trimesh.load(out, force="mesh", process=False)
    material = mesh.visual.material
    image = getattr(material, "image", None) or getattr(material, "baseColorTexture", None)
    texture = np.asarray(image.convert("RGB"))
    assert texture.shape[:2] == (height, width) and texture.any()
    assert len(mesh.faces) == len(plane.faces)
    # The texel at each face's centroid UV holds the albedo of the face's centroid, for the
    # faces every corner of which is seen.
    seen = vertex_colours(plane.vertices, plane.faces, plane.views,
                          plane.loader(plane.albedo)).views > 0
    corners = mesh.faces
    source = cKDTree(plane.vertices).query(mesh.vertices)[1]
    full = seen[source[corners]].all(axis=1)
    assert full.sum() > 100
    centroid_uv = mesh.visual.uv[corners].mean(axis=1)[full]
    centroid = mesh.vertices[corners].mean(axis=1)[full]
    np.testing.assert_allclose(_texture_at(texture, centroid_uv), _albedo(centroid),
                               atol=0.012)


def test_ply_model_of_a_simulated_survey(sim_survey, tmp_path):
    import trimesh

    calls = []
    out = tmp_path / "raw.ply"
    result = texture_model(sim_survey.survey, sim_survey.survey / "images", out,
                           progress=lambda d, t: calls.append((d, t)))
    assert result.kind == "vertex" and result.files == (out,) and result.images == 24
    assert calls[-1] == (24, 24) and len(calls) == 2  # chunks of 16 views
    vertices, faces = read_mesh(sim_survey.survey / "mesh.ply")
    mesh = trimesh.load(out, process=False)
    assert len(mesh.vertices) == len(vertices) == result.points
    np.testing.assert_allclose(mesh.vertices, vertices, atol=1e-5)  # PLY stores float32
    colours = np.asarray(mesh.visual.vertex_colors)[:, :3]
    black = ~colours.any(axis=1)
    assert 0 < result.unseen <= black.sum() < len(vertices)
    assert colours[~black].mean() > 5
    header = out.read_bytes()[:400]
    assert (f"comment seacolour texture: {result.unseen} of {len(vertices)} vertices seen by "
            "no image").encode() in header
    # texture_survey is texture_model returning the path.
    again = tmp_path / "again.ply"
    assert texture_survey(sim_survey.survey, sim_survey.survey / "images", again) == again
    assert again.read_bytes() == out.read_bytes()


# --- files -----------------------------------------------------------------------------------

def test_refuses_to_overwrite(plane_survey, tmp_path):
    out = tmp_path / "model.ply"
    texture_survey(plane_survey, plane_survey / "images", out)
    with pytest.raises(ValueError, match=f"{out} exists; pass overwrite=True"):
        texture_survey(plane_survey, plane_survey / "images", out)
    texture_survey(plane_survey, plane_survey / "images", out, overwrite=True)
    # An atlas model refuses if any of its three files exists.
    (tmp_path / "atlas_texture.png").write_bytes(b"x")
    with pytest.raises(ValueError, match="atlas_texture.png exists"):
        texture_survey(plane_survey, plane_survey / "images", tmp_path / "atlas.obj")
    assert not (tmp_path / "atlas.obj").exists()


def test_errors_name_the_file(plane, plane_survey, tmp_path):
    images = plane_survey / "images"
    with pytest.raises(ValueError, match=r"model.stl: unsupported model format '.stl'"):
        texture_survey(plane_survey, images, tmp_path / "model.stl")
    with pytest.raises(SurveyError, match=f"^{tmp_path / 'nope'}: images folder does not"):
        texture_survey(plane_survey, tmp_path / "nope", tmp_path / "m.ply")
    small = tmp_path / "small"
    for view in plane.views:
        write_image(small / f"{view.stem}.png", np.zeros((10, 12, 3)))
    with pytest.raises(SurveyError, match=f"^{small / 'a.png'}: image is 12x10 but its "
                                          "camera is 64x48"):
        texture_survey(plane_survey, small, tmp_path / "m.ply")
    with pytest.raises(SurveyError, match=f"^{tmp_path / 'nomesh'}: no mesh.ply or mesh.obj"):
        bare = tmp_path / "nomesh"
        write_colmap_text(bare / "sfm", plane.views)
        for view, ranges in zip(plane.views, plane.ranges, strict=True):
            write_image(bare / "images" / f"{view.stem}.png", np.zeros((48, 64, 3)))
            write_range(bare / "ranges" / f"{view.stem}.tif", ranges)
        texture_survey(bare, bare / "images", tmp_path / "m.ply")
    assert not (tmp_path / "m.ply").exists()
    with pytest.raises(ValueError, match="texture_size must be an integer from 16"):
        texture_survey(plane_survey, images, tmp_path / "m.obj", texture_size=2)


def test_an_unreadable_image_is_skipped_unless_strict(sim_survey, tmp_path, caplog):
    import logging
    import shutil

    from seacolour.survey import UnreadableFileError

    copy = tmp_path / "s"
    shutil.copytree(sim_survey.survey, copy)
    bad = copy / "images" / "img_0010.png"
    bad.write_bytes(bad.read_bytes()[:300])
    with pytest.raises(UnreadableFileError, match=r"img_0010\.png: corrupt or truncated PNG"):
        texture_model(copy, copy / "images", tmp_path / "strict.ply", strict=True)
    assert not (tmp_path / "strict.ply").exists()
    with caplog.at_level(logging.WARNING, logger="seacolour.texture"):
        result = texture_model(copy, copy / "images", tmp_path / "m.ply")
    assert result.images == 23
    assert any("img_0010.png: corrupt or truncated PNG" in r.getMessage() for r in caplog.records)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 6), st.integers(0, 12), st.integers(0, 2**31 - 1))
def test_merged_reservoirs_keep_what_one_stream_keeps(k, split, seed):
    from seacolour.texture import _Reservoir

    rng = np.random.default_rng(seed)
    n, views = 5, 12
    # Distinct weights: which sample a tie keeps is a matter of arrival order.
    weights = rng.permutation(n * views).reshape(views, n).astype(np.float32) + 1
    samples = rng.uniform(0, 1, (views, n, 3))
    seen = rng.random((views, n)) < 0.7

    def stream(rows):
        reservoir = _Reservoir(n, k)
        for v in rows:
            index = np.flatnonzero(seen[v])
            reservoir.add(index, samples[v, index], weights[v, index])
        return reservoir

    whole = stream(range(views))
    merged = _Reservoir.merge(stream(range(split)), stream(range(split, views)))
    np.testing.assert_array_equal(merged.views, whole.views)
    for row in range(n):
        kept = sorted(zip(whole.weight[row], map(tuple, whole.colour[row]), strict=True))
        assert sorted(zip(merged.weight[row], map(tuple, merged.colour[row]),
                          strict=True)) == kept
