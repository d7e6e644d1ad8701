"""The HTML run report: one self-contained page per run, with an interactive 3D viewer of the assets.

`write_report(out_dir, data)` turns a plain `ReportData` into `out_dir/report.html`. Everything the page
needs is inlined (CSS, the three.js bundle from `report_assets/`, images as base64, meshes as JSON), so it
opens from file:// and loads nothing from the network. Every section is optional: a section without data
says so instead of breaking the page, and an unreadable image or mesh is named in the page, not raised.

Helpers the flows use to make the data: `pca_2d` (latent table -> 2D, hub at the origin),
`render_colored_points_png` (a 3D scatter image, e.g. shapes coloured by canonical coordinates) and
`coords_to_rgb` (positions -> colours).
"""

from __future__ import annotations

import base64
import dataclasses
import datetime as _dt
import html
import io
import json
import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import InvalidMeshError, ShapeFlowError

ASSETS_DIR = Path(__file__).with_name("report_assets")
THREE_BUNDLE = ASSETS_DIR / "three_bundle.min.js"
VIEWER_JS = ASSETS_DIR / "report_viewer.js"
REPORT_CSS = ASSETS_DIR / "report.css"

# Colours of the SVG charts (matplotlib's tab10), cycled per series.
_PALETTE = (
    "#1f77b4",
    "#ff7f0e",
    "#2ca02c",
    "#d62728",
    "#9467bd",
    "#8c564b",
    "#e377c2",
    "#7f7f7f",
    "#bcbd22",
    "#17becf",
)
_DEFAULT_RGB = (150, 156, 166)  # shown for meshes that carry no colours


@dataclass(frozen=True)
class ReportLimits:
    """Caps that keep report.html small enough to open quickly (a few MB at the defaults)."""

    max_assets: int = 12
    """Assets embedded in the 3D viewer; the rest are listed by name only."""
    max_faces: int = 20_000
    """Faces per embedded mesh; larger meshes are simplified (fast-simplification) to about this many."""
    max_points: int = 50_000
    """Points per embedded point cloud (an asset without faces); larger clouds are subsampled."""
    max_curve_points: int = 2_000
    """Points drawn per loss curve; longer curves show every k-th point (the last one always)."""
    max_scatter_points: int = 5_000
    """Shapes drawn in the latent scatter; a larger table shows a seeded random subset."""

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> ReportLimits:
        """Build from a plain dict; unknown keys are an error that lists the valid ones."""
        valid = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(values) - set(valid))
        if unknown:
            raise ShapeFlowError(f"ReportLimits: unknown keys {unknown}; valid keys are {valid}")
        return cls(**dict(values))


@dataclass
class ReportData:
    """What one run's report shows. Every field is optional; a missing section says so in the page.

    Paths may be str or Path. Images may be given as a path or as the encoded bytes (PNG or JPEG).
    """

    title: str = "ShapeFlow run report"
    catalog: str | None = None
    """Catalog name, shown under the title."""
    run_info: Mapping[str, Any] | None = None
    """Times, config summary, stage states: scalars, nested dicts (sub-tables), lists of dicts (tables)."""
    latents_2d: np.ndarray | None = None
    """(N, 2) latent codes projected by `pca_2d`; an (N, c) table with c > 2 is projected here."""
    latent_ids: Sequence[str] | None = None
    """N shape ids, row order of `latents_2d` (tooltips of the scatter)."""
    latent_note: str | None = None
    """Caption under the scatter (e.g. explained variance)."""
    loss_curves: Mapping[str, Sequence[tuple[float, float]]] | None = None
    """{series name: [(step, value), ...]}, e.g. {"train": ..., "validation": ...}."""
    volume_plot_png: Path | str | bytes | None = None
    """The volume-ratio plot along an interpolation, as an image."""
    images: Sequence[tuple[str, Path | str | bytes]] = field(default_factory=list)
    """[(caption, image)] correspondence renderings (shapes coloured by canonical coordinates)."""
    tables: Sequence[tuple[str, Any]] = field(default_factory=list)
    """[(title, table)]: a markdown pipe table (str), a list of dicts, or a list of rows (header first)."""
    failures: Sequence[Mapping[str, Any]] = field(default_factory=list)
    """Quarantined shapes: dicts with at least `source` and `reason` (other keys become columns)."""
    assets: Sequence[Mapping[str, Any]] = field(default_factory=list)
    """3D viewer entries: {"name", "path"} to a GLB/PLY/OBJ mesh or point cloud, or {"name", "vertices",
    "faces", "colors"} arrays ((V,3) float, (F,3) int or None, (V,3|4) uint8 or None)."""


# ----------------------------------------------------------------------------------------------------
# Helpers for the data


def pca_2d(latents: np.ndarray, center: bool = False) -> np.ndarray:
    """Project latent codes (N, c) onto their two principal directions -> (N, 2).

    By default the principal directions are those of the uncentred table (the best 2D subspace through
    the origin), so the hub z = 0 maps exactly to (0, 0) and each point's distance from the origin is at
    most its latent norm, the deformation magnitude of its leg to the hub. `center=True` gives textbook
    PCA about the mean. Signs are fixed (the largest loading of each axis is positive) so reruns agree.
    A table with fewer than 2 rows or columns is zero-padded.
    """
    z = np.asarray(latents, dtype=np.float64)
    if z.ndim != 2:
        raise ValueError(f"pca_2d: latents must be (N, c), got shape {z.shape}")
    n, c = z.shape
    out = np.zeros((n, 2))
    if n == 0 or c == 0:
        return out
    if center:
        z = z - z.mean(axis=0)
    _, _, vt = np.linalg.svd(z, full_matrices=False)
    k = min(2, vt.shape[0])
    axes = vt[:k]
    signs = np.sign(axes[np.arange(k), np.argmax(np.abs(axes), axis=1)])
    axes = axes * np.where(signs == 0, 1.0, signs)[:, None]
    out[:, :k] = z @ axes.T
    return out


def explained_share_2d(latents: np.ndarray) -> tuple[float, float]:
    """Share of the (uncentred) squared norm of a latent table (N, c) on each of the two `pca_2d` axes."""
    z = np.asarray(latents, dtype=np.float64)
    s = np.linalg.svd(z, compute_uv=False) ** 2 if z.size else np.zeros(0)
    total = float(s.sum())
    if total <= 0:
        return (0.0, 0.0)
    s = np.concatenate([s, np.zeros(2)])
    return (float(s[0] / total), float(s[1] / total))


def coords_to_rgb(
    coords: np.ndarray, lo: np.ndarray | None = None, hi: np.ndarray | None = None
) -> np.ndarray:
    """Colour points (N, 3) by position: x, y, z scaled from [lo, hi] (default: their bounding box) to
    red, green, blue -> (N, 3) uint8. With the same lo/hi for every shape, points that correspond in
    canonical space get the same colour."""
    x = np.asarray(coords, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"coords_to_rgb: coords must be (N, 3), got shape {x.shape}")
    lo = x.min(axis=0) if lo is None else np.asarray(lo, dtype=np.float64)
    hi = x.max(axis=0) if hi is None else np.asarray(hi, dtype=np.float64)
    span = np.where(hi - lo > 0, hi - lo, 1.0)
    return np.round(np.clip((x - lo) / span, 0.0, 1.0) * 255).astype(np.uint8)


def render_colored_points_png(
    points: np.ndarray,
    colors: np.ndarray,
    path: Path | str,
    title: str = "",
    elev: float = 20.0,
    azim: float = -60.0,
    point_size: float = 2.0,
    max_points: int = 30_000,
    size_px: int = 720,
) -> Path:
    """Render points (N, 3) with colours (N, 3|4) uint8 as a 3D scatter PNG at `path` (written
    atomically); returns the path. Axes have equal scale; more than `max_points` points are drawn as a
    seeded random subset (matplotlib's 3D scatter slows down past that)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    p = np.asarray(points, dtype=np.float64)
    c = np.asarray(colors)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"render_colored_points_png({path}): points must be (N, 3), got {p.shape}")
    if c.ndim != 2 or c.shape[0] != p.shape[0] or c.shape[1] not in (3, 4):
        raise ValueError(
            f"render_colored_points_png({path}): colors must be (N, 3|4) for N={len(p)}, got {c.shape}"
        )
    if len(p) > max_points:
        keep = np.sort(np.random.default_rng(0).choice(len(p), max_points, replace=False))
        p, c = p[keep], c[keep]
    rgba = c.astype(np.float64) / 255.0 if c.dtype.kind in "ui" or c.max(initial=0) > 1 else c

    dpi = 100
    fig = Figure(figsize=(size_px / dpi, size_px / dpi), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(projection="3d")
    if len(p):
        ax.scatter(p[:, 0], p[:, 1], p[:, 2], c=rgba[:, :3], s=point_size, depthshade=False, linewidths=0)
        mid = (p.max(axis=0) + p.min(axis=0)) / 2
        half = max(float((p.max(axis=0) - p.min(axis=0)).max()) / 2, 1e-9)
        ax.set_xlim(mid[0] - half, mid[0] + half)
        ax.set_ylim(mid[1] - half, mid[1] + half)
        ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.view_init(elev=elev, azim=azim)
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")
    if title:
        ax.set_title(title)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return _atomic_write(Path(path), buf.getvalue())


# ----------------------------------------------------------------------------------------------------
# The page


def write_report(out_dir: Path | str, data: ReportData, limits: ReportLimits | None = None) -> Path:
    """Write `out_dir/report.html` (self-contained, atomic) for `data`; returns its path."""
    limits = limits or ReportLimits()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    page = render_report_html(data, limits)
    return _atomic_write(out_dir / "report.html", page.encode("utf-8"))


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
            f"<script>{_read_script(THREE_BUNDLE)}</script>\n"
            f"<script>{_read_script(VIEWER_JS)}</script>"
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
        return _empty("No run information was recorded for this run.")
    return _kv_table(data.run_info)


def _section_latents(data: ReportData, limits: ReportLimits) -> str:
    if data.latents_2d is None:
        return _empty("No latent table for this run (the model has not been trained yet).")
    z = np.asarray(data.latents_2d, dtype=np.float64)
    if z.ndim != 2 or len(z) == 0:
        return _empty(f"The latent table has an unusable shape {z.shape}.")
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
        return _empty(f"The latent table has {len(z)} rows but {len(ids)} shape ids were given.")
    finite = np.isfinite(z).all(axis=1)
    idx = np.flatnonzero(finite)
    extra = []
    if (~finite).any():
        extra.append(f"{int((~finite).sum())} shapes with non-finite codes are not drawn.")
    if len(idx) > limits.max_scatter_points:
        idx = np.sort(np.random.default_rng(0).choice(idx, limits.max_scatter_points, replace=False))
        extra.append(f"A random {limits.max_scatter_points} of {int(finite.sum())} shapes are drawn.")
    svg = _svg_scatter(z[idx], [ids[i] for i in idx])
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
        return _empty("No loss curves for this run (no training happened).")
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
        return _empty("The loss curves hold no finite values.")
    svg = _svg_lines(series, xlabel="step", ylabel="loss")
    last = ", ".join(
        f"{name} {_fmt(a[np.isfinite(a[:, 1])][-1, 1])} at step {_fmt(a[np.isfinite(a[:, 1])][-1, 0])}"
        for name, a in series
        if np.isfinite(a[:, 1]).any()
    )
    caption = " ".join([f"Last values: {last}." if last else "", *notes]).strip()
    return f'<figure>{svg}<figcaption class="caption">{html.escape(caption)}</figcaption></figure>'


def _section_volume(data: ReportData) -> str:
    if data.volume_plot_png is None:
        return _empty("No volume-ratio plot for this run.")
    return _figure(
        data.volume_plot_png, "Enclosed volume along the interpolation, relative to the start shape."
    )


def _section_images(data: ReportData) -> str:
    if not data.images:
        return _empty("No correspondence renderings for this run.")
    figs = "".join(_figure(img, caption) for caption, img in data.images)
    return f'<div class="gallery">{figs}</div>'


def _section_tables(data: ReportData) -> str:
    if not data.tables:
        return _empty("No metrics were computed for this run.")
    return "".join(f"<h3>{html.escape(str(title))}</h3>{_table_any(t)}" for title, t in data.tables)


def _section_failures(data: ReportData) -> str:
    if not data.failures:
        return _empty("No failures: every shape went through.")
    rows = [dict(f) for f in data.failures]
    cols = ["source", "reason"] + [
        k for k in dict.fromkeys(k for r in rows for k in r) if k not in ("source", "reason")
    ]
    count = "1 shape was" if len(rows) == 1 else f"{len(rows)} shapes were"
    return f"<p>{count} quarantined.</p>" + _html_table(cols, [[r.get(c, "") for c in cols] for r in rows])


def _section_assets(data: ReportData, limits: ReportLimits) -> tuple[str, str, bool]:
    """The viewer's HTML, the embedded JSON, and whether any asset made it in."""
    if not data.assets:
        return _empty("No assets for this run (the asset stage has not run)."), "", False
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
        return _empty("None of the assets could be embedded.") + problem_html + note_html, "", False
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
        "positions": _b64(verts.astype("<f4")),
        "faces": None if faces is None else _b64(faces.astype("<u4")),
        "colors": _b64(colors),
        "note": note,
    }


def _load_mesh_file(path: Path) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """(vertices (V,3), faces (F,3) or None for a point cloud, colors (V,3|4) uint8 or None)."""
    import trimesh

    if not path.is_file():
        raise InvalidMeshError(str(path), "file not found")
    try:
        loaded = trimesh.load(str(path), process=False)
        if isinstance(loaded, trimesh.Scene):
            geoms = list(loaded.geometry.values())
            if geoms and all(isinstance(g, trimesh.PointCloud) for g in geoms):
                loaded = trimesh.PointCloud(
                    np.concatenate([g.vertices for g in geoms]),
                    colors=np.concatenate([g.colors for g in geoms]),
                )
            else:
                # Bakes node transforms into one mesh, keeping vertex colours and vertex order per part.
                loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types on bad files; name the file either way
        raise InvalidMeshError(str(path), f"cannot read: {exc}") from exc
    if isinstance(loaded, trimesh.PointCloud):
        colors = (
            np.asarray(loaded.colors) if len(getattr(loaded, "colors", [])) == len(loaded.vertices) else None
        )
        return np.asarray(loaded.vertices, np.float64), None, colors
    if not isinstance(loaded, trimesh.Trimesh):
        raise InvalidMeshError(str(path), f"not a mesh or point cloud ({type(loaded).__name__})")
    colors = None
    kind = loaded.visual.kind
    if kind in ("vertex", "face"):
        colors = np.asarray(loaded.visual.vertex_colors)
    elif kind == "texture":
        colors = np.asarray(loaded.visual.to_color().vertex_colors)
    return np.asarray(loaded.vertices, np.float64), np.asarray(loaded.faces, np.int64), colors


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


# ----------------------------------------------------------------------------------------------------
# SVG charts


def _nice_ticks(lo: float, hi: float, n: int = 6) -> list[float]:
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return [lo]
    raw = (hi - lo) / max(n - 1, 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw)
    start = math.ceil(lo / step - 1e-9) * step
    return [round(start + i * step, 12) for i in range(int((hi - start) / step + 1e-9) + 1)]


def _svg_scatter(z: np.ndarray, ids: Sequence[str], width: int = 640, height: int = 520) -> str:
    """Equal-scale scatter of (N, 2) points with tooltips, the origin (hub) marked by a star."""
    m = dict(left=56, right=18, top=14, bottom=44)
    pts = np.vstack([z, np.zeros((1, 2))])  # the hub is always in view
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    span = max(float((hi - lo).max()), 1e-12) * 1.08
    mid = (lo + hi) / 2
    pw, ph = width - m["left"] - m["right"], height - m["top"] - m["bottom"]
    scale = min(pw, ph) / span  # same pixels per unit on both axes: distances in the plot are faithful
    x0, x1 = mid[0] - pw / scale / 2, mid[0] + pw / scale / 2
    y0, y1 = mid[1] - ph / scale / 2, mid[1] + ph / scale / 2

    def sx(x):
        return m["left"] + (x - x0) * scale

    def sy(y):
        return m["top"] + ph - (y - y0) * scale

    out = [
        f'<svg class="chart" id="latent-scatter" xmlns="http://www.w3.org/2000/svg" width="{width}" '
        f'height="{height}" viewBox="0 0 {width} {height}">'
    ]
    out += _svg_axes(
        _nice_ticks(x0, x1), _nice_ticks(y0, y1), sx, sy, x0, x1, y0, y1, "PC 1", "PC 2", width, height, m
    )
    for (x, y), sid in zip(z, ids, strict=True):
        out.append(
            f'<circle class="pt" cx="{sx(x):.1f}" cy="{sy(y):.1f}" r="4" fill="{_PALETTE[0]}" '
            f'fill-opacity="0.75"><title>{html.escape(sid)} ({_fmt(x)}, {_fmt(y)})</title></circle>'
        )
    hx, hy = sx(0.0), sy(0.0)
    star = " ".join(
        f"{hx + r * math.sin(k * math.pi / 5):.1f},{hy - r * math.cos(k * math.pi / 5):.1f}"
        for k, r in zip(range(10), [9, 3.8] * 5, strict=True)
    )
    out.append(
        f'<polygon id="hub-marker" points="{star}" fill="#d62728" stroke="#fff" stroke-width="0.8">'
        f"<title>hub (z = 0)</title></polygon>"
    )
    out.append(f'<text x="{hx + 10:.1f}" y="{hy - 8:.1f}" fill="#d62728">hub</text>')
    out.append("</svg>")
    return "".join(out)


def _svg_lines(
    series: list[tuple[str, np.ndarray]], xlabel: str, ylabel: str, width: int = 720, height: int = 380
) -> str:
    """Line chart of several (K, 2) series; log y when all values are positive and span > 1.5 decades."""
    m = dict(left=64, right=130, top=14, bottom=44)
    allp = np.vstack([a[np.isfinite(a).all(axis=1)] for _, a in series])
    ys = allp[:, 1]
    log = bool((ys > 0).all() and ys.max() / ys.min() > 10**1.5)
    fy = np.log10 if log else (lambda v: v)
    x0, x1 = float(allp[:, 0].min()), float(allp[:, 0].max())
    if x1 <= x0:
        x0, x1 = x0 - 1, x1 + 1
    ty = fy(ys)
    y0, y1 = float(ty.min()), float(ty.max())
    pad = (y1 - y0) * 0.05 or abs(y0) * 0.1 or 1.0
    y0, y1 = y0 - pad, y1 + pad
    pw, ph = width - m["left"] - m["right"], height - m["top"] - m["bottom"]

    def sx(x):
        return m["left"] + (x - x0) / (x1 - x0) * pw

    def sy(y):
        return m["top"] + ph - (y - y0) / (y1 - y0) * ph

    if log:
        yt = [float(k) for k in range(math.ceil(y0), math.floor(y1) + 1)]
        if len(yt) < 2:
            yt = _nice_ticks(y0, y1)
        ylab = [f"1e{int(t)}" if float(t).is_integer() else _fmt(10**t) for t in yt]
    else:
        yt = _nice_ticks(y0, y1)
        ylab = None
    out = [
        f'<svg class="chart" id="loss-chart" xmlns="http://www.w3.org/2000/svg" width="{width}" '
        f'height="{height}" viewBox="0 0 {width} {height}">'
    ]
    out += _svg_axes(
        _nice_ticks(x0, x1),
        yt,
        sx,
        sy,
        x0,
        x1,
        y0,
        y1,
        xlabel,
        ylabel + (" (log scale)" if log else ""),
        width,
        height,
        m,
        ylab,
    )
    for k, (name, a) in enumerate(series):
        color = _PALETTE[k % len(_PALETTE)]
        ok = np.isfinite(a).all(axis=1) & (a[:, 1] > 0 if log else True)
        # A non-finite value breaks the line instead of being bridged.
        runs = np.split(np.arange(len(a)), np.flatnonzero(~ok))
        for run in runs:
            run = run[ok[run]]
            if len(run) >= 2:
                pts = " ".join(f"{sx(a[i, 0]):.1f},{sy(fy(a[i, 1])):.1f}" for i in run)
                out.append(f'<polyline fill="none" stroke="{color}" stroke-width="1.6" points="{pts}"/>')
        if ok.sum() <= 60:  # sparse series (validation) get markers so single points show
            out += [
                f'<circle cx="{sx(a[i, 0]):.1f}" cy="{sy(fy(a[i, 1])):.1f}" r="2.6" fill="{color}">'
                f"<title>{html.escape(name)} step {_fmt(a[i, 0])}: {_fmt(a[i, 1])}</title></circle>"
                for i in np.flatnonzero(ok)
            ]
        ly = m["top"] + 14 + 18 * k
        lx = width - m["right"] + 12
        out.append(
            f'<line x1="{lx}" y1="{ly - 4}" x2="{lx + 18}" y2="{ly - 4}" stroke="{color}" stroke-width="2"/>'
            f'<text x="{lx + 24}" y="{ly}">{html.escape(name)}</text>'
        )
    out.append("</svg>")
    return "".join(out)


def _svg_axes(xt, yt, sx, sy, x0, x1, y0, y1, xlabel, ylabel, width, height, m, ylabels=None) -> list[str]:
    out = []
    left, right = m["left"], width - m["right"]
    top, bottom = m["top"], height - m["bottom"]
    for t in xt:
        if x0 <= t <= x1:
            x = sx(t)
            out.append(
                f'<line class="grid" x1="{x:.1f}" y1="{top}" x2="{x:.1f}" y2="{bottom}"/>'
                f'<text x="{x:.1f}" y="{bottom + 15}" text-anchor="middle">{_fmt(t)}</text>'
            )
    for i, t in enumerate(yt):
        if y0 <= t <= y1:
            y = sy(t)
            lab = ylabels[i] if ylabels else _fmt(t)
            out.append(
                f'<line class="grid" x1="{left}" y1="{y:.1f}" x2="{right}" y2="{y:.1f}"/>'
                f'<text x="{left - 6}" y="{y + 4:.1f}" text-anchor="end">{lab}</text>'
            )
    out.append(
        f'<rect class="axis" x="{left}" y="{top}" width="{right - left}" height="{bottom - top}" '
        f'fill="none"/>'
    )
    out.append(
        f'<text x="{(left + right) / 2:.1f}" y="{height - 8}" text-anchor="middle">'
        f"{html.escape(xlabel)}</text>"
    )
    out.append(
        f'<text transform="translate(14,{(top + bottom) / 2:.1f}) rotate(-90)" text-anchor="middle">'
        f"{html.escape(ylabel)}</text>"
    )
    return out


# ----------------------------------------------------------------------------------------------------
# Tables, images, small utilities


def _empty(text: str) -> str:
    return f'<p class="empty">{html.escape(text)}</p>'


def _fmt(v: Any) -> str:
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, bool) or v is None:
        return "" if v is None else str(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        if v == 0:
            return "0"
        if v.is_integer() and abs(v) < 1e9:
            return str(int(v))
        return f"{v:.4g}"
    if isinstance(v, _dt.datetime | _dt.date):
        return v.isoformat(sep=" ", timespec="seconds") if isinstance(v, _dt.datetime) else v.isoformat()
    if isinstance(v, _dt.timedelta):
        return f"{v.total_seconds():.1f} s"
    return str(v)


_STATE_WORDS = {"completed", "done", "ok", "cached", "failed", "crashed", "error", "running", "pending"}


def _td(v: Any) -> str:
    """One table cell: nested dicts and lists of dicts become sub-tables, numbers align right, stage
    states get a colour."""
    if isinstance(v, Mapping):
        return f"<td>{_kv_table(v)}</td>"
    if isinstance(v, list | tuple) and v and all(isinstance(x, Mapping) for x in v):
        return f"<td>{_table_any(list(v))}</td>"
    if isinstance(v, list | tuple | np.ndarray):
        return f"<td>{html.escape(', '.join(_fmt(x) for x in v))}</td>"
    text = html.escape(_fmt(v))
    if isinstance(v, int | float | np.number) and not isinstance(v, bool):
        return f'<td class="num">{text}</td>'
    if isinstance(v, str) and v.strip().lower() in _STATE_WORDS:
        return f'<td><span class="state-{v.strip().lower()}">{text}</span></td>'
    return f"<td>{text}</td>"


def _kv_table(d: Mapping[str, Any]) -> str:
    rows = "".join(f"<tr><th>{html.escape(str(k))}</th>{_td(v)}</tr>" for k, v in d.items())
    return f'<table class="kv">{rows}</table>'


def _html_table(columns: Sequence[Any], rows: Sequence[Sequence[Any]]) -> str:
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in columns)
    body = "".join("<tr>" + "".join(_td(v) for v in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _table_any(t: Any) -> str:
    """A markdown pipe table, a list of dicts, a list of rows (header first), or a {col: values} dict."""
    if isinstance(t, str):
        parsed = _parse_markdown_table(t)
        return _html_table(*parsed) if parsed else f"<pre>{html.escape(t)}</pre>"
    if isinstance(t, Mapping):
        cols = list(t)
        n = max((len(t[c]) for c in cols), default=0)
        return _html_table(cols, [[t[c][i] if i < len(t[c]) else "" for c in cols] for i in range(n)])
    rows = list(t)
    if not rows:
        return _empty("(empty table)")
    if all(isinstance(r, Mapping) for r in rows):
        cols = list(dict.fromkeys(k for r in rows for k in r))
        return _html_table(cols, [[r.get(c, "") for c in cols] for r in rows])
    return _html_table(list(rows[0]), [list(r) for r in rows[1:]])


def _parse_markdown_table(text: str) -> tuple[list[str], list[list[str]]] | None:
    lines = [ln.strip() for ln in text.strip().splitlines() if ln.strip()]
    if len(lines) < 2 or not all(ln.startswith("|") for ln in lines):
        return None

    def cells(ln: str) -> list[str]:
        return [c.strip() for c in ln.strip("|").split("|")]

    sep = cells(lines[1])
    if not all(c and set(c) <= set(":-") for c in sep):
        return None
    return cells(lines[0]), [cells(ln) for ln in lines[2:]]


def _image_bytes(img: Path | str | bytes) -> bytes:
    return bytes(img) if isinstance(img, bytes | bytearray) else Path(img).read_bytes()


def _figure(img: Path | str | bytes, caption: str) -> str:
    try:
        raw = _image_bytes(img)
    except OSError as exc:
        return _empty(f"Image missing ({caption}): {exc}")
    if raw.startswith(b"\x89PNG"):
        mime = "image/png"
    elif raw.startswith(b"\xff\xd8"):
        mime = "image/jpeg"
    else:
        where = "" if isinstance(img, bytes | bytearray) else f" {img}"
        return _empty(f"Not a PNG or JPEG image{where} ({caption}).")
    src = f"data:{mime};base64,{base64.b64encode(raw).decode('ascii')}"
    return (
        f'<figure><img src="{src}" alt="{html.escape(caption)}">'
        f'<figcaption class="caption">{html.escape(caption)}</figcaption></figure>'
    )


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a).tobytes()).decode("ascii")


def _read_script(path: Path) -> str:
    text = path.read_text(encoding="utf-8")
    if "</script" in text.lower():  # would end the inline <script> block early
        raise ShapeFlowError(f"{path}: contains '</script' and cannot be inlined")
    return text


def _atomic_write(path: Path, payload: bytes) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(payload)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
