"""The report's asset library in a real headless Chromium: every asset in a sortable, filterable table with
links to its files, every asset in the 3D viewer with label colouring and the target overlay, every shape
beside a template (the correspondence view), the correspondence-error curves when ground truth exists, and
the chart legend in full; a screenshot of the canvas is checked for drawn regions."""

from __future__ import annotations

import re

import numpy as np
import trimesh

from pipeline.assets import canonical_colors
from pipeline.report import ReportData, render_report_html, write_report
from pipeline.report.charts import svg_lines
from tests.pipeline.browser import canvas_screenshot, open_page, page_problems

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
    page = render_report_html(library_data(tmp_path))
    rows = re.findall(r'<button type="button" class="view-asset" data-view="([^"]+)"', page)
    assert len(rows) == N_ASSETS
    assert page.count('<a href="s0__to__s1.ply">ply</a>') == 1 and '<a href="library.csv">' in page
    assert "Assets (template deformed into target) (5)" in page and "Shapes beside a template" in page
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


def test_viewer_table_and_correspondence_view_in_headless_chromium(browser, tmp_path):
    html_path = write_report(tmp_path / "report.html", library_data(tmp_path))
    session, start = open_page(browser, html_path)
    browser.wait_for(session, "window.viewerReady === true")
    ev = lambda js: browser.evaluate(session, js)  # noqa: E731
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
    assert ev("[...document.querySelectorAll('#asset-table tbody tr')].filter(r => !r.hidden).length") == 2
    assert ev("document.querySelector('.table-count').textContent") == "2 of 5 rows"
    ev("document.querySelector('#asset-table th[data-column=\"3\"]').click()")  # chamfer_l1, ascending
    order = ev("[...document.querySelectorAll('#asset-table tbody tr')].map(r => r.cells[3].textContent)")
    assert [float(x) for x in order] == sorted(float(x) for x in order)
    ev("document.querySelector('button.view-asset[data-view=\"s2__to__s0\"]').click()")
    assert ev("window.viewerStats()")["view"] == 2

    assert ev("window.reportErrors") == []
    assert page_problems(browser, session, start) == ([], [])
