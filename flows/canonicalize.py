"""Prefect flow `canonicalize`: every shape of the current model deformed to the hub, on Dask.

The stage is `pipeline.stages.canonicalize`: each task loads the model once and deforms its chunk of
shapes in shared solves; a chunk whose solve fails is redone shape by shape, so that a bad shape fails
alone. Cached on (preprocess key, latent, checkpoint) per shape.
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
from pipeline.stages import canonicalize


@flow(name="canonicalize")
def canonicalize_flow(
    catalog_name: str,
    catalog_file: str = "data_catalog.yaml",
    shapes_per_task: int = 8,
    chunk_points: int = 8192,
    retry_failed: bool = False,
    show_progress: bool = True,
) -> dict[str, Any]:
    """Deform every shape of the current latent table to the hub; skip shapes whose record is current."""
    started = time.perf_counter()
    catalog = load_catalog(catalog_file, catalog_name)
    model = ModelManifest.current(catalog.store_path, catalog.name)
    context = canonicalize.Context(catalog.store_path, model.checkpoint, model.latent_table, chunk_points)
    items = canonicalize.plan(model)
    run = run_stage(canonicalize.SHAPES, catalog, items, context, retry_failed, shapes_per_task, show_progress)
    summary = canonicalize.finish(catalog.name, catalog.store_path, model, run, time.perf_counter() - started)
    observe.materialize(
        catalog.store_path / "canonical",
        f"canonical {catalog.name}",
        "shapes at the hub (Zarr)",
        [catalog.store_path / "shapes", Path(model.checkpoint).parent],
        {"ready": len(run.ready), "round_trip_mean": summary["round_trip_mean"]},
    )
    return observe.publish("canonicalize", summary, describe)


def describe(summary: dict[str, Any]) -> str:
    lines = describe_counts("canonicalize", summary, summary["shapes"])
    if summary["round_trip_mean"] is not None:
        lines.append(
            f"  round trip |Phi_0i(Phi_i0(x)) - x|: mean {summary['round_trip_mean']:.2e}, "
            f"max {summary['round_trip_max']:.2e}"
        )
    return "\n".join(lines)
