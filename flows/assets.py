"""Stage `assets` in Prefect: its artifacts and its report line (the generic `flows.stage` flow runs it).

The stage is `pipeline.stages.assets`: each (template, target) pair is one item, keyed by both shapes'
canonical keys and the model, built and written on a worker (each guarded: a bad shape fails its assets
alone); the library index lists every current asset.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from flows import observe
from flows.runner import describe_counts
from pipeline.catalog import Catalog
from pipeline.records import ModelManifest
from pipeline.stages.base import StageRun

COLUMNS = ("asset_id", "template", "target", "chamfer_l1", "volume_ratio", "degenerate_faces", "self_intersects")


def published(catalog: Catalog, run: StageRun, summary: dict[str, Any]) -> None:
    model = ModelManifest.current(catalog.store_path, catalog.name)
    rows = [run.records[aid]["row"] for aid in run.ready]
    observe.table(
        "asset-quality",
        catalog.name,
        [{k: r[k] for k in COLUMNS} for r in rows],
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


def describe(summary: dict[str, Any]) -> str:
    lines = describe_counts("assets", summary, summary["assets"])
    return "\n".join([*lines, f"  library: {summary['folder']} (index {', '.join(summary['index'])})"])
