"""What the HTML report shows (`ReportData`), its size caps (`ReportLimits`), and helpers that make the data:
`pca_2d` (latent table -> 2D, hub at the origin) and `render_colored_points_png` (a 3D scatter image, e.g.
a shape coloured by canonical coordinates)."""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.config import load_config
from pipeline.files import atomic_write


@dataclass(frozen=True)
class ReportLimits:
    """Caps that keep the report quick to open: report.html itself holds no mesh and no table row (only its
    latent scatter grows with the catalog, to `max_scatter_points`); these bound the charts and the data
    files beside it."""

    max_assets: int = 2000
    """Meshes given by file (`assets`) shown in the 3D viewer; the rest are listed by name only."""
    max_faces: int = 20_000
    """Faces per embedded mesh; larger meshes are simplified (fast-simplification) to about this many."""
    max_points: int = 50_000
    """Points per embedded point cloud (an asset without faces); larger clouds are subsampled."""
    max_curve_points: int = 2_000
    """Points drawn per loss curve; longer curves show every k-th point (the last one always)."""
    max_scatter_points: int = 5_000
    """Shapes drawn in the latent scatter; a larger table shows a seeded random subset."""
    bundle_bytes: int = 512 * 1024
    """Text per mesh bundle of the viewer (meshes_NNNN.js, closed once it holds about this much): what
    showing one view loads at least (a view's meshes are in one to three bundles)."""

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> ReportLimits:
        """Build from a plain dict; unknown keys are an error that lists the valid ones."""
        return load_config(cls, values, "ReportLimits")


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
    library: Mapping[str, Any] | None = None
    """The asset library for the viewer: {"shapes": {id: {"vertices", "faces", "colors" (V,3|4) uint8,
    "labels" (V,) int}}, "views": [{"kind": "asset", "name", "template", "target", "vertices" (the
    template's vertices deformed), "labels"} | {"kind": "shape", "name", "template", "labels" (transferred
    from the template)}], "label_names": [...]}: every asset over its target, every shape beside a template."""
    asset_table: Sequence[Mapping[str, Any]] | None = None
    """Every asset's index row; a "files" entry {format: href} becomes links (sortable, filterable table)."""
    links: Sequence[tuple[str, str]] = field(default_factory=list)
    """[(label, href)] of output files, hrefs relative to the page."""
    correspondence_error: Mapping[str, Any] | None = None
    """{map: {"mean_error", "within": {threshold: share}, "curve": {"threshold": [...], "share": [...]}}}:
    dense correspondence error against ground truth (05_reports/<catalog>/correspondence.json)."""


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
        raise ValueError(f"render_colored_points_png({path}): colors must be (N, 3|4) for N={len(p)}, got {c.shape}")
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
    return atomic_write(path, buf.getvalue())
