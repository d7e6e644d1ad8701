"""Prefect flow `assets`: the deformed asset library, on Dask.

The stage is `pipeline.stages.assets`: each (template, target) pair is one item, keyed by both shapes'
canonical keys and the model, built and written on a worker (each guarded: a bad shape fails its assets
alone); the library index lists every current asset.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from prefect import flow

from flows import observe
from flows.registry import load_catalog
from flows.runner import describe_counts, run_stage
from pipeline.records import ModelManifest
from pipeline.stages import assets


@flow(name="assets")
def assets_flow(
    catalog_name: str,
    catalog_file: str = "data_catalog.yaml",
    assets_per_task: int = 6,
    retry_failed: bool = False,
    show_progress: bool = True,
) -> dict[str, Any]:
    """Build (or bring up to date) the catalog's deformed asset library and its index."""
    started = time.perf_counter()
    catalog = load_catalog(catalog_file, catalog_name)
    model = ModelManifest.current(catalog.store_path, catalog.name)
    items, context = assets.plan(catalog, model)
    run = run_stage(assets.PAIRS, catalog, items, context, retry_failed, assets_per_task, show_progress)
    summary = assets.finish(catalog, run, time.perf_counter() - started)
    rows = [run.records[aid]["row"] for aid in run.ready]
    columns = ("asset_id", "template", "target", "chamfer_l1", "volume_ratio", "degenerate_faces", "self_intersects")
    observe.table(
        "asset-quality",
        catalog.name,
        [{k: r[k] for k in columns} for r in rows],
        f"{len(rows)} assets; mean Chamfer-L1 {summary['mean_chamfer_l1']}, "
        f"{summary['self_intersecting']} self-intersecting",
    )
    observe.materialize(
        catalog.layout.assets,
        f"assets {catalog.name}",
        "the deformed asset library (PLY/GLB + index)",
        [catalog.store_path / "canonical", Path(model.checkpoint).parent],
        {"assets": len(rows), "mean_chamfer_l1": summary["mean_chamfer_l1"]},
    )
    return observe.publish("assets", summary, describe)


def describe(summary: dict[str, Any]) -> str:
    lines = describe_counts("assets", summary, summary["assets"])
    return "\n".join([*lines, f"  library: {summary['folder']} (index {', '.join(summary['index'])})"])
