"""The HTML report: a real run folder, its page, and the page in a real browser."""

from __future__ import annotations

import base64
import importlib.util
import json
import shutil
import time
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pytest

import seacolour
from seacolour.pipeline import run_survey
from seacolour.report import write_report
from seacolour.report.mesh import cluster_decimate
from seacolour.sfm import write_ply
from seacolour.survey import SurveyError

BACKGROUND = (27, 38, 49)  # viewer.js clear colour, 8-bit RGB
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu",
                 "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run",
                 # software WebGL: headless Chromium has no GPU here
                 "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]


# --------------------------------------------------------------------------- fixtures

def _plots(survey: Path, run: Path) -> None:
    """Real plots in ``run/plots``: the plots module if there is one, else matplotlib."""
    out = run / "plots"
    if importlib.util.find_spec("seacolour.plots") is not None:
        from seacolour.plots import make_plots

        make_plots(survey, run / "model.npz", {"raw": survey / "images",
                                                "pixel": run / "compare" / "pixel",
                                                "attenuation": run / "images"}, out)
        return
    from matplotlib.figure import Figure

    from seacolour.survey import read_image

    out.mkdir()
    for name, folder in (("before_after", run / "images"), ("histograms", survey / "images")):
        fig = Figure(figsize=(4, 3), dpi=80)
        ax = fig.add_subplot()
        image = read_image(next(folder.glob("*.png")))
        for k, colour in enumerate("rgb"):
            ax.hist(image[..., k].ravel(), bins=32, color=colour, alpha=0.5)
        fig.savefig(out / f"{name}.png")


@pytest.fixture(scope="module")
def run(sim_survey, tmp_path_factory) -> Path:
    """``run_survey(..., compare=True)`` on the simulated survey, with plots."""
    out = tmp_path_factory.mktemp("report") / "run"
    run_survey(sim_survey.survey, out, mode="attenuation", compare=True, report=False)
    _plots(sim_survey.survey, out)
    return out


@pytest.fixture(scope="module")
def report(run) -> Path:
    return write_report(run, command="seacolour report RUN --survey 'a b'")


def _light_run(run: Path, folder: Path) -> Path:
    """A run folder with only the model and metrics (no images, plots or maps)."""
    folder.mkdir(parents=True)
    for name in ("model.npz", "metrics.json"):
        shutil.copyfile(run / name, folder / name)
    return folder


class _Links(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.links: list[str] = []
        self.imgs: list[dict] = []

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        for key in ("src", "href"):
            if attrs.get(key):
                self.links.append(attrs[key])
        if tag == "img":
            self.imgs.append(attrs)


def _parse(index: Path) -> _Links:
    parser = _Links()
    parser.feed(index.read_text(encoding="utf-8"))
    return parser


def _mesh_data(report_dir: Path) -> dict:
    text = (report_dir / "assets" / "mesh.js").read_text()
    start = text.index("window.SEACOLOUR_MESH = ") + len("window.SEACOLOUR_MESH = ")
    return json.loads(text[start:].rstrip().rstrip(";"))


def _grid_mesh(n: int, colours: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """An ``n`` x ``n`` vertex height field over [0, 4]^2: ``2 (n-1)^2`` triangles."""
    x, y = np.meshgrid(np.linspace(0, 4, n), np.linspace(0, 4, n))
    z = 0.3 * np.sin(x) * np.cos(y)
    vertices = np.column_stack([x.ravel(), y.ravel(), z.ravel()])
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    faces = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3),
                            np.stack([a, d, c], -1).reshape(-1, 3)])
    rgb = np.tile(np.array([[200, 40, 10]], np.uint8), (len(vertices), 1)) if colours else None
    return vertices, faces, rgb


# --------------------------------------------------------------------------- the page

@pytest.mark.slow
def test_page_references_only_local_files_that_exist(report):
    out = report.parent
    assert report == out / "index.html" and out == report.parents[0]
    page = _parse(report)
    assert page.links
    for link in page.links:
        if link.startswith("#"):
            assert link[1:] in report.read_text(), link
            continue
        assert "://" not in link and not link.startswith(("//", "/", "data:")), link
        target = (out / link).resolve()
        assert target.is_file(), link
        assert out.resolve() in target.parents, link
    scripts = [link for link in page.links if link.endswith(".js")]
    assert scripts == ["assets/mesh.js", "assets/report.js", "assets/viewer.js"]
    for css_or_js in (out / "assets").glob("*.[cj]s*"):
        text = css_or_js.read_text()
        assert "http:" not in text and "https:" not in text and "@import" not in text
        assert "fetch(" not in text and "XMLHttpRequest" not in text


@pytest.mark.slow
def test_page_shows_plots_examples_and_notes_missing_stages(report, run):
    text = report.read_text()
    page = _parse(report)
    plot_imgs = [i["src"] for i in page.imgs if i["src"].startswith("assets/plots/")]
    assert sorted(Path(s).name for s in plot_imgs) == sorted(
        p.name for p in (run / "plots").glob("*.png"))
    assert len(plot_imgs) >= 2
    examples = [i for i in page.imgs if i["src"].startswith("assets/examples/")]
    assert len(examples) == 6  # three raw + corrected pairs
    for img in examples:  # 8-bit JPEGs the size of the survey images
        image = cv2.imread(str(report.parent / img["src"]))
        assert image.shape == (120, 160, 3) and image.dtype == np.uint8
    assert text.count('type="range"') == 3
    assert "the consistency stage has not run" in text
    assert "the texture stage has not run" in text
    assert "The survey&#x27;s mesh" in text


@pytest.mark.slow
def test_metrics_values_appear_and_the_best_is_highlighted(report, run):
    text = report.read_text()
    metrics = json.loads((run / "metrics.json").read_text())
    assert list(metrics) == ["raw", "greyworld", "pixel", "attenuation"]
    for entry in metrics.values():
        for ch in ("R", "G", "B", "mean"):
            assert f"{entry['inconsistency_index'][ch]:.3f}" in text
    rows = {name: text.split(f'<tr data-set="{name}">')[1].split("</tr>")[0] for name in metrics}
    # The attenuation correction is the most consistent in every channel (paper's ordering).
    assert rows["attenuation"].count('class="best"') >= 4
    assert 'class="best"' not in rows["raw"]
    best_cells = [row.split("<td")[5] for row in rows.values()]  # the "mean" column
    assert sum('class="best"' in cell for cell in best_cells) == 1
    assert 'class="best"' in rows["attenuation"].split("<td")[5]


@pytest.mark.slow
def test_fit_diagnostics_and_provenance(report, run):
    from seacolour.model import load_model, model_summary

    text = report.read_text()
    summary = model_summary(load_model(run / "model.npz"))
    assert "seacolour report RUN --survey &#x27;a b&#x27;" in text
    assert f"seacolour</dt><dd>{seacolour.__version__}" in text
    assert time.strftime("%Y-") in text
    assert "160 × 120 px" in text
    for reason, count in summary["fallbacks"].items():
        assert f"<code>{reason}</code>" in text and f"<td>{count:,}</td>" in text
    lo, median, hi = summary["parameters"]["b"]["R"]
    assert f"{lo:.3f} / {median:.3f} / {hi:.3f}" in text


@pytest.mark.slow
def test_unreadable_images_skipped_by_fit_and_correct_are_listed(report, run, tmp_path):
    from seacolour.journal import Journal
    from seacolour.model import load_model, save_model
    from seacolour.pipeline import JOURNAL

    assert "Unreadable images skipped: 0" in report.read_text()
    light = _light_run(run, tmp_path / "run")
    params = load_model(light / "model.npz")
    save_model(light / "model.npz", params,
               survey={**params.survey, "skipped": ["images/img_0007.png: corrupt PNG"]})
    Journal(light / "images" / JOURNAL, "job").finish(["images/img_0009.png: file is empty"])
    text = write_report(light, tmp_path / "rep").read_text()
    assert "Unreadable images skipped: 2" in text
    assert "<b>fit (statistics)</b>: images/img_0007.png: corrupt PNG" in text
    assert "<b>correct</b>: images/img_0009.png: file is empty" in text


@pytest.mark.slow
def test_refuses_to_overwrite_and_replaces_with_overwrite(run, tmp_path):
    out = tmp_path / "rep"
    index = write_report(run, out, command="first")
    with pytest.raises(ValueError, match=r"index\.html exists; pass overwrite=True"):
        write_report(run, out, command="second")
    assert "first" in index.read_text()
    write_report(run, out, command="second", overwrite=True)
    assert "second" in index.read_text()
    assert not [p for p in out.rglob("*") if ".tmp" in p.name]
    assert oct(index.stat().st_mode & 0o777) == "0o644"


@pytest.mark.slow
def test_errors_name_the_file_and_write_nothing(run, tmp_path):
    with pytest.raises(ValueError, match="nowhere: run folder does not exist"):
        write_report(tmp_path / "nowhere")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match=r"empty/metrics\.json: no metrics file"):
        write_report(empty)
    (empty / "metrics.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"metrics\.json: unreadable metrics file"):
        write_report(empty)
    shutil.copyfile(run / "metrics.json", empty / "metrics.json")
    with pytest.raises(ValueError, match=r"empty/model\.npz: no model file"):
        write_report(empty)
    (empty / "model.npz").write_bytes(b"junk")
    with pytest.raises(ValueError, match=r"model\.npz: corrupt or unreadable model"):
        write_report(empty)
    with pytest.raises(SurveyError, match="not-a-survey: not a survey folder"):
        write_report(run, tmp_path / "rep", survey=tmp_path / "not-a-survey")
    with pytest.raises(ValueError, match="max_triangles"):
        write_report(run, tmp_path / "rep", max_triangles=0)
    assert not (empty / "report").exists() and not (tmp_path / "rep").exists()


@pytest.mark.slow
def test_missing_or_broken_images_become_notes_not_broken_images(run, tmp_path):
    from matplotlib.figure import Figure

    light = _light_run(run, tmp_path / "run")
    maps = light / "consistency"
    maps.mkdir()
    fig = Figure(figsize=(3, 2), dpi=60)
    fig.add_subplot().imshow(np.random.default_rng(0).random((8, 8)))
    fig.savefig(maps / "variance_attenuation.png")
    good = (maps / "variance_attenuation.png").read_bytes()
    (maps / "variance_raw.png").write_bytes(good[: len(good) // 2])  # truncated
    (maps / "consistency.json").write_text(json.dumps(
        {"raw": {"median_variance": 0.0123}, "attenuation": {"median_variance": 0.0045},
         "faces": 1234}))
    index = write_report(light)
    text = index.read_text()
    imgs = [i["src"] for i in _parse(index).imgs]
    assert imgs == ["assets/consistency/variance_attenuation.png"]
    assert "variance_raw.png</code> is not a complete PNG: left out" in text
    assert "<code>raw.median_variance</code></td><td>0.012</td>" in text
    assert "<code>faces</code></td><td>1,234</td>" in text
    assert "No plots:" in text and "the plots stage has not run" in text
    assert "No before/after examples" in text
    # The model records the survey, whose mesh.ply the 3D view then shows.
    assert _mesh_data(index.parent)["triangleCount"] > 0


@pytest.mark.slow
def test_a_survey_that_moved_is_a_note(run, tmp_path):
    from seacolour.model import load_model, save_model

    light = _light_run(run, tmp_path / "run")
    save_model(light / "model.npz", load_model(light / "model.npz"),
               survey={"root": str(tmp_path / "moved")})
    index = write_report(light)
    text = index.read_text()
    assert "survey folder <code>" in text and "moved</code> is not there any more" in text
    assert "No mesh to show" in text and "<dt>Survey</dt><dd>not found" in text
    assert not (index.parent / "assets" / "mesh.js").exists()
    assert "assets/mesh.js" not in text and _parse(index).imgs == []


@pytest.mark.slow
def test_textured_model_is_preferred_and_decimated(run, tmp_path):
    light = _light_run(run, tmp_path / "run")
    vertices, faces, rgb = _grid_mesh(130, colours=True)
    write_ply(light / "texture" / "model.ply", vertices, faces, rgb)
    index = write_report(light, max_triangles=5000)
    data = _mesh_data(index.parent)
    tri = np.frombuffer(base64.b64decode(data["indices"]), "<u4").reshape(-1, 3)
    pos = np.frombuffer(base64.b64decode(data["positions"]), "<f4").reshape(-1, 3)
    col = np.frombuffer(base64.b64decode(data["colors"]), "u1").reshape(-1, 3)
    assert len(faces) > 30000 and 1000 < len(tri) <= 5000
    assert data["triangleCount"] == len(tri) and data["vertexCount"] == len(pos) == len(col)
    assert tri.max() < len(pos)
    np.testing.assert_array_equal(np.unique(col, axis=0), [[200, 40, 10]])
    assert np.abs(np.linalg.norm(pos, axis=1).max() - 1) < 0.05  # unit radius
    assert np.ptp(pos[:, 2]) < 0.3 * np.ptp(pos[:, 0])  # the flat axis is z
    text = index.read_text()
    assert "The textured model" in text and "texture/model.ply" in text
    assert "decimated from 33,282 by vertex clustering" in text


@pytest.mark.slow
def test_mesh_without_colours_is_coloured_by_height(run, tmp_path):
    light = _light_run(run, tmp_path / "run")
    vertices, faces, _ = _grid_mesh(20, colours=False)
    write_ply(light / "texture" / "model.ply", vertices, faces)
    index = write_report(light)
    data = _mesh_data(index.parent)
    assert data["coloring"] == "height" and data["triangleCount"] == len(faces)
    col = np.frombuffer(base64.b64decode(data["colors"]), "u1").reshape(-1, 3)
    assert len(np.unique(col, axis=0)) > 10
    assert "coloured by height" in index.read_text()


def test_cluster_decimate_keeps_a_valid_mesh_within_budget():
    vertices, faces, rgb = _grid_mesh(101, colours=True)
    v, f, c = cluster_decimate(vertices, faces, rgb, 2000)
    assert 500 < len(f) <= 2000 and len(v) == len(c)
    assert f.min() >= 0 and f.max() < len(v)
    assert (f[:, 0] != f[:, 1]).all() and (f[:, 1] != f[:, 2]).all() and (f[:, 0] != f[:, 2]).all()
    assert len(np.unique(np.sort(f, axis=1), axis=0)) == len(f)
    assert set(np.unique(f)) == set(range(len(v)))  # no unused vertices
    # Within the budget the mesh is returned as it is.
    v2, f2, _ = cluster_decimate(vertices, faces, rgb, len(faces))
    np.testing.assert_array_equal(v2, vertices)
    np.testing.assert_array_equal(f2, faces)
    with pytest.raises(ValueError, match="max_triangles"):
        cluster_decimate(vertices, faces, rgb, 0)


# --------------------------------------------------------------------------- in a browser

def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser"):
        if found := shutil.which(name):
            return found
    return "/usr/bin/chromium" if Path("/usr/bin/chromium").is_file() else None


def _non_background(png: bytes) -> tuple[float, float]:
    """Share of pixels unlike the viewer's background, and their grey-level spread."""
    bgr = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    diff = np.abs(bgr[..., ::-1].astype(int) - BACKGROUND).max(-1)
    fg = bgr[diff > 12]
    return float((diff > 12).mean()), float(fg.std()) if len(fg) else 0.0


@pytest.mark.slow
def test_report_in_a_real_browser(report):
    pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    executable = _chromium()
    if executable is None:
        pytest.skip("no Chromium found (install Debian's chromium; CI does)")
    from playwright.sync_api import sync_playwright

    url = report.resolve().as_uri()
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=executable, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            errors: list[str] = []
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            page.on("requestfailed", lambda r: errors.append(f"request failed: {r.url}"))
            page.goto(url, wait_until="load")
            page.wait_for_selector("#viewer3d canvas[data-rendered]", timeout=15000)

            # every image loaded
            sizes = page.eval_on_selector_all(
                "img", "els => els.map(e => [e.getAttribute('src'), e.complete, e.naturalWidth])")
            assert sizes and all(ok and width > 0 for _, ok, width in sizes), sizes

            # the 3D view draws the mesh, and a drag (orbit) and the wheel (zoom) change it
            canvas = page.locator("#viewer3d canvas")
            assert page.get_attribute("#viewer3d", "data-state") == "ready"
            first = canvas.screenshot()
            share, spread = _non_background(first)
            assert share > 0.1 and spread > 5, (share, spread)
            box = canvas.bounding_box()
            cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
            page.mouse.move(cx, cy)
            page.mouse.down()
            page.mouse.move(cx + 150, cy + 40, steps=5)
            page.mouse.up()
            orbited = canvas.screenshot()
            assert orbited != first
            page.mouse.wheel(0, -400)
            page.wait_for_timeout(100)
            assert canvas.screenshot() != orbited

            # the slider moves the split between the raw and the corrected image
            figure = page.locator("figure.compare").first
            after = figure.locator("img.after")
            figure.scroll_into_view_if_needed()
            before_clip = after.evaluate("e => getComputedStyle(e).clipPath")
            slider = figure.locator('input[type="range"]')
            sbox = slider.bounding_box()
            page.mouse.click(sbox["x"] + 0.2 * sbox["width"], sbox["y"] + sbox["height"] / 2)
            after_clip = after.evaluate("e => getComputedStyle(e).clipPath")
            assert before_clip == "inset(0px 0px 0px 50%)"
            assert after_clip != before_clip and after_clip.startswith("inset(0px 0px 0px ")
            split = float(after_clip.rsplit(" ", 1)[1].rstrip("%)"))
            assert 12 < split < 28, after_clip
            slider.evaluate("e => { e.value = 80; e.dispatchEvent(new Event('input')); }")
            assert after.evaluate("e => getComputedStyle(e).clipPath") == "inset(0px 0px 0px 80%)"
            assert errors == []

            # without WebGL the view says so instead of failing
            page.add_init_script("""
                const original = HTMLCanvasElement.prototype.getContext;
                HTMLCanvasElement.prototype.getContext = function (kind, ...rest) {
                  return /webgl/.test(kind) ? null : original.call(this, kind, ...rest);
                };""")
            page.goto(url, wait_until="load")
            page.wait_for_selector("#viewer3d[data-state='unavailable']", timeout=5000)
            assert "WebGL is not available" in page.inner_text("#viewer3d .viewer-message")
            assert errors == []
        finally:
            browser.close()


@pytest.mark.slow
def test_region_comparison_becomes_a_table(run, tmp_path):
    light = _light_run(run, tmp_path / "run")
    maps = light / "consistency"
    maps.mkdir()
    lower = {"raw": {"pixel": 0.3, "attenuation": 0.25},
             "pixel": {"raw": 0.7, "attenuation": 0.36},
             "attenuation": {"raw": 0.75, "pixel": 0.64}}
    relative = {"raw": {"pixel": 0.2, "attenuation": 0.1},
                "pixel": {"raw": 0.8, "attenuation": 0.08},
                "attenuation": {"raw": 0.9, "pixel": None}}
    (maps / "consistency.json").write_text(json.dumps({"regions": [
        {"cells": 128, "size": 0.117, "regions": 9826, "lower_than": lower,
         "relative_regions": 0, "relative_lower_than": relative}]}))
    text = write_report(light).read_text()
    assert "Regions where a set is more consistent" in text
    assert "<th>pixel &lt; raw</th><th>attenuation &lt; raw</th>" \
           "<th>attenuation &lt; pixel</th>" in text
    assert "<td>0.117</td><td>9,826</td><td>0.700 / 0.800</td><td>0.750 / 0.900</td>" \
           "<td>0.640 / –</td>" in text
