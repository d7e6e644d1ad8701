"""Stage `report`: one self-contained HTML page about a catalog's outputs, next to them.

`build_report_data` (pure apart from reading the store) gathers the latent space in 2D (PCA, the hub at
the origin), the training and validation curves, correspondence renderings (shapes coloured by canonical
coordinates), the SMS, reconstruction and pose-interpolation tables and plot when those have run, the
failures, and the asset library for the 3D viewer; `pipeline.report.write_report` writes the page. The
page is keyed by the stage manifests, the failures and the embedded tables: an unchanged catalog
rewrites nothing.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import store
from pipeline.assets import canonical_colors, read_library_index
from pipeline.catalog import Catalog
from pipeline.files import content_key
from pipeline.records import AssetsManifest, CanonicalManifest, Manifest, ModelManifest, load_latent_table
from pipeline.report import ReportData, explained_share_2d, pca_2d, render_colored_points_png
from pipeline.stages.base import now

STAGE = "report"
RENDERED_SHAPES = 4
VIEWER_ASSETS = 12
TABLE_ROWS = 30


def embedded_tables(catalog: Catalog) -> list[tuple[str, Path]]:
    """(title, file) of the Markdown tables other stages and experiments leave for the report."""
    layout = catalog.layout
    return [
        ("Semantic Matching Score", layout.sms_table),
        ("Reconstruction from sparse noisy points", layout.reconstruction.table),
        ("Pose interpolation: enclosed volume ratio", layout.pose.table),
    ]


def _text(path: Path) -> str | None:
    return path.read_text() if path.is_file() else None


def report_key(catalog: Catalog, manifests: dict[str, Manifest | None]) -> str:
    """The page's cache key: what it shows, less the timings that change on every run."""
    volatile = ("last_run", "seconds", "processed")
    shown = {s: {k: v for k, v in m.to_dict().items() if k not in volatile} if m else {} for s, m in manifests.items()}
    failures = [asdict(f) for f in store.list_failures(catalog.store_path)]
    return content_key(STAGE, shown, failures, [_text(path) for _, path in embedded_tables(catalog)])


def _stage_rows(manifests: dict[str, Manifest | None]) -> list[dict[str, Any]]:
    return [
        {
            "stage": stage,
            "state": "completed" if m else "not run",
            "last run": m.last_run if m else "",
            "items ready": len(m.ready) if m else 0,
            "computed last run": m.processed if m else "",
            "seconds": round(m.seconds, 1) if m else "",
        }
        for stage, m in manifests.items()
    ]


def _renderings(catalog: Catalog, shape_ids: Sequence[str]) -> list[tuple[str, Path]]:
    images = []
    for sid in shape_ids[:RENDERED_SHAPES]:
        shape, _ = store.read_record(catalog.store_path, "shapes", sid, ["surface_points"])
        canonical, _ = store.read_record(catalog.store_path, "canonical", sid, ["surface_canonical"])
        # Shapes are y-up; matplotlib's 3D axes are z-up: show (x, z, y) so that chairs stand.
        path = render_colored_points_png(
            shape["surface_points"][:6000][:, [0, 2, 1]],
            canonical_colors(canonical["surface_canonical"][:6000]),
            catalog.layout.rendering(sid),
            title=sid,
        )
        images.append((f"{sid}: surface coloured by canonical coordinates (RGB = xyz at the hub)", path))
    return images


def _model_section(data: ReportData, model: ModelManifest) -> dict[str, Any]:
    table = load_latent_table(Path(model.latent_table))
    ids = sorted(table)
    matrix = np.stack([table[sid] for sid in ids])
    data.latents_2d, data.latent_ids = pca_2d(matrix), ids
    share = explained_share_2d(matrix)
    data.latent_note = (
        f"{len(ids)} shapes; the two axes hold {share[0]:.0%} and {share[1]:.0%} of the "
        f"latent table's squared norm; the star is the hub (z = 0)"
    )
    history = model.history
    curves = {}
    if history.get("loss_history"):
        curves["training loss (Chamfer through the hub)"] = list(enumerate(history["loss_history"], 1))
    val = [(v["step"], v["chamfer"]) for v in history.get("val_history", []) if "chamfer" in v]
    if val:
        curves["validation Chamfer (held-out pairs)"] = val
    data.loss_curves = curves or None
    return {"preset": model.preset, "checkpoint": model.checkpoint, "best held-out": json.dumps(history.get("best"))}


def _library_section(data: ReportData, assets: AssetsManifest) -> tuple[str, list[dict[str, Any]]]:
    rows = read_library_index(Path(assets.index[0]))
    columns = ("asset_id", "chamfer_l1", "volume_ratio", "degenerate_faces", "self_intersects")
    data.assets = [{"name": r["asset_id"], "path": r["file_glb"] or r["file_ply"]} for r in rows[:VIEWER_ASSETS]]
    return f"Asset library (first {TABLE_ROWS} rows)", [{k: r[k] for k in columns} for r in rows[:TABLE_ROWS]]


def build_report_data(
    catalog: Catalog, manifests: dict[str, Manifest | None], run: dict[str, dict] | None = None
) -> ReportData:
    """What the page shows, from the stage manifests (in stage order) and this run's summaries."""
    data = ReportData(title=f"ShapeFlow report: {catalog.name}", catalog=catalog.name)
    info: dict[str, Any] = {"generated": now(), "store": str(catalog.store_path), "stages": _stage_rows(manifests)}
    if run:
        info["this run"] = {s: "did work" if r.get("did_work") else "nothing to do" for s, r in run.items()}
    model = manifests.get("train")
    if isinstance(model, ModelManifest):
        info["model"] = _model_section(data, model)
    canonical = manifests.get("canonicalize")
    if isinstance(canonical, CanonicalManifest) and canonical.ready:
        trip = {"mean": canonical.round_trip_mean, "max": canonical.round_trip_max}
        info["round trip |Phi_0i(Phi_i0(x)) - x|"] = trip
        data.images = _renderings(catalog, canonical.ready)
    tables: list[tuple[str, Any]] = [(t, text) for t, path in embedded_tables(catalog) if (text := _text(path))]
    assets = manifests.get("assets")
    if isinstance(assets, AssetsManifest) and assets.index:
        tables.append(_library_section(data, assets))
    data.tables = tables
    plot = catalog.layout.pose.plot
    data.volume_plot_png = plot if plot.is_file() else None
    data.failures = [asdict(f) for f in store.list_failures(catalog.store_path)]
    data.run_info = info
    return data
