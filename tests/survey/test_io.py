"""Readers and writers of survey images and range maps: round trips and clear errors."""

from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile

from seacolour.survey.io import (
    ImageOptions,
    SurveyError,
    image_size,
    read_image,
    read_range,
    srgb_to_linear,
    write_bytes_atomic,
    write_float_tiff,
    write_image,
    write_range,
)


@pytest.fixture
def rgb() -> np.ndarray:
    rng = np.random.default_rng(1)
    return rng.uniform(0, 1, (12, 17, 3)).astype(np.float32)


@pytest.mark.parametrize(("fmt", "suffix", "tol"),
                         [("png16", ".png", 1 / 65535), ("tif16", ".tif", 1 / 65535)])
def test_lossless_round_trip(tmp_path, rgb, fmt, suffix, tol):
    path = write_image(tmp_path / f"a{suffix}", rgb, fmt)
    back = read_image(path)
    assert back.dtype == np.float32 and back.shape == rgb.shape
    np.testing.assert_allclose(back, rgb, atol=tol)


def test_jpeg_preview_round_trip(tmp_path):
    u, v = np.meshgrid(np.linspace(0.1, 0.9, 64), np.linspace(0.2, 0.8, 48))
    smooth = np.dstack([u, v, np.full_like(u, 0.5)]).astype(np.float32)
    # 8-bit files are read as sRGB by default: write the preview sRGB-encoded to round-trip
    back = read_image(write_image(tmp_path / "a.jpg", smooth, "jpg8", encoding="srgb"))
    assert np.abs(back - smooth).mean() < 0.01
    # a linear-valued JPEG round-trips when read as linear
    linear = write_image(tmp_path / "b.jpg", smooth, "jpg8", encoding="linear")
    back = read_image(linear, ImageOptions(srgb=False))
    assert np.abs(back - smooth).mean() < 0.01


def test_png_channel_order_is_rgb(tmp_path):
    bgr = np.zeros((4, 4, 3), np.uint16)
    bgr[..., 2] = 65535  # red in OpenCV's BGR order
    cv2.imwrite(str(tmp_path / "red.png"), bgr)
    image = read_image(tmp_path / "red.png")
    assert image[..., 0].min() == 1.0 and image[..., 1:].max() == 0.0


def test_8bit_normalisation(tmp_path):
    data = np.full((3, 3, 3), 51, np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), data)
    image = read_image(tmp_path / "a.png", ImageOptions(srgb=False))
    np.testing.assert_allclose(image, 0.2, atol=1e-7)
    # by default an 8-bit file is sRGB-encoded and linearised on read
    np.testing.assert_allclose(read_image(tmp_path / "a.png"),
                               srgb_to_linear(np.float32(0.2)), rtol=1e-6)


def test_12bit_data_in_16bit_container(tmp_path):
    data = np.full((3, 3, 3), 4095, np.uint16)
    data[0, 0] = 0
    tifffile.imwrite(tmp_path / "a.tif", data, photometric="rgb")
    image = read_image(tmp_path / "a.tif", ImageOptions(bit_depth=12))
    assert image.max() == 1.0 and image.min() == 0.0
    # the default 16-bit normalisation would make it four times darker... and be wrong
    np.testing.assert_allclose(read_image(tmp_path / "a.tif").max(), 4095 / 65535)


def test_value_above_bit_depth_is_an_error(tmp_path):
    tifffile.imwrite(tmp_path / "a.tif", np.full((3, 3, 3), 5000, np.uint16),
                     photometric="rgb")
    with pytest.raises(SurveyError, match=r"a\.tif.*does not fit --bit-depth 12"):
        read_image(tmp_path / "a.tif", ImageOptions(bit_depth=12))


def test_planar_rgb_tiff_reads_like_the_interleaved_one(tmp_path):
    data = np.arange(4 * 5 * 3, dtype=np.uint16).reshape(4, 5, 3) * 1000
    tifffile.imwrite(tmp_path / "contig.tif", data, photometric="rgb", planarconfig="contig")
    tifffile.imwrite(tmp_path / "planar.tif", np.moveaxis(data, -1, 0), photometric="rgb",
                     planarconfig="separate")
    planar = read_image(tmp_path / "planar.tif")
    assert planar.shape == (4, 5, 3)
    np.testing.assert_array_equal(planar, read_image(tmp_path / "contig.tif"))
    assert image_size(tmp_path / "planar.tif") == (5, 4)


def test_float_tiff_is_taken_as_is(tmp_path, rgb):
    write_float_tiff(tmp_path / "f.tif", rgb)
    np.testing.assert_array_equal(read_image(tmp_path / "f.tif"), rgb)
    write_float_tiff(tmp_path / "bad.tif", rgb * 3)
    with pytest.raises(SurveyError, match=r"bad\.tif.*\[0, 1\]"):
        read_image(tmp_path / "bad.tif")


def _mosaic(colour: tuple[float, float, float], pattern: str, shape=(16, 20)) -> np.ndarray:
    """A Bayer mosaic of a uniform colour, built from the pattern's letters."""
    raw = np.zeros(shape, np.uint16)
    value = {c: int(round(v * 65535)) for c, v in zip("RGB", colour, strict=True)}
    for k, letter in enumerate(pattern):
        raw[k // 2::2, k % 2::2] = value[letter]
    return raw


@pytest.mark.parametrize("pattern", ["RGGB", "BGGR", "GRBG", "GBRG"])
def test_bayer_demosaic_of_known_pattern(tmp_path, pattern):
    colour = (0.8, 0.4, 0.1)
    cv2.imwrite(str(tmp_path / "raw.png"), _mosaic(colour, pattern))
    image = read_image(tmp_path / "raw.png", ImageOptions(bayer=pattern))
    assert image.shape == (16, 20, 3)
    np.testing.assert_allclose(image[2:-2, 2:-2].reshape(-1, 3).mean(0), colour, atol=2e-3)


def test_single_channel_needs_bayer(tmp_path):
    cv2.imwrite(str(tmp_path / "raw.png"), _mosaic((0.5, 0.5, 0.5), "RGGB"))
    with pytest.raises(SurveyError, match=r"raw\.png: single-channel image; pass.*--bayer"):
        read_image(tmp_path / "raw.png")


def test_bayer_on_colour_image_is_an_error(tmp_path, rgb):
    write_image(tmp_path / "a.png", rgb)
    with pytest.raises(SurveyError, match="already has colour channels"):
        read_image(tmp_path / "a.png", ImageOptions(bayer="RGGB"))


def test_srgb_linearisation(tmp_path):
    np.testing.assert_allclose(srgb_to_linear(np.array([0.0, 0.04045, 0.5, 1.0])),
                               [0.0, 0.04045 / 12.92, 0.21404, 1.0], atol=1e-5)
    cv2.imwrite(str(tmp_path / "s.png"), np.full((2, 2, 3), 128, np.uint8))
    linear = read_image(tmp_path / "s.png", ImageOptions(srgb=True))
    np.testing.assert_allclose(linear, srgb_to_linear(np.float32(128 / 255)), rtol=1e-6)


@pytest.mark.parametrize("name", ["a.png", "a.tif", "a.jpg"])
def test_truncated_files_are_named(tmp_path, rgb, name):
    fmt = {".png": "png16", ".tif": "tif16", ".jpg": "jpg8"}[Path(name).suffix]
    path = write_image(tmp_path / name, rgb, fmt)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(SurveyError, match=rf"{name}: corrupt"):
        read_image(path)


def test_empty_and_unsupported_files(tmp_path):
    (tmp_path / "e.png").write_bytes(b"")
    with pytest.raises(SurveyError, match=r"e\.png: file is empty"):
        read_image(tmp_path / "e.png")
    with pytest.raises(SurveyError, match="unsupported image format '.bmp'"):
        read_image(tmp_path / "x.bmp")
    with pytest.raises(SurveyError, match=r"missing\.png: cannot read file"):
        read_image(tmp_path / "missing.png")


def test_unsupported_dtype_and_channels(tmp_path):
    tifffile.imwrite(tmp_path / "i32.tif", np.ones((4, 4, 3), np.int32), photometric="rgb")
    with pytest.raises(SurveyError, match=r"i32\.tif: unsupported image dtype int32"):
        read_image(tmp_path / "i32.tif")
    tifffile.imwrite(tmp_path / "two.tif", np.ones((4, 4, 2), np.uint16), photometric="minisblack",
                     planarconfig="contig")
    with pytest.raises(SurveyError, match=r"two\.tif: unsupported channel count"):
        read_image(tmp_path / "two.tif")


def test_rgba_drops_alpha(tmp_path):
    bgra = np.zeros((3, 3, 4), np.uint8)
    bgra[..., 0] = 255  # blue
    bgra[..., 3] = 10
    cv2.imwrite(str(tmp_path / "a.png"), bgra)
    image = read_image(tmp_path / "a.png")
    assert image.shape == (3, 3, 3) and image[..., 2].min() == 1.0 and image[..., :2].max() == 0


@pytest.mark.parametrize("suffix", [".tif", ".npy", ".exr"])
def test_range_round_trip_with_unknowns(tmp_path, suffix):
    ranges = np.random.default_rng(0).uniform(1, 4, (9, 11)).astype(np.float32)
    ranges[0, 0] = np.nan
    path = write_range(tmp_path / f"r{suffix}", ranges)
    back = read_range(path)
    assert back.dtype == np.float32 and back.shape == ranges.shape
    np.testing.assert_array_equal(back, ranges)


def test_range_zero_and_inf_mean_unknown(tmp_path):
    ranges = np.array([[0.0, np.inf], [2.0, np.nan]], np.float32)
    np.save(tmp_path / "r.npy", ranges)
    back = read_range(tmp_path / "r.npy")
    assert np.isnan(back[0]).all() and np.isnan(back[1, 1]) and back[1, 0] == 2.0


@pytest.mark.parametrize(("array", "message"), [
    (np.full((3, 3), -1.0, np.float32), "negative values"),
    (np.ones((3, 3), np.uint16), "must hold float metres"),
    (np.ones((3, 3, 2), np.float32), "must have one channel"),
])
def test_bad_range_maps(tmp_path, array, message):
    np.save(tmp_path / "r.npy", array)
    with pytest.raises(SurveyError, match=rf"r\.npy: .*{message}"):
        read_range(tmp_path / "r.npy")


def test_corrupt_range_files(tmp_path):
    (tmp_path / "r.npy").write_bytes(b"not numpy")
    with pytest.raises(SurveyError, match=r"r\.npy: corrupt"):
        read_range(tmp_path / "r.npy")
    (tmp_path / "r.exr").write_bytes(b"not exr")
    with pytest.raises(SurveyError, match=r"r\.exr: corrupt"):
        read_range(tmp_path / "r.exr")
    with pytest.raises(SurveyError, match=r"none\.tif: no such file"):
        read_range(tmp_path / "none.tif")


def test_atomic_write_leaves_nothing_on_failure(tmp_path, rgb):
    target = write_image(tmp_path / "a.png", rgb)
    before = target.read_bytes()
    with pytest.raises(ValueError, match="rgb must have shape"):
        write_image(target, rgb[..., 0])
    bad = np.zeros((2, 2, 3), np.float32)

    class Boom(Exception):
        pass

    import seacolour.survey.io as io_mod

    def failing_write(tmp):
        tmp.write_bytes(b"partial")
        raise Boom

    with pytest.raises(Boom):
        io_mod._atomic_write(target, failing_write)
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png"]
    write_image(target, bad)  # replaces atomically
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png"]
    assert read_image(target).max() == 0


def test_writer_argument_errors(tmp_path, rgb):
    with pytest.raises(ValueError, match="fmt must be one of"):
        write_image(tmp_path / "a.png", rgb, "png8")
    with pytest.raises(ValueError, match="does not match fmt"):
        write_image(tmp_path / "a.jpg", rgb, "png16")
    with pytest.raises(ValueError, match="unsupported range-map suffix"):
        write_range(tmp_path / "r.png", rgb[..., 0])
    write_bytes_atomic(tmp_path / "sub" / "b.bin", b"xy")
    assert (tmp_path / "sub" / "b.bin").read_bytes() == b"xy"


def test_image_options_validate():
    with pytest.raises(ValueError, match="bit_depth must be between 8 and 16, got 20"):
        ImageOptions(bit_depth=20)
    with pytest.raises(ValueError, match="bayer must be one of"):
        ImageOptions(bayer="RGBG")
