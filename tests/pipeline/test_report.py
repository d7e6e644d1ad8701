"""The HTML run report: helpers with known answers, the page's sections and its data files, and the page
opened from file:// in a real headless Chromium (no console errors, nothing fetched from the network,
the 3D canvas not blank). Chromium comes from scripts/install_browser.sh; without it the browser tests
skip and say why."""

from __future__ import annotations

import base64
import re
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

from pipeline.assets import canonical_colors
from pipeline.errors import ShapeFlowError
from pipeline.report import (
    ReportData,
    ReportLimits,
    data_folder,
    pca_2d,
    render_colored_points_png,
    render_report,
    render_report_html,
    write_report,
)
from pipeline.report.tables import read_data_script
from tests.pipeline.browser import canvas_screenshot, open_page, page_problems

# ----------------------------------------------------------------------------------------------------
# Synthetic data


def coords_to_rgb(coords, lo=None, hi=None):
    """RGBA colours of points by position in their bounding box (or [lo, hi]): the one colour map."""
    coords = np.asarray(coords, dtype=np.float64)
    lo = coords.min(axis=0) if lo is None else lo
    hi = coords.max(axis=0) if hi is None else hi
    return canonical_colors(coords, lo, hi)


def _colored(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    mesh.visual.vertex_colors = coords_to_rgb(mesh.vertices)
    return mesh


def _tetra() -> trimesh.Trimesh:
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    return _colored(trimesh.Trimesh(v, f, process=False))


def _png(path: Path, rgb=(200, 30, 30)) -> Path:
    from PIL import Image

    Image.new("RGB", (64, 48), rgb).save(path)
    return path


def _full_data(tmp: Path) -> ReportData:
    meshes = {
        "tetra": _tetra(),
        "box": _colored(trimesh.creation.box(extents=(1.0, 0.6, 0.4))),
        "sphere": _colored(trimesh.creation.icosphere(subdivisions=3)),
    }
    assets = []
    for name, m in meshes.items():
        path = tmp / f"{name}.ply"
        m.export(path)
        assets.append({"name": name, "path": path})
    glb = tmp / "box.glb"
    meshes["box"].export(glb)
    assets.append({"name": "box (glb)", "path": glb})
    cloud = np.random.default_rng(5).normal(size=(2000, 3)) * [1.0, 0.5, 0.3]
    trimesh.PointCloud(cloud, colors=coords_to_rgb(cloud)).export(tmp / "cloud.ply")
    assets.append({"name": "cloud", "path": tmp / "cloud.ply"})
    t = _tetra()
    assets.append({"name": "arrays", "vertices": t.vertices * 2, "faces": t.faces, "colors": None})
    rng = np.random.default_rng(0)
    steps = np.arange(0, 500, 5)
    return ReportData(
        title="Test run <report>",
        catalog="demo",
        run_info={
            "started": "2026-01-01 10:00:00",
            "config": {"preset": "tiny", "latent_size": 8},
            "stages": [{"stage": "preprocess", "state": "completed"}, {"stage": "train", "state": "failed"}],
        },
        latents_2d=pca_2d(rng.normal(size=(20, 8))),
        latent_ids=[f"shape_{i:02d}" for i in range(20)],
        loss_curves={
            "train": [(int(s), float(np.exp(-s / 50) + 1e-3)) for s in steps],  # three decades: log scale
            "validation": [(int(s), float(np.exp(-s / 50) + 2e-3) if s != 250 else float("nan")) for s in steps[::10]],
        },
        volume_plot_png=_png(tmp / "volume.png", (30, 30, 200)),
        images=[
            ("tetra in canonical colours", _png(tmp / "c0.png")),
            ("raw bytes image", _png(tmp / "c1.png").read_bytes()),
        ],
        tables=[
            (
                "Semantic matching score",
                "| method | SMS |\n|---|---:|\n| baseline | 0.779 |\n| ShapeFlow | 0.816 |",
            ),
            (
                "Reconstruction",
                [{"shape": "a", "chamfer_l1": 0.0123, "iou": 0.5}, {"shape": "b", "chamfer_l1": 0.02}],
            ),
        ],
        failures=[{"source": "raw/broken.obj", "reason": "not watertight after repair", "stage": "preprocess"}],
        assets=assets,
    )


def data_files(files: dict[str, str]) -> dict[str, dict]:
    """The page's data files ({name: text}, as `render_report` gives them) read back: {key: payload}, each
    file a classic script `ShapeFlowData.put(key, payload);` whose key is its name."""
    out = {}
    for name, text in files.items():
        key, out[key] = read_data_script(text, name)
        assert key + ".js" == name
    return out


def viewer_data(files: dict[str, str]) -> tuple[dict[int, dict], list[dict]]:
    """(every mesh by index, every view in order) of the viewer's data files."""
    found = data_files(files)
    meshes = {int(i): m for key, v in found.items() if key.startswith("meshes_") for i, m in v["meshes"].items()}
    views = [v for key in sorted(found) if key.startswith("views_") for v in found[key]["views"]]
    return meshes, views


def _embedded_assets(data: ReportData, limits: ReportLimits | None = None) -> list[dict]:
    """The file views' meshes, each with its view's name and note."""
    meshes, views = viewer_data(render_report(data, limits).files)
    return [
        {**meshes[v["layers"][0]["mesh"]], "name": v["name"], "note": v["note"]} for v in views if v["kind"] == "file"
    ]


def _decode(b64: str, dtype: str) -> np.ndarray:
    return np.frombuffer(base64.b64decode(b64), dtype=dtype)


# ----------------------------------------------------------------------------------------------------
# Helpers with known answers


def test_pca_2d_keeps_planar_latents_exactly_and_the_hub_at_the_origin():
    rng = np.random.default_rng(1)
    plane = rng.normal(size=(30, 2)) * [3.0, 1.0]
    q, _ = np.linalg.qr(rng.normal(size=(16, 16)))
    latents = np.c_[plane, np.zeros((30, 14))] @ q.T  # the same points, rotated into 16 dimensions
    z2 = pca_2d(latents)
    assert z2.shape == (30, 2)
    # A plane through the origin is recovered up to rotation: norms (distance to the hub) and all
    # pairwise distances are exact, and the hub itself projects to (0, 0).
    np.testing.assert_allclose(np.linalg.norm(z2, axis=1), np.linalg.norm(latents, axis=1), rtol=1e-10)
    d = lambda a: np.linalg.norm(a[:, None] - a[None], axis=-1)  # noqa: E731
    np.testing.assert_allclose(d(z2), d(latents), atol=1e-10)
    assert np.allclose(pca_2d(np.vstack([latents, np.zeros(16)]))[-1], 0.0)
    # Deterministic signs: the axes of -Z are those of Z, so the projection flips with the table.
    np.testing.assert_allclose(pca_2d(-latents), -pca_2d(latents), atol=1e-10)
    assert np.allclose(pca_2d(latents, center=True).mean(axis=0), 0.0)
    assert pca_2d(np.ones((3, 1))).shape == (3, 2)


def test_the_colour_map_maps_the_box_corners_to_black_and_white():
    pts = np.array([[0.0, 0.0, 0.0], [2.0, 1.0, 4.0], [1.0, 0.5, 2.0]])
    rgb = coords_to_rgb(pts)
    assert rgb.dtype == np.uint8
    np.testing.assert_array_equal(rgb[:, :3], [[0, 0, 0], [255, 255, 255], [128, 128, 128]])


def test_render_colored_points_png_draws_the_given_colours(tmp_path):
    from PIL import Image

    rng = np.random.default_rng(2)
    pts = rng.normal(size=(400, 3))
    colors = np.tile(np.array([[255, 0, 0]], np.uint8), (400, 1))
    colors[pts[:, 0] > 0] = [0, 0, 255]
    out = render_colored_points_png(pts, colors, tmp_path / "c.png", title="two halves", size_px=300)
    img = np.asarray(Image.open(out).convert("RGB")).astype(int)
    assert img.shape == (300, 300, 3)
    red = ((img[..., 0] > 200) & (img[..., 1] < 60) & (img[..., 2] < 60)).sum()
    blue = ((img[..., 2] > 200) & (img[..., 0] < 60) & (img[..., 1] < 60)).sum()
    assert red > 50 and blue > 50
    with pytest.raises(ValueError, match="colors must be"):
        render_colored_points_png(pts, colors[:10], tmp_path / "bad.png")


def test_a_data_file_reads_back_and_another_file_is_refused():
    from pipeline.report.tables import data_script

    text = data_script("rows_0001", {"rows": [{"cells": [["a </script> b", 1.5]]}]})
    assert read_data_script(text) == ("rows_0001", {"rows": [{"cells": [["a </script> b", 1.5]]}]})
    with pytest.raises(ShapeFlowError, match="x.js: not a report data file"):
        read_data_script("alert(1);\n", "x.js")
    with pytest.raises(ValueError, match="Out of range float"):  # NaN would be no JSON for a reader
        data_script("rows_0002", {"v": float("nan")})


def test_report_limits_from_dict_rejects_unknown_keys():
    assert ReportLimits.from_dict({"max_faces": 10}).max_faces == 10
    with pytest.raises(ShapeFlowError, match="max_assets"):
        ReportLimits.from_dict({"max_face": 10})


# ----------------------------------------------------------------------------------------------------
# The page's content


def test_empty_report_says_so_for_every_section(tmp_path):
    path = write_report(tmp_path / "out" / "report.html", ReportData())
    page = path.read_text()
    assert not data_folder(path).exists()  # nothing to load: no data folder
    for text in [
        "No run information",
        "No latent table",
        "No loss curves",
        "No volume-ratio plot",
        "No correspondence renderings",
        "No metrics",
        "No failures",
        "No assets",
    ]:
        assert text in page
    assert "report-config" not in page and "ShapeFlowThree" not in page  # no viewer without assets


def test_assets_round_trip_exactly_and_big_ones_are_capped(tmp_path):
    data = _full_data(tmp_path)
    embedded = {a["name"]: a for a in _embedded_assets(data)}
    assert list(embedded) == ["tetra", "box", "sphere", "box (glb)", "cloud", "arrays"]
    for name in ["tetra", "box", "box (glb)"]:
        src = trimesh.load(tmp_path / f"{name.split()[0]}.ply", process=False)
        a = embedded[name]
        np.testing.assert_array_equal(_decode(a["positions"], "<f4").reshape(-1, 3), src.vertices.astype(np.float32))
        np.testing.assert_array_equal(_decode(a["faces"], "<u4").reshape(-1, 3), src.faces)
        np.testing.assert_array_equal(_decode(a["colors"], "u1").reshape(-1, 3), src.visual.vertex_colors[:, :3])

    # The icosphere has 1280 faces: cap at 300 and at 2 assets.
    capped = _embedded_assets(data, ReportLimits(max_assets=3, max_faces=300))
    assert [a["name"] for a in capped] == ["tetra", "box", "sphere"]
    sphere = capped[2]
    faces = _decode(sphere["faces"], "<u4").reshape(-1, 3)
    pos = _decode(sphere["positions"], "<f4").reshape(-1, 3)
    assert 0 < len(faces) <= 300 and faces.max() < len(pos) and "simplified from 1280" in sphere["note"]
    # Simplified vertices stay on the unit sphere and keep colours of nearby original vertices.
    np.testing.assert_allclose(np.linalg.norm(pos, axis=1), 1.0, atol=0.1)
    cols = _decode(sphere["colors"], "u1").reshape(-1, 3).astype(int)
    assert np.abs(cols - coords_to_rgb(pos, lo=-np.ones(3), hi=np.ones(3))[:, :3]).max() < 60
    assert "not shown: box (glb), cloud, arrays." in render_report_html(data, ReportLimits(max_assets=3))
    arrays = embedded["arrays"]  # given as arrays without colours: the default grey
    np.testing.assert_array_equal(_decode(arrays["positions"], "<f4").reshape(-1, 3), _tetra().vertices * 2)
    assert set(map(tuple, _decode(arrays["colors"], "u1").reshape(-1, 3))) == {(150, 156, 166)}


def test_point_clouds_and_unreadable_assets(tmp_path):
    pc = tmp_path / "cloud.ply"
    trimesh.PointCloud(np.random.default_rng(3).random((500, 3))).export(pc)
    bad = tmp_path / "bad.ply"
    bad.write_text("this is not a ply file")
    data = ReportData(
        assets=[
            {"name": "cloud", "path": pc},
            {"name": "bad", "path": bad},
            {"name": "gone", "path": tmp_path / "missing.glb"},
        ]
    )
    page = render_report_html(data, ReportLimits(max_points=100))
    (cloud,) = _embedded_assets(data, ReportLimits(max_points=100))
    assert cloud["faces"] is None and cloud["n_vertices"] == 100 and "100 of 500 points" in cloud["note"]
    assert "bad: " in page and "missing.glb: file not found" in page


def test_tables_failures_and_escaping(tmp_path):
    page = render_report_html(_full_data(tmp_path))
    assert "Test run &lt;report&gt;" in page and "<report>" not in page.split("<body>")[1].split("<script")[0]
    assert re.search(r"<th>method</th><th>SMS</th>.*<td>ShapeFlow</td><td>0.816</td>", page, re.S)
    assert re.search(r'<td>a</td><td class="num">0.0123</td><td class="num">0.5</td>', page)
    assert re.search(r"<td>raw/broken.obj</td><td>not watertight after repair</td><td>preprocess</td>", page)
    assert '<span class="state-failed">failed</span>' in page
    assert page.count("<title>shape_") == 20 and 'id="hub-marker"' in page
    assert page.count("data:image/png;base64,") == 3
    assert "loss (log scale)" in page
    # The NaN at step 250 splits the validation line in two instead of being bridged.
    assert page.count('<polyline fill="none" stroke="#ff7f0e"') == 2
    # Nothing outside the page is referenced (the SVG namespace is an identifier, not a request).
    refs = re.findall(r'(?:src|href)="([^"]+)"', page)
    assert refs and all(r.startswith(("data:", "#")) for r in refs)


# ----------------------------------------------------------------------------------------------------
# ----------------------------------------------------------------------------------------------------
# The page in a real browser (tests/pipeline/browser.py)


def test_report_renders_in_headless_chromium(browser, tmp_path):
    html_path = write_report(tmp_path / "report" / "report.html", _full_data(tmp_path))
    session, start = open_page(browser, html_path)
    browser.wait_for(session, "window.viewerReady === true")

    n_assets = browser.evaluate(session, "window.reportViewer.count")
    assert n_assets == 6
    stats = [browser.evaluate(session, "window.viewerStats()")]
    for i in range(1, n_assets):  # every asset draws something, through the same path as the dropdown
        browser.evaluate(
            session,
            f"(() => {{ const s = document.querySelector('#viewer select.viewer-select'); s.selectedIndex = "
            f"{i}; s.dispatchEvent(new Event('change')); }})()",
        )
        browser.wait_for(session, f"window.reportViewer.current() === {i}")  # its files loaded, then drawn
        stats.append(browser.evaluate(session, "window.viewerStats()"))
    for i, s in enumerate(stats):
        assert s["view"] == i and s["width"] > 300 and s["height"] > 300
        assert 0.005 * s["total"] < s["nonBackground"] < 0.95 * s["total"], s

    # The screenshot shows a coloured mesh in the canvas: many distinct colours, not one flat fill.
    browser.evaluate(session, "window.reportViewer.show(2)")
    pixels = canvas_screenshot(browser, session, tmp_path / "viewer.png")
    assert pixels.shape[0] > 300 and len(np.unique(pixels.reshape(-1, 3), axis=0)) > 50

    assert browser.evaluate(session, "window.reportErrors") == []
    assert browser.evaluate(session, "document.querySelectorAll('svg.chart').length") == 2
    assert browser.evaluate(session, "[...document.images].every(i => i.complete && i.naturalWidth > 0)")
    errors, remote = page_problems(browser, session, start)
    assert errors == [] and remote == []


def test_empty_report_renders_in_headless_chromium(browser, tmp_path):
    html_path = write_report(tmp_path / "report" / "report.html", ReportData(title="nothing yet"))
    session, start = open_page(browser, html_path)
    assert browser.evaluate(session, "document.title") == "nothing yet"
    assert browser.evaluate(session, "document.querySelectorAll('p.empty').length") == 9
    assert browser.evaluate(session, "window.reportErrors") == []
    assert page_problems(browser, session, start) == ([], [])


def test_the_browser_check_catches_errors_and_remote_requests(browser, tmp_path):
    # Negative control for the checks above: a page that logs an error, throws, and requests a URL
    # (a closed loopback port, so nothing leaves the machine).
    bad = tmp_path / "bad.html"
    bad.write_text(
        "<!DOCTYPE html><html><body><img src='http://127.0.0.1:9/x.png'>"
        "<script>console.error('boom'); throw new Error('bang');</script></body></html>"
    )
    session, start = open_page(browser, bad)
    time.sleep(0.5)
    errors, remote = page_problems(browser, session, start)
    assert any("boom" in e for e in errors) and any("bang" in e for e in errors)
    assert remote == ["http://127.0.0.1:9/x.png"]
