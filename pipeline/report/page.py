"""The HTML report page: one self-contained file with an interactive 3D viewer of the assets.

`write_report(path, data)` turns a plain `ReportData` into one HTML file. Everything the page
needs is inlined (CSS, the three.js bundle from `report_assets/`, images as base64, meshes as JSON), so it
opens from file:// and loads nothing from the network. Every section is optional: a section without data
says so instead of breaking the page, and an unreadable image or mesh is named in the page, not raised.
"""

from __future__ import annotations

import datetime as _dt
import html
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import InvalidMeshError
from pipeline.files import atomic_write
from pipeline.readers import read_geometry
from pipeline.report.charts import svg_lines, svg_scatter
from pipeline.report.data import ReportData, ReportLimits, explained_share_2d, pca_2d
from pipeline.report.tables import b64, empty, figure, fmt, html_table, kv_table, read_script, table_any

ASSETS_DIR = Path(__file__).parents[1] / "report_assets"
THREE_BUNDLE = ASSETS_DIR / "three_bundle.min.js"
VIEWER_JS = ASSETS_DIR / "report_viewer.js"
REPORT_CSS = ASSETS_DIR / "report.css"
_DEFAULT_RGB = (150, 156, 166)  # shown for meshes that carry no colours


def write_report(path: Path | str, data: ReportData, limits: ReportLimits | None = None) -> Path:
    """Write the page for `data` to `path` (self-contained, atomically); returns the path."""
    return atomic_write(path, render_report_html(data, limits or ReportLimits()))

def render_report_html(data: ReportData, limits: ReportLimits | None = None) -> str:
    """The report page as one HTML string (what `write_report` writes)."""
    limits = limits or ReportLimits()
    sections = [
        ("run", "Run", _section_run_info(data)),
        ("latent", "Latent space", _section_latents(data, limits)),
        ("loss", "Loss curves", _section_losses(data, limits)),
        ("volume", "Volume ratio", _section_volume(data)),
        ("correspondence", "Correspondence", _section_images(data)),
        ("metrics", "Metrics", _section_tables(data)),
        ("failures", "Failures", _section_failures(data)),
    ]
    viewer_html, asset_json, has_assets = _section_assets(data, limits)
    sections.append(("viewer", "3D assets", viewer_html))

    e = html.escape
    nav = "".join(f'<a href="#sec-{sid}">{e(name)}</a>' for sid, name, _ in sections)
    body = "\n".join(
        f'<section id="sec-{sid}"><h2>{e(name)}</h2>\n{content}\n</section>'
        for sid, name, content in sections
    )
    generated = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
    sub = [f"catalog <b>{e(str(data.catalog))}</b>"] if data.catalog else []
    sub.append(f"generated {generated}")
    scripts = ""
    if has_assets:
        scripts = (
            f'<script type="application/json" id="report-assets">{asset_json}</script>\n'
            f"<script>{read_script(THREE_BUNDLE)}</script>\n"
            f"<script>{read_script(VIEWER_JS)}</script>"
        )
    return f"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<meta http-equiv="Content-Security-Policy" content="{_CSP}">
<title>{e(data.title)}</title>
<script>{_ERROR_CAPTURE_JS}</script>
<style>
{REPORT_CSS.read_text(encoding="utf-8")}
</style>
</head>
<body>
<header><h1>{e(data.title)}</h1><div class="sub">{" &middot; ".join(sub)}</div></header>
<nav>{nav}</nav>
<main>
{body}
</main>
{scripts}
</body>
</html>
"""


# The page may use only what it carries inline: no request can leave it, even by a bug.
_CSP = (
    "default-src 'none'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; img-src data:; "
    "connect-src 'none'"
)

# First script of the page: records errors for anyone checking the page (the browser test reads
# window.reportErrors) and still passes them on to the console.
_ERROR_CAPTURE_JS = """
window.reportErrors = [];
window.addEventListener("error", function (ev) {
  var what = ev.message || (ev.target && (ev.target.src || ev.target.href)) || "resource failed to load";
  window.reportErrors.push("error: " + what);
}, true);
window.addEventListener("unhandledrejection", function (ev) {
  window.reportErrors.push("unhandled rejection: " + (ev.reason && ev.reason.message || ev.reason));
});
(function () {
  var original = console.error;
  console.error = function () {
    window.reportErrors.push("console.error: " + Array.prototype.map.call(arguments, String).join(" "));
    return original.apply(console, arguments);
  };
})();
"""


def _section_run_info(data: ReportData) -> str:
    if not data.run_info:
        return empty("No run information was recorded for this run.")
    return kv_table(data.run_info)


def _section_latents(data: ReportData, limits: ReportLimits) -> str:
    if data.latents_2d is None:
        return empty("No latent table for this run (the model has not been trained yet).")
    z = np.asarray(data.latents_2d, dtype=np.float64)
    if z.ndim != 2 or len(z) == 0:
        return empty(f"The latent table has an unusable shape {z.shape}.")
    note = data.latent_note or ""
    if z.shape[1] != 2:
        share = explained_share_2d(z)
        z = pca_2d(z)
        note = note or (
            f"Projection on the two principal directions through the hub "
            f"({share[0]:.0%} and {share[1]:.0%} of the squared latent norm)."
        )
    ids = (
        [str(s) for s in data.latent_ids] if data.latent_ids is not None else [f"#{i}" for i in range(len(z))]
    )
    if len(ids) != len(z):
        return empty(f"The latent table has {len(z)} rows but {len(ids)} shape ids were given.")
    finite = np.isfinite(z).all(axis=1)
    idx = np.flatnonzero(finite)
    extra = []
    if (~finite).any():
        extra.append(f"{int((~finite).sum())} shapes with non-finite codes are not drawn.")
    if len(idx) > limits.max_scatter_points:
        idx = np.sort(np.random.default_rng(0).choice(idx, limits.max_scatter_points, replace=False))
        extra.append(f"A random {limits.max_scatter_points} of {int(finite.sum())} shapes are drawn.")
    svg = svg_scatter(z[idx], [ids[i] for i in idx])
    caption = " ".join(
        x
        for x in [
            f"{len(z)} shapes; hover a point for its shape id; the star is the hub (z = 0).",
            note,
            *extra,
        ]
        if x
    )
    return f'<figure>{svg}<figcaption class="caption">{html.escape(caption)}</figcaption></figure>'


def _section_losses(data: ReportData, limits: ReportLimits) -> str:
    if not data.loss_curves:
        return empty("No loss curves for this run (no training happened).")
    series: list[tuple[str, np.ndarray]] = []
    notes = []
    for name, pts in data.loss_curves.items():
        a = np.asarray(list(pts), dtype=np.float64).reshape(-1, 2)
        if len(a) > limits.max_curve_points:
            stride = math.ceil(len(a) / limits.max_curve_points)
            keep = np.unique(np.r_[np.arange(0, len(a), stride), len(a) - 1])
            notes.append(f"{name}: every {stride}th of {len(a)} points shown.")
            a = a[keep]
        series.append((str(name), a))
    if not any(np.isfinite(a).all(axis=1).any() for _, a in series):
        return empty("The loss curves hold no finite values.")
    svg = svg_lines(series, xlabel="step", ylabel="loss")
    last = ", ".join(
        f"{name} {fmt(a[np.isfinite(a[:, 1])][-1, 1])} at step {fmt(a[np.isfinite(a[:, 1])][-1, 0])}"
        for name, a in series
        if np.isfinite(a[:, 1]).any()
    )
    caption = " ".join([f"Last values: {last}." if last else "", *notes]).strip()
    return f'<figure>{svg}<figcaption class="caption">{html.escape(caption)}</figcaption></figure>'


def _section_volume(data: ReportData) -> str:
    if data.volume_plot_png is None:
        return empty("No volume-ratio plot for this run.")
    return figure(
        data.volume_plot_png, "Enclosed volume along the interpolation, relative to the start shape."
    )


def _section_images(data: ReportData) -> str:
    if not data.images:
        return empty("No correspondence renderings for this run.")
    figs = "".join(figure(img, caption) for caption, img in data.images)
    return f'<div class="gallery">{figs}</div>'


def _section_tables(data: ReportData) -> str:
    if not data.tables:
        return empty("No metrics were computed for this run.")
    return "".join(f"<h3>{html.escape(str(title))}</h3>{table_any(t)}" for title, t in data.tables)


def _section_failures(data: ReportData) -> str:
    if not data.failures:
        return empty("No failures: every shape went through.")
    rows = [dict(f) for f in data.failures]
    cols = ["source", "reason"] + [
        k for k in dict.fromkeys(k for r in rows for k in r) if k not in ("source", "reason")
    ]
    count = "1 shape was" if len(rows) == 1 else f"{len(rows)} shapes were"
    return f"<p>{count} quarantined.</p>" + html_table(cols, [[r.get(c, "") for c in cols] for r in rows])


def _section_assets(data: ReportData, limits: ReportLimits) -> tuple[str, str, bool]:
    """The viewer's HTML, the embedded JSON, and whether any asset made it in."""
    if not data.assets:
        return empty("No assets for this run (the asset stage has not run)."), "", False
    embedded, problems = [], []
    for entry in list(data.assets)[: limits.max_assets]:
        name = str(entry.get("name") or Path(str(entry.get("path", "asset"))).stem)
        try:
            embedded.append(_embed_asset(name, entry, limits))
        except Exception as exc:  # one bad asset must not cost the whole report; the page names it
            problems.append(f"{name}: {exc}")
    notes = []
    skipped = [str(a.get("name") or a.get("path")) for a in list(data.assets)[limits.max_assets :]]
    if skipped:
        notes.append(
            f"Only the first {limits.max_assets} of {len(data.assets)} assets are embedded; not shown: "
            + ", ".join(skipped)
            + "."
        )
    notes.append(
        f"Meshes over {limits.max_faces} faces are simplified and point clouds over "
        f"{limits.max_points} points subsampled for the page; the asset files are full size."
    )
    note_html = "".join(f'<p class="note">{html.escape(n)}</p>' for n in notes)
    problem_html = ""
    if problems:
        problem_html = (
            "<p>Assets that could not be embedded:</p><ul>"
            + "".join(f"<li>{html.escape(p)}</li>" for p in problems)
            + "</ul>"
        )
    if not embedded:
        return empty("None of the assets could be embedded.") + problem_html + note_html, "", False
    options = "".join(f"<option>{html.escape(a['name'])}</option>" for a in embedded)
    viewer = (
        f'<div id="viewer"><div class="viewer-bar"><label>Asset <select>{options}</select></label>'
        '<label><input type="checkbox" class="viewer-flat"> flat shading</label>'
        f'<span class="viewer-info"></span><span class="viewer-status">Loading the viewer...</span></div>'
        f'<div class="viewer-canvas"></div></div>'
    )
    payload = json.dumps({"assets": embedded}, separators=(",", ":")).replace("<", "\\u003c")
    return viewer + problem_html + note_html, payload, True


def _embed_asset(name: str, entry: Mapping[str, Any], limits: ReportLimits) -> dict[str, Any]:
    """One asset as the viewer's JSON: base64 float32 positions, uint32 faces (or None), uint8 RGB."""
    if "vertices" in entry:
        verts = np.asarray(entry["vertices"], dtype=np.float64)
        faces = None if entry.get("faces") is None else np.asarray(entry["faces"], dtype=np.int64)
        colors = None if entry.get("colors") is None else np.asarray(entry["colors"])
        source = name
    elif entry.get("path"):
        source = str(entry["path"])
        verts, faces, colors = _load_mesh_file(Path(source))
    else:
        raise ValueError("entry has neither 'path' nor 'vertices'")
    if verts.ndim != 2 or verts.shape[1] != 3 or len(verts) == 0:
        raise InvalidMeshError(source, f"vertices must be a non-empty (V, 3) array, got {verts.shape}")
    if not np.isfinite(verts).all():
        raise InvalidMeshError(source, "non-finite vertex coordinates")
    if faces is not None and len(faces) == 0:
        faces = None
    if faces is not None and (
        faces.ndim != 2 or faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= len(verts)
    ):
        raise InvalidMeshError(source, f"faces must be (F, 3) indices below {len(verts)}")
    if colors is None:
        colors = np.tile(np.array(_DEFAULT_RGB, np.uint8), (len(verts), 1))
    colors = np.asarray(colors)
    if colors.shape[0] != len(verts) or colors.ndim != 2 or colors.shape[1] not in (3, 4):
        raise InvalidMeshError(source, f"colors must be (V, 3|4) for V={len(verts)}, got {colors.shape}")
    if colors.dtype.kind == "f":
        colors = np.round(np.clip(colors, 0, 1) * 255)
    colors = colors[:, :3].astype(np.uint8)

    note = ""
    if faces is not None and len(faces) > limits.max_faces:
        n0 = len(faces)
        verts, faces, colors = _simplify(verts, faces, colors, limits.max_faces)
        note = f"simplified from {n0} faces for the page"
    elif faces is None and len(verts) > limits.max_points:
        n0 = len(verts)
        keep = np.sort(np.random.default_rng(0).choice(n0, limits.max_points, replace=False))
        verts, colors = verts[keep], colors[keep]
        note = f"{limits.max_points} of {n0} points shown"
    return {
        "name": name,
        "n_vertices": int(len(verts)),
        "n_faces": 0 if faces is None else int(len(faces)),
        "positions": b64(verts.astype("<f4")),
        "faces": None if faces is None else b64(faces.astype("<u4")),
        "colors": b64(colors),
        "note": note,
    }


def _load_mesh_file(path: Path) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """(vertices (V,3), faces (F,3) or None for a point cloud, colors (V,3|4) uint8 or None)."""
    geom = read_geometry(path, colors=True)
    return geom.vertices, (geom.faces if len(geom.faces) else None), geom.colors


def _simplify(verts: np.ndarray, faces: np.ndarray, colors: np.ndarray, max_faces: int):
    """Quadric simplification to about max_faces; colours follow from the nearest original vertex."""
    import fast_simplification
    from scipy.spatial import cKDTree

    reduction = 1.0 - max_faces / len(faces)
    v2, f2 = fast_simplification.simplify(verts.astype(np.float32), faces.astype(np.int32), reduction)
    v2 = np.asarray(v2, np.float64)
    f2 = np.asarray(f2, np.int64)
    if len(f2) > max_faces:  # the simplifier may stop a little short of its target
        f2 = f2[np.sort(np.random.default_rng(0).choice(len(f2), max_faces, replace=False))]
    _, nearest = cKDTree(verts).query(v2)
    return v2, f2, colors[nearest]


