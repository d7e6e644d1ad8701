"""The report's asset library in a real headless Chromium: every asset in a sortable, filterable, paged table
with links to its files, every asset in the 3D viewer with label colouring and the target overlay, every
shape beside a template (the correspondence view), the correspondence-error curves when ground truth exists,
and the chart legend in full; a screenshot of the canvas is checked for drawn regions. The table's rows and
the viewer's meshes are files beside the page, loaded on demand: a library of 400 assets gives a page of
the size of one of 40 (`pipeline.report.synthetic`), which opens on its first table page and loads one
asset when it is asked for, and a rerun leaves none of the old data files behind."""

from __future__ import annotations

import re

import numpy as np
import trimesh

from pipeline.assets import canonical_colors
from pipeline.report import ReportData, ReportLimits, data_folder, render_report, report_files, write_report
from pipeline.report.charts import svg_lines
from pipeline.report.synthetic import synthetic_library
from pipeline.report.tables import ROWS_PER_PAGE
from tests.pipeline.browser import canvas_screenshot, open_page, page_problems
from tests.pipeline.test_report import data_files, viewer_data

LABEL_NAMES = ["back", "seat", "leg"]
N_ASSETS = 5


def _shape(offset: float, radius: float = 0.4) -> dict:
    m = trimesh.creation.icosphere(subdivisions=2, radius=radius)
    v = np.asarray(m.vertices) + [offset, 0.0, 0.0]
    labels = np.digitize(v[:, 1], [-0.1, 0.15]).astype(np.int32)  # three bands: 0, 1, 2
    return {
        "vertices": v,
        "faces": np.asarray(m.faces),
        "colors": canonical_colors(v - [offset, 0, 0]),
        "labels": labels,
    }


def library_data(tmp_path) -> ReportData:
    shapes = {f"s{i}": _shape(0.0, 0.3 + 0.05 * i) for i in range(3)}
    views, table = [], []
    pairs = [("s0", "s1"), ("s1", "s0"), ("s2", "s0"), ("s0", "s2"), ("s1", "s2")][:N_ASSETS]
    for k, (template, target) in enumerate(pairs):
        name = f"{template}__to__{target}"
        deformed = shapes[template]["vertices"] * 1.15
        views.append(
            {
                "kind": "asset",
                "name": name,
                "template": template,
                "target": target,
                "vertices": deformed,
                "labels": (shapes[template]["labels"] + k) % 3,
            }
        )
        (tmp_path / f"{name}.ply").write_text("ply")
        table.append(
            {
                "asset_id": name,
                "template": template,
                "target": target,
                "chamfer_l1": 0.01 * (5 - k),
                "self_intersects": k == 2,
                "files": {"ply": f"{name}.ply"},
            }
        )
    for sid in ("s1", "s2"):
        views.append({"kind": "shape", "name": sid, "template": "s0", "labels": shapes[sid]["labels"]})
    curve = np.linspace(0, 0.25, 11).tolist()
    errors = {
        "canonical": {
            "mean_error": 0.04,
            "within": {"0.02": 0.3, "0.05": 0.7, "0.1": 0.95},
            "curve": {"threshold": curve, "share": np.sqrt(np.linspace(0, 1, 11)).tolist()},
        },
        "original": {
            "mean_error": 0.09,
            "within": {"0.02": 0.1, "0.05": 0.4, "0.1": 0.7},
            "curve": {"threshold": curve, "share": np.linspace(0, 1, 11).tolist()},
        },
    }
    return ReportData(
        title="library",
        catalog="demo",
        loss_curves={
            "training loss (Chamfer through the hub)": [(1, 1.0), (2, 0.5)],
            "validation Chamfer (held-out pairs)": [(1, 1.1), (2, 0.6)],
        },
        library={"shapes": shapes, "views": views, "label_names": LABEL_NAMES},
        asset_table=table,
        links=[("asset index (CSV)", "library.csv")],
        correspondence_error=errors,
    )


def test_the_page_lists_every_asset_and_view_with_links(tmp_path):
    rendered = render_report(library_data(tmp_path))
    page, found = rendered.page, data_files(rendered.files)
    rows = found["rows_0000"]["rows"]
    assert [r["name"] for r in rows] == [f"{t}__to__{g}" for t, g in [("s0", "s1"), ("s1", "s0"), ("s2", "s0")]] + [
        "s0__to__s2",
        "s1__to__s2",
    ]
    assert rows[0]["files"] == [["ply", "s0__to__s1.ply"]] and '<a href="library.csv">' in page
    assert rows[0]["cells"][3] == ["0.05", 0.05] and rows[2]["cells"][4] == ["True", None]  # text, sort key
    meshes, views = viewer_data(rendered.files)
    # each row's button shows its own asset's view; every shape is beside the template s0
    assert [views[r["view"]]["name"] for r in rows] == [r["name"] for r in rows]
    assert [v["name"] for v in views if v["kind"] == "shape"] == ["s1", "s2"]
    assert "5 assets (template deformed into target), 2 shapes beside a template" in page
    # an asset's mesh shares the template's faces and colours; its layers' meshes are in the files it names
    asset = views[0]
    own = meshes[asset["layers"][0]["mesh"]]
    assert own["faces_of"] == own["colors_of"] == 0 and "positions" in own and "faces" in meshes[0]
    assert asset["files"] == [0] and len(meshes) == 3 + N_ASSETS + 2
    assert "<td>canonical</td>" in page and 'id="corr-error"' in page  # the correspondence-error table and curves
    # every href is relative to the page or an anchor: nothing leaves the machine
    assert all(not h.startswith(("http:", "https:", "//")) for h in re.findall(r'href="([^"]+)"', page))


def test_the_loss_legend_is_not_cut():
    name = "training loss (Chamfer through the hub)"
    svg = svg_lines([(name, np.array([[0, 1.0], [1, 0.5]]))], "step", "loss", width=720)
    width = int(re.search(r'width="(\d+)"', svg).group(1))
    (x,) = [float(m) for m in re.findall(r'<text x="([\d.]+)" y="[\d.]+">' + re.escape(name), svg)]
    assert x + 7 * len(name) < width  # the whole name fits at ~7 px a character


def _distinct(pixels: np.ndarray) -> int:
    return len(np.unique(pixels.reshape(-1, 3), axis=0))


def _sizes(page):
    files = report_files(page)
    return page.stat().st_size, sum(f.stat().st_size for f in files[1:]), len(files) - 1


def test_the_page_keeps_its_size_and_a_rerun_leaves_no_old_data(tmp_path):
    """40 and 400 assets: the same page, give or take the digits of the counts (the latent scatter, the one
    chart that grows with the catalog, drawing at most `max_scatter_points`, here 10); the data beside it
    grows with the library. Rewritten for a smaller library, the data files it no longer uses are gone."""
    small, large = tmp_path / "small" / "report.html", tmp_path / "large" / "report.html"
    limits = ReportLimits(max_scatter_points=10)
    write_report(small, synthetic_library(20, top_k=2), limits)
    write_report(large, synthetic_library(200, top_k=2), limits)
    (page_40, data_40, n_40), (page_400, data_400, n_400) = _sizes(small), _sizes(large)
    assert abs(page_400 - page_40) < 100, (page_40, page_400)  # nothing per asset inside the page
    assert data_400 > 8 * data_40 and n_400 > n_40
    assert "shape_00150" not in large.read_text()  # a later shape is named in the data files only
    assert "shape_00150" in (data_folder(large) / "rows_0003.js").read_text()
    stray = data_folder(large) / "rows_9999.js"
    stray.write_text("an old page's data")
    write_report(large, synthetic_library(20, top_k=2), limits)
    assert _sizes(large) == _sizes(small) and not stray.exists()  # only the new page's files are left
    assert sorted(p.name for p in data_folder(large).iterdir()) == sorted(p.name for p in data_folder(small).iterdir())
    write_report(large, ReportData())  # nothing to load: the data folder goes too
    assert not data_folder(large).exists()


def test_a_library_of_400_assets_opens_on_its_first_page_and_loads_an_asset_on_demand(browser, tmp_path):
    # bundles of 16 kB: about 50 mesh files, of which showing one view reads one to three
    html_path = write_report(
        tmp_path / "report.html", synthetic_library(200, top_k=2), ReportLimits(bundle_bytes=16384)
    )
    session, start = open_page(browser, html_path)
    browser.wait_for(session, "window.viewerReady === true")
    ev = lambda js: browser.evaluate(session, js)  # noqa: E731
    ev("window.reportTable.ready")
    shown = "[...document.querySelectorAll('#asset-table tbody tr')].map(r => r.cells[0].textContent)"
    assert ev(shown) == [f"shape_{i // 2:05d}__to__shape_{i // 2 + 1 + i % 2:05d}" for i in range(ROWS_PER_PAGE)]
    assert ev("document.querySelector('.table-count').textContent") == "rows 1-100 of 400; page 1 of 4"
    assert ev("window.reportViewer.count") == 400 + 199
    # what opening the page read: the first table page, the first view page and the bundles of view 0
    opened = ev("ShapeFlowData.loaded()")
    assert "rows_0000" in opened and "views_0000" in opened and not any(n.startswith("rows_0002") for n in opened)
    n_files = len(report_files(html_path)) - 1
    assert len(opened) <= 5 and n_files > 40, (opened, n_files)

    # page 3 of the table, then its first row's "view" button: that asset's view and bundles are loaded
    ev("document.querySelector('.table-next').click()")
    ev("document.querySelector('.table-next').click()")
    browser.wait_for(session, "document.querySelector('.table-count').textContent.includes('page 3 of 4')")
    name = ev("document.querySelector('#asset-table tbody tr').cells[0].textContent")
    assert name == "shape_00100__to__shape_00101"
    before = set(ev("ShapeFlowData.loaded()"))
    ev("document.querySelector('#asset-table tbody button.view-asset').click()")
    browser.wait_for(session, "window.reportViewer.current() === 200")
    assert ev("document.querySelector('.viewer-info').textContent").startswith(name + ": 42 vertices, 80 faces")
    loaded = set(ev("ShapeFlowData.loaded()")) - before
    assert "views_0001" in loaded and any(n.startswith("meshes_") for n in loaded) and len(loaded) <= 4, loaded
    stats = ev("window.viewerStats()")
    assert stats["view"] == 200 and 0.005 * stats["total"] < stats["nonBackground"] < 0.95 * stats["total"]
    assert ev("document.querySelector('.viewer-page').textContent").strip() == f"views 201-400 of {400 + 199}"
    # the view list pages on: the shape views after the assets
    ev("window.reportViewer.listPage(2)")
    assert ev("document.querySelector('select.viewer-select').options[0].textContent") == "shape_00001 [shape]"

    # sorting reads every page, then shows the first page of the sorted rows
    ev(f"window.reportTable.sort({ASSET_CHAMFER})")
    values = [
        float(x) for x in ev("[...document.querySelectorAll('#asset-table tbody tr')].map(r => r.cells[3].textContent)")
    ]
    assert values == sorted(values) and len(values) == ROWS_PER_PAGE
    everything = data_files({p.name: p.read_text() for p in report_files(html_path)[1:] if p.name.startswith("rows_")})
    lowest = min(r["cells"][3][1] for d in everything.values() for r in d["rows"])
    assert values[0] == float(f"{lowest:.4g}")
    assert ev("window.reportErrors") == []
    assert page_problems(browser, session, start) == ([], [])


ASSET_CHAMFER = 3  # synthetic_library's table: asset_id, template, target, chamfer_l1, ...


def test_a_missing_data_file_is_named_in_the_viewer(browser, tmp_path):
    html_path = write_report(tmp_path / "report.html", library_data(tmp_path))
    (data_folder(html_path) / "meshes_0000.js").unlink()
    session, _ = open_page(browser, html_path)
    browser.wait_for(session, "document.querySelector('.viewer-status').textContent.includes('could not')")
    status = browser.evaluate(session, "document.querySelector('.viewer-status').textContent")
    assert "report_data/meshes_0000.js could not be loaded" in status and "rerun `shapeflow report`" in status
    assert browser.evaluate(session, "window.viewerReady") is False


def test_viewer_table_and_correspondence_view_in_headless_chromium(browser, tmp_path):
    html_path = write_report(tmp_path / "report.html", library_data(tmp_path))
    session, start = open_page(browser, html_path)
    browser.wait_for(session, "window.viewerReady === true")
    ev = lambda js: browser.evaluate(session, js)  # noqa: E731
    ev("window.reportTable.ready")
    assert ev("window.reportViewer.count") == N_ASSETS + 2

    canonical = ev("window.viewerStats()")
    assert canonical["view"] == 0 and canonical["overlay"] and 0.005 < canonical["nonBackground"] / canonical["total"]
    ev("window.reportViewer.setOverlay(false)")
    alone = ev("window.viewerStats()")
    assert alone["nonBackground"] <= canonical["nonBackground"]  # the target overlay adds pixels or hides none
    ev("window.reportViewer.setColour('labels')")
    shot = canvas_screenshot(browser, session, tmp_path / "labels.png")
    # label colouring: the palette's first colours (tab10 blue, orange, green) cover the drawn mesh
    palette = np.array([[31, 119, 180], [255, 127, 14], [44, 160, 44]])
    near = np.abs(shot[:, :, None, :].astype(int) - palette[None, None]).sum(axis=-1).min(axis=-1) < 90
    assert near.mean() > 0.01, near.mean()
    assert ev("document.querySelector('.viewer-legend').textContent").startswith("back")

    # the per-shape correspondence view: the shape and the template side by side, both drawn
    ev("window.reportViewer.setColour('canonical')")
    ev("window.reportViewer.showByName('s2')")
    shot = canvas_screenshot(browser, session, tmp_path / "shape.png")
    background = np.array([243, 244, 246])
    drawn = np.abs(shot.astype(int) - background).sum(axis=-1) > 12
    half = shot.shape[1] // 2
    assert drawn[:, :half].mean() > 0.01 and drawn[:, half:].mean() > 0.01  # non-blank on both sides
    assert _distinct(shot) > 50

    # the table: filter, sort, and a row's button shows its asset in the viewer
    ev(
        "(() => { const b = document.querySelector('input.table-filter'); b.value = 's0__to';"
        " b.dispatchEvent(new Event('input')); })()"
    )
    count = "document.querySelector('.table-count').textContent"
    browser.wait_for(session, f"{count}.includes('filtered')")
    assert ev("document.querySelectorAll('#asset-table tbody tr').length") == 2
    assert ev(count) == "rows 1-2 of 2 (filtered from 5); page 1 of 1"
    ev("window.reportTable.filter('')")
    ev("document.querySelector('#asset-table th[data-column=\"3\"]').click()")  # chamfer_l1, ascending
    browser.wait_for(session, "document.querySelector('#asset-table th[data-column=\"3\"]').dataset.order === 'asc'")
    ev("window.reportTable.sort(3).then(() => window.reportTable.sort(3))")  # twice more: ascending again
    order = ev("[...document.querySelectorAll('#asset-table tbody tr')].map(r => r.cells[3].textContent)")
    assert [float(x) for x in order] == sorted(float(x) for x in order) and len(order) == N_ASSETS
    ev("document.querySelector('button.view-asset[data-view=\"s2__to__s0\"]').click()")
    browser.wait_for(session, "window.reportViewer.current() === 2")
    assert ev("window.viewerStats()")["view"] == 2

    assert ev("window.reportErrors") == []
    assert page_problems(browser, session, start) == ([], [])
