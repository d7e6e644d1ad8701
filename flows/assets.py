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
from pipeline.assets.quality import QA_COLUMNS
from pipeline.catalog import Catalog
from pipeline.records import ModelManifest
from pipeline.stages.base import StageRun

COLUMNS = (*QA_COLUMNS, "full_flaws", "template_mesh", "template_note")


def clean_line(summary: dict[str, Any]) -> str:
    """The share of the library's assets that are clean (the index's "clean" column), in words."""
    if not summary.get("indexed"):
        return "no assets in the library"
    line = f"{summary['clean']} of {summary['indexed']} assets clean ({summary['clean_share']:.0%})"
    if summary.get("full_indexed"):
        line += f", {summary['full_clean']} of {summary['full_indexed']} at full resolution"
    return line


def published(catalog: Catalog, run: StageRun, summary: dict[str, Any]) -> None:
    model = ModelManifest.current(catalog.store_path, catalog.name)
    rows = [run.records[aid]["row"] for aid in run.ready]
    observe.table(
        "asset-quality",
        catalog.name,
        [{k: r.get(k) for k in COLUMNS} for r in rows],
        f"{len(rows)} assets; mean Chamfer-L1 {summary['mean_chamfer_l1']}, "
        f"{summary['self_intersecting']} self-intersecting; {clean_line(summary)}",
    )
    observe.materialize(
        catalog.layout.assets,
        f"assets {catalog.name}",
        "the deformed asset library (PLY/GLB + index)",
        [catalog.store_path / "canonical", Path(model.checkpoint).parent],
        {"assets": len(rows), "mean_chamfer_l1": summary["mean_chamfer_l1"], "clean_share": summary["clean_share"]},
    )


def describe(summary: dict[str, Any]) -> str:
    lines = describe_counts("assets", summary, summary["assets"])
    library = f"  library: {summary['folder']} (index {', '.join(summary['index'])}); {clean_line(summary)}"
    notes = [f"  template mesh: {note}" for note in summary.get("template_notes", [])]
    return "\n".join([*lines, library, *notes])
