"""Stage `canonicalize` in Prefect: its artifacts and its report line (the generic `flows.stage` flow runs it).

The stage is `pipeline.stages.canonicalize`: each task loads the model once and deforms its chunk of
shapes in shared solves; a chunk whose solve fails is redone shape by shape, so that a bad shape fails
alone. Cached on (preprocess key, latent, checkpoint) per shape.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from flows import observe
from flows.runner import describe_counts
from pipeline.catalog import Catalog
from pipeline.records import ModelManifest
from pipeline.stages.base import StageRun


def published(catalog: Catalog, run: StageRun, summary: dict[str, Any]) -> None:
    model = ModelManifest.current(catalog.store_path, catalog.name)
    observe.materialize(
        catalog.store_path / "canonical",
        f"canonical {catalog.name}",
        "shapes at the hub (Zarr)",
        [catalog.store_path / "shapes", Path(model.checkpoint).parent],
        {"ready": len(run.ready), "round_trip_mean": summary["round_trip_mean"]},
    )


def describe(summary: dict[str, Any]) -> str:
    lines = describe_counts("canonicalize", summary, summary["shapes"])
    if summary["round_trip_mean"] is not None:
        lines.append(
            f"  round trip |Phi_0i(Phi_i0(x)) - x|: mean {summary['round_trip_mean']:.2e}, "
            f"max {summary['round_trip_max']:.2e}"
        )
    return "\n".join(lines)
