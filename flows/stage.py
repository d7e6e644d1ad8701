"""Prefect flow of a stage of items (canonicalize, correspond, assets, and any stage declared with
`pipeline.stages.per_shape`): one flow for all of them, run under the stage's name.

The stage's declaration (`pipeline.stages.registry`) says what it does: `plan(catalog)` lists its items
with their cache keys and what its chunks share, `run_stage` does the items whose record is not current
(on Dask, each guarded, failures recorded), `finish(catalog, run, context, seconds)` writes its manifest
and returns its summary. The stage's `published(catalog, run, summary)` (in its hooks module, if it has
one) adds its Prefect artifacts and assets; the summary goes to the run log.
"""

from __future__ import annotations

import time
from typing import Any

from prefect import flow

from flows import observe, registry
from flows.runner import run_stage


@flow(name="stage")
def item_flow(
    catalog_name: str,
    catalog_file: str = "data_catalog.yaml",
    stage: str = "",
    chunk_size: int | None = None,
    retry_failed: bool = False,
    show_progress: bool = True,
) -> dict[str, Any]:
    """Bring the stage's records up to date (the items whose record is missing, stale or damaged)."""
    started = time.perf_counter()
    declared = registry.by_name()[stage]
    catalog = registry.load_catalog(catalog_file, catalog_name)
    items, context = declared.plan(catalog)
    run = run_stage(declared.items, catalog, items, context, retry_failed, chunk_size, show_progress)
    summary = declared.finish(catalog, run, context, time.perf_counter() - started)
    if (published := getattr(registry.hooks(declared), "published", None)) is not None:
        published(catalog, run, summary)
    return observe.publish(declared.name, summary, lambda s: registry.describe(declared, s))
