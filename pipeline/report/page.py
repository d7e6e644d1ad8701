"""The HTML report page, with an interactive 3D viewer of the assets, and its data files beside it.

`write_report(path, data)` turns a plain `ReportData` into `report.html` and, beside it, the folder
`report_data/` (`data_folder`). The page inlines what it always shows (CSS, the three.js bundle from
`report_assets/`, the summary, metrics, charts, images as base64), and no mesh and no table row: of its
parts only the latent scatter grows with the catalog, to `ReportLimits.max_scatter_points`. The asset
table (`rows_NNNN.js`, a page of rows each) and the 3D viewer's meshes and views (`meshes_NNNN.js`,
`views_NNNN.js`) are data files the page loads when the user opens that page or view.
They are classic scripts calling `ShapeFlowData.put`, which a page opened from file:// may load (Chromium
refuses file:// pages a fetch() or XHR of their siblings); the page's CSP allows scripts from file: and
from its own origin only, and nothing is fetched from the network. Its only links are to the output files
beside it (relative hrefs). Every section is optional: a section without data says so instead of breaking
the page, and an unreadable image or mesh is named in the page, not raised.
"""

from __future__ import annotations

import datetime as _dt
import html
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.files import atomic_write
from pipeline.outputs import sweep
from pipeline.report.charts import svg_lines, svg_scatter
from pipeline.report.data import ReportData, ReportLimits, explained_share_2d, pca_2d
from pipeline.report.tables import (
    asset_table,
    empty,
    figure,
    fmt,
    html_table,
    kv_table,
    link_list,
    read_script,
    table_any,
)
from pipeline.report.viewer import ViewerData, section_viewer

ASSETS_DIR = Path(__file__).parents[1] / "report_assets"
THREE_BUNDLE = ASSETS_DIR / "three_bundle.min.js"
VIEWER_JS = ASSETS_DIR / "report_viewer.js"
TABLES_JS = ASSETS_DIR / "report_tables.js"
LOADER_JS = ASSETS_DIR / "report_loader.js"
REPORT_CSS = ASSETS_DIR / "report.css"
DATA_FOLDER = "{stem}_data"  # beside the page: report.html -> report_data/


@dataclass(frozen=True)
class RenderedReport:
    """The page's HTML and its data files: {name inside the data folder: the file's text}."""

    page: str
    files: dict[str, str] = field(default_factory=dict)


def data_folder(page: Path | str) -> Path:
    """The folder of the page's data files, beside it (report.html -> report_data/)."""
    page = Path(page)
    return page.with_name(DATA_FOLDER.format(stem=page.stem))


def write_report(path: Path | str, data: ReportData, limits: ReportLimits | None = None) -> Path:
    """Write the page for `data` to `path` and its data files to `data_folder(path)`, each atomically (the
    data first, the page last); files of an earlier page that this one does not use are removed, and the
    folder with them when it is left empty. Returns the path of the page."""
    path = Path(path)
    folder = data_folder(path)
    rendered = render_report(data, limits, folder.name)
    written = {Path(os.path.abspath(atomic_write(folder / name, text))) for name, text in rendered.files.items()}
    sweep(folder, written)
    if folder.is_dir() and not any(folder.iterdir()):
        folder.rmdir()
    return atomic_write(path, rendered.page)


def report_files(path: Path | str) -> list[Path]:
    """The files of the page at `path`: the page and its data files (what `write_report` left there)."""
    folder = data_folder(path)
    return [Path(path), *sorted(p for p in folder.rglob("*") if p.is_file())] if folder.is_dir() else [Path(path)]


def render_report_html(data: ReportData, limits: ReportLimits | None = None) -> str:
    """The report page's HTML (its data files: `render_report`)."""
    return render_report(data, limits).page


def render_report(data: ReportData, limits: ReportLimits | None = None, folder: str = "report_data") -> RenderedReport:
    """The report page and its data files (what `write_report` writes; `folder`: the data folder's name,
    relative to the page)."""
    limits = limits or ReportLimits()
    viewer = section_viewer(data, limits)
    table_html, table_config, files = _section_asset_table(data, viewer)
    files = {**files, **viewer.files}
    sections = [
        ("run", "Run", _section_run_info(data)),
        ("latent", "Latent space", _section_latents(data, limits)),
        ("loss", "Loss curves", _section_losses(data, limits)),
        ("volume", "Volume ratio", _section_volume(data)),
        ("correspondence", "Correspondence", _section_images(data) + _section_correspondence_error(data)),
        ("metrics", "Metrics", _section_tables(data)),
        ("library", "Asset library", table_html),
        ("failures", "Failures", _section_failures(data)),
        ("viewer", "3D viewer", viewer.html),
    ]

    e = html.escape
    nav = "".join(f'<a href="#sec-{sid}">{e(name)}</a>' for sid, name, _ in sections)
    body = "\n".join(
        f'<section id="sec-{sid}"><h2>{e(name)}</h2>\n{content}\n</section>' for sid, name, content in sections
    )
    generated = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
    sub = [f"catalog <b>{e(str(data.catalog))}</b>"] if data.catalog else []
    sub.append(f"generated {generated}")
    config = {"data": f"{folder}/", "rows": table_config, "viewer": viewer.config or None}
    config_json = json.dumps(config, separators=(",", ":")).replace("<", "\\u003c")
    scripts = ""
    if files:
        scripts += (
            f'<script type="application/json" id="report-config">{config_json}</script>\n'
            f"<script>{read_script(LOADER_JS)}</script>\n"
        )
    if table_config:
        scripts += f"<script>{read_script(TABLES_JS)}</script>\n"
    if viewer.config:
        scripts += f"<script>{read_script(THREE_BUNDLE)}</script>\n<script>{read_script(VIEWER_JS)}</script>\n"
    page = f"""<!DOCTYPE html>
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
{scripts}</body>
</html>
"""
    return RenderedReport(page, files)


# The page may use only what it carries inline and the scripts of its data folder (file:, or its own origin
# when it is served): no request can leave the machine, even by a bug.
_CSP = (
    "default-src 'none'; script-src 'unsafe-inline' 'self' file:; style-src 'unsafe-inline'; img-src data:; "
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
    files = f"<h3>Files</h3>{link_list(data.links)}" if data.links else ""
    if not data.run_info:
        return empty("No run information was recorded for this run.") + files
    return kv_table(data.run_info) + files


def _section_asset_table(data: ReportData, viewer: ViewerData) -> tuple[str, dict | None, dict[str, str]]:
    if not data.asset_table:
        return empty("No asset library yet (the asset stage has not run)."), None, {}
    return asset_table(list(data.asset_table), viewer.view_of)


def _section_correspondence_error(data: ReportData) -> str:
    """The dense correspondence error against ground truth (a table, and the cumulative curves)."""
    record = data.correspondence_error
    if not record:
        return ""
    thresholds = sorted({t for v in record.values() for t in v.get("within", {})}, key=float)
    rows = [
        [method, v.get("mean_error"), *(v.get("within", {}).get(t) for t in thresholds)] for method, v in record.items()
    ]
    table = html_table(
        ["map", "mean error (share of the diagonal)", *(f"within {float(t):.0%}" for t in thresholds)], rows
    )
    curves = [(m, np.c_[v["curve"]["threshold"], v["curve"]["share"]]) for m, v in record.items() if v.get("curve")]
    chart = ""
    if curves:
        svg = svg_lines(curves, "error (share of the diagonal)", "share of vertices within", chart_id="corr-error")
        chart = f'<figure>{svg}<figcaption class="caption">Cumulative correspondence error.</figcaption></figure>'
    return f"<h3>Correspondence error against ground truth</h3>{table}{chart}"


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
    ids = [str(s) for s in data.latent_ids] if data.latent_ids is not None else [f"#{i}" for i in range(len(z))]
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
        x for x in [f"{len(z)} shapes; hover a point for its shape id; the star is the hub (z = 0).", note, *extra] if x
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
    return figure(data.volume_plot_png, "Enclosed volume along the interpolation, relative to the start shape.")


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
