"""Tests of the model file (seacolour.model)."""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np
import pytest
from numpy.testing import assert_array_equal

import seacolour
from seacolour.correct import correct_image, correction_params
from seacolour.model import FORMAT, VERSION, load_model, save_model
from seacolour.stats import SurveyStats, accumulate

EDGES = np.linspace(1.5, 3.5, 17)


@pytest.fixture(scope="module")
def stats():
    rng = np.random.default_rng(30)
    h, w = 6, 10
    s = SurveyStats.empty(h, w, EDGES, grid=2)
    for i in range(150):
        d = np.clip(rng.uniform(1.7, 3.3) + rng.normal(0, 0.2, (h, w)), 1.5, 3.5)
        albedo = rng.uniform(0.7, 1.3, (h, w, 1))
        image = 0.8 * albedo * np.exp(-np.array([1.0, 0.7, 0.5]) * d[..., None]) + 0.02
        accumulate(s, image.astype(np.float32), None if i % 10 == 0 else d.astype(np.float32))
    return s


def _read_header(path):
    with np.load(path, allow_pickle=False) as npz:
        return json.loads(str(npz["header"][()])), sorted(npz.files)


@pytest.mark.parametrize("mode", ["greyworld", "pixel", "attenuation"])
def test_round_trip(tmp_path, stats, mode):
    params = correction_params(stats, mode, target_mean=0.45, target_std=0.12,
                               fit_options={"min_count": 20} if mode == "attenuation" else None)
    path = save_model(tmp_path / "model.npz", params,
                      survey={"path": "/data/reef", "images": 150})
    assert path == tmp_path / "model.npz"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.npz"]  # no temporaries left
    loaded = load_model(path, expect_size=(6, 10))
    assert loaded.mode == mode
    assert (loaded.target_mean, loaded.target_std) == (0.45, 0.12)
    assert (loaded.height, loaded.width, loaded.grid) == (6, 10, params.grid)
    assert loaded.survey == {"path": "/data/reef", "images": 150}
    assert loaded.samples == params.samples
    for name in ("global_mean", "global_std", "pixel_mean", "pixel_std"):
        assert_array_equal(getattr(loaded, name), getattr(params, name))
    if mode == "attenuation":
        for name in ("a_star", "b", "c", "sigma_r", "r2", "reason", "samples"):
            assert_array_equal(getattr(loaded.fit, name), getattr(params.fit, name))
        for name in ("a_star", "b", "c", "sigma_r", "reason"):
            assert_array_equal(getattr(loaded, name), getattr(params, name))
        assert_array_equal(loaded.edges, EDGES)
        assert loaded.diagnostics == params.diagnostics
        assert loaded.fit.options == params.fit.options
    else:
        assert loaded.fit is None
    image = np.random.default_rng(31).uniform(0, 0.5, (6, 10, 3)).astype(np.float32)
    ranges = np.full((6, 10), 2.2, np.float32)
    assert_array_equal(correct_image(image, ranges, loaded), correct_image(image, ranges, params))

    header, files = _read_header(path)
    assert header["format"] == FORMAT == "seacolour-model" and header["version"] == VERSION
    assert header["package_version"] == seacolour.__version__
    assert header["image_size"] == {"height": 6, "width": 10}
    assert header["target"] == {"mean": 0.45, "std": 0.12, "natural": False}
    assert set(header["arrays"]) == set(files) - {"header"}
    if mode == "attenuation":
        assert header["bin_edges"] == EDGES.tolist() and header["grid"] == 2
        assert header["fit"]["diagnostics"] == params.diagnostics
        assert header["samples"]["images"] == 150 and header["samples"]["images_with_range"] == 135


def test_survey_defaults_to_the_params_own(tmp_path, stats):
    params = correction_params(stats, "pixel", survey={"name": "boulders"})
    loaded = load_model(save_model(tmp_path / "m.npz", params))
    assert loaded.survey == {"name": "boulders"}


def test_survey_must_be_json(tmp_path, stats):
    params = correction_params(stats, "pixel")
    with pytest.raises(ValueError, match="survey must be JSON-serialisable"):
        save_model(tmp_path / "m.npz", params, survey={"when": object()})
    with pytest.raises(ValueError, match="survey must be a dict"):
        save_model(tmp_path / "m.npz", params, survey=["a"])
    with pytest.raises(ValueError, match="model must be a CorrectionParams"):
        save_model(tmp_path / "m.npz", {"mode": "pixel"})
    assert not list(tmp_path.iterdir())


def test_expect_size_mismatch(tmp_path, stats):
    path = save_model(tmp_path / "m.npz", correction_params(stats, "pixel"))
    with pytest.raises(ValueError, match=r"m\.npz.*for 10x6 images \(width x height\).*"
                                         r"these images are 1360x1024"):
        load_model(path, expect_size=(1024, 1360))
    with pytest.raises(ValueError, match="expect_size"):
        load_model(path, expect_size="big")


def _rewrite(src, dst, edit_header=None, drop=(), replace=None):
    with np.load(src, allow_pickle=False) as npz:
        entries = {name: npz[name] for name in npz.files}
    header = json.loads(str(entries.pop("header")[()]))
    if edit_header:
        edit_header(header)
    for name in drop:
        entries.pop(name)
    entries.update(replace or {})
    buf = io.BytesIO()
    np.savez(buf, header=np.array(json.dumps(header)), **entries)
    dst.write_bytes(buf.getvalue())
    return dst


def test_unknown_version_and_format(tmp_path, stats):
    path = save_model(tmp_path / "m.npz", correction_params(stats, "pixel"))
    future = _rewrite(path, tmp_path / "future.npz",
                      edit_header=lambda h: h.update(version=7))
    with pytest.raises(ValueError, match=r"future\.npz: unsupported model file version 7"):
        load_model(future)
    other = _rewrite(path, tmp_path / "other.npz",
                     edit_header=lambda h: h.update(format="something-else"))
    with pytest.raises(ValueError, match=r"other\.npz: not a seacolour model file.*"
                                         "something-else"):
        load_model(other)


@pytest.mark.parametrize("damage", ["garbage", "truncated", "no_header", "bad_json",
                                    "missing_array", "wrong_shape", "nan", "plain_npy"])
def test_corrupt_files(tmp_path, stats, damage):
    params = correction_params(stats, "attenuation", fit_options={"min_count": 20})
    path = save_model(tmp_path / "m.npz", params)
    bad = tmp_path / "bad.npz"
    if damage == "garbage":
        bad.write_bytes(b"not a zip file at all")
    elif damage == "truncated":
        bad.write_bytes(path.read_bytes()[:500])
    elif damage == "no_header":
        with np.load(path) as npz:
            np.savez(bad, **{k: npz[k] for k in npz.files if k != "header"})
    elif damage == "bad_json":
        with zipfile.ZipFile(path) as zin, zipfile.ZipFile(bad, "w") as zout:
            for item in zin.infolist():
                data = zin.read(item)
                if item.filename == "header.npy":
                    buf = io.BytesIO()
                    np.save(buf, np.array("{not json"))
                    data = buf.getvalue()
                zout.writestr(item, data)
    elif damage == "missing_array":
        _rewrite(path, bad, drop=["a_star"])
    elif damage == "wrong_shape":
        _rewrite(path, bad, replace={"pixel_mean": np.zeros((2, 2, 3), np.float32)},
                 edit_header=lambda h: h["arrays"].update(
                     pixel_mean={"shape": [2, 2, 3], "dtype": "float32"}))
    elif damage == "nan":
        b = params.fit.b.copy()
        b[0, 0, 0] = np.nan
        _rewrite(path, bad, replace={"b": b})
    else:
        with open(bad, "wb") as fh:
            np.save(fh, np.zeros(3))
    with pytest.raises(ValueError, match=r"bad\.npz.*corrupt or unreadable model file"):
        load_model(bad)


def test_missing_file(tmp_path):
    with pytest.raises(ValueError, match=r"nope\.npz: no such model file"):
        load_model(tmp_path / "nope.npz")
