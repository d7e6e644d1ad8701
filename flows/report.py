"""Prefect flow `report`: one self-contained HTML page about a catalog's outputs, next to them.

It shows the latent space in 2D (PCA, the hub at the origin), the training and validation curves,
correspondence renderings (shapes coloured by canonical coordinates), the SMS, reconstruction and
pose-interpolation tables and plot when those experiments have run, the failures, and an interactive 3D
viewer of the asset library. Cached on the stage manifests: an unchanged catalog rewrites nothing.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from prefect import flow

from flows.common import content_key, now
from flows.train import load_latent_table
from pipeline import store
from pipeline.assets import canonical_colors, read_library_index
from pipeline.catalog import Catalog, load_catalog
from pipeline.report import ReportData, explained_share_2d, pca_2d, render_colored_points_png, write_report

STAGE = "report"
MANIFEST_STAGES = ("preprocess", "train", "canonicalize", "correspond", "assets")
RENDERED_SHAPES = 4
VIEWER_ASSETS = 12


def _stage_rows(manifests: dict[str, dict]) -> list[dict[str, Any]]:
    rows = []
    for stage in MANIFEST_STAGES:
        manifest = manifests.get(stage, {})
        rows.append(
            {
                "stage": stage,
                "state": "completed" if manifest else "not run",
                "last run": manifest.get("last_run", ""),
                "items ready": len(manifest.get("ready", manifest.get("shapes", []))),
                "computed last run": manifest.get("processed", ""),
                "seconds": round(manifest.get("seconds", 0.0), 1) if "seconds" in manifest else "",
            }
        )
    return rows


def _renderings(catalog: Catalog, shape_ids: list[str], out_dir: Path) -> list[tuple[str, Path]]:
    images = []
    for sid in shape_ids[:RENDERED_SHAPES]:
        shape, _ = store.read_record(catalog.store_path, "shapes", sid, ["surface_points"])
        canonical, _ = store.read_record(catalog.store_path, "canonical", sid, ["surface_canonical"])
        # Shapes are y-up; matplotlib's 3D axes are z-up: show (x, z, y) so that chairs stand.
        path = render_colored_points_png(
            shape["surface_points"][:6000][:, [0, 2, 1]],
            canonical_colors(canonical["surface_canonical"][:6000]),
            out_dir / f"canonical_{sid}.png",
            title=sid,
        )
        images.append((f"{sid}: surface coloured by canonical coordinates (RGB = xyz at the hub)", path))
    return images


def _optional_text(path: Path) -> str | None:
    return path.read_text() if path.is_file() else None


def build_report_data(catalog: Catalog, manifests: dict[str, dict], run: dict | None) -> ReportData:
    reports = Path(catalog.paths["reports"])
    data = ReportData(title=f"ShapeFlow report: {catalog.name}", catalog=catalog.name)
    info: dict[str, Any] = {
        "generated": now(),
        "store": str(catalog.store_path),
        "stages": _stage_rows(manifests),
    }
    if run:
        info["this run"] = {
            stage: ("did work" if s.get("attempted") or s.get("trained") or s.get("embedded") else "nothing to do")
            for stage, s in run.items()
        }
    train = manifests.get("train", {})
    if train:
        info["model"] = {
            "preset": train.get("preset"),
            "checkpoint": train.get("checkpoint"),
            "best held-out": json.dumps(train.get("history", {}).get("best")),
        }
        table = load_latent_table(Path(train["latent_table"]))
        ids = sorted(table)
        matrix = np.stack([table[sid] for sid in ids])
        data.latents_2d, data.latent_ids = pca_2d(matrix), ids
        share = explained_share_2d(matrix)
        data.latent_note = (
            f"{len(ids)} shapes; the two axes hold {share[0]:.0%} and {share[1]:.0%} of the "
            f"latent table's squared norm; the star is the hub (z = 0)"
        )
        history = train.get("history", {})
        curves = {}
        if history.get("loss_history"):
            curves["training loss (Chamfer through the hub)"] = list(enumerate(history["loss_history"], 1))
        val = [(v["step"], v["chamfer"]) for v in history.get("val_history", []) if "chamfer" in v]
        if val:
            curves["validation Chamfer (held-out pairs)"] = val
        data.loss_curves = curves or None
    canonical = manifests.get("canonicalize", {})
    if canonical.get("ready"):
        info["round trip |Phi_0i(Phi_i0(x)) - x|"] = {
            "mean": canonical.get("round_trip_mean"),
            "max": canonical.get("round_trip_max"),
        }
        data.images = _renderings(catalog, canonical["ready"], reports / "renderings")
    tables = []
    for title, path in (
        ("Semantic Matching Score", reports / "sms.md"),
        ("Reconstruction from sparse noisy points", reports / "reconstruction" / "metrics.md"),
        ("Pose interpolation: enclosed volume ratio", reports / "pose" / "volume.md"),
    ):
        text = _optional_text(path)
        if text:
            tables.append((title, text))
    assets = manifests.get("assets", {})
    if assets.get("index"):
        rows = read_library_index(Path(assets["index"][0]))
        tables.append(
            (
                "Asset library (first 30 rows)",
                [
                    {
                        k: row[k]
                        for k in (
                            "asset_id",
                            "chamfer_l1",
                            "volume_ratio",
                            "degenerate_faces",
                            "self_intersects",
                        )
                    }
                    for row in rows[:30]
                ],
            )
        )
        data.assets = [
            {"name": row["asset_id"], "path": row["file_glb"] or row["file_ply"]} for row in rows[:VIEWER_ASSETS]
        ]
    data.tables = tables
    volume_png = reports / "pose" / "volume_ratio.png"
    data.volume_plot_png = volume_png if volume_png.is_file() else None
    data.failures = store.list_failures(catalog.store_path)
    data.run_info = info
    return data


@flow(name="report")
def report_flow(
    catalog_name: str,
    catalog_file: str = "data_catalog.yaml",
    run: dict | None = None,
    show_progress: bool = False,
) -> dict[str, Any]:
    """Write reports/report.html for the catalog (skipped when no stage output changed since the last one)."""
    catalog = load_catalog(catalog_file, catalog_name)
    root = store.read_root_attrs(catalog.store_path)
    manifests = {stage: root.get(stage, {}) for stage in MANIFEST_STAGES}
    failures = store.list_failures(catalog.store_path)
    reports = Path(catalog.paths["reports"])
    extras = [_optional_text(reports / p) for p in ("sms.md", "reconstruction/metrics.md", "pose/volume.md")]
    key = content_key(
        STAGE,
        {
            s: {k: v for k, v in m.items() if k not in ("last_run", "seconds", "processed")}
            for s, m in manifests.items()
        },
        failures,
        extras,
    )
    page = reports / "report.html"
    previous = root.get(STAGE, {})
    if previous.get("key") == key and page.is_file():
        return {"catalog": catalog.name, "report": str(page), "written": False}
    page = write_report(reports, build_report_data(catalog, manifests, run))
    store.write_manifest(catalog.store_path, STAGE, {"key": key, "report": str(page), "last_run": now()})
    return {"catalog": catalog.name, "report": str(page), "written": True}
