"""Prefect flow `preprocess`: every shape of a catalog into the catalog's Zarr store, on Dask.

The stage itself is `pipeline.stages.preprocess` (a survey of every shape, the catalog's frames, then the
pure `preprocess_shape` in each shape's frame; keys by content); this flow runs it: new or changed shapes
only, each guarded, a run killed midway resumes with the shapes it had not finished, and failures are
recorded in the store (file and reason) and never stop the run.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from prefect import flow

from flows import observe
from flows.registry import load_catalog
from flows.runner import run_stage
from pipeline import store
from pipeline.catalog import Catalog
from pipeline.errors import ShapeFlowError
from pipeline.stages import preprocess


def check(catalog: Catalog, **_: Any) -> None:
    catalog.list_shapes()  # a missing or empty folder is refused before any server starts


@flow(name="preprocess", log_prints=False)
def preprocess_flow(
    catalog_name: str,
    catalog_file: str = "data_catalog.yaml",
    chunk_size: int = 4,
    fail_on_error: bool = False,
    retry_failed: bool = False,
    show_progress: bool = True,
) -> dict[str, Any]:
    """Preprocess every new or changed shape of a catalog. Returns a summary (counts, failures, gone)."""
    started = time.perf_counter()
    catalog = load_catalog(catalog_file, catalog_name)
    store.init_store(catalog.store_path)
    store.clean_temporaries(catalog.store_path)

    def runner(stage, items, context):
        return run_stage(stage, catalog, items, context, retry_failed, chunk_size, show_progress)

    run, frames, gone = preprocess.preprocess_catalog(catalog, runner)
    summary = preprocess.finish(catalog, run, frames, gone, time.perf_counter() - started)
    observe.materialize(
        catalog.store_path / "shapes",
        f"shapes {catalog.name}",
        "preprocessed shapes (Zarr)",
        [Path(catalog_file)],
        {"ready": len(run.ready), "failed": len(summary["failed"])},
    )
    observe.publish("preprocess", summary, describe)
    if fail_on_error and summary["failed"]:
        lines = "\n".join(f"  {f['source']}: {f['reason']}" for f in summary["failed"])
        raise ShapeFlowError(f"{len(summary['failed'])} shape(s) failed preprocessing:\n{lines}")
    return summary


def describe(summary: dict[str, Any]) -> str:
    lines = [
        f"preprocess {summary['catalog']}: {summary['listed']} shapes listed, {summary['processed']} processed, "
        f"{summary['skipped']} unchanged, {len(summary['failed'])} failed, {len(summary['gone'])} gone  "
        f"({summary['seconds']:.1f} s)"
    ]
    if summary["shape_seconds"]:
        lines.append(f"  {sum(summary['shape_seconds']) / len(summary['shape_seconds']):.2f} s of work per shape")
    turned = summary.get("alignment", {}).get("turned", {})
    if turned and summary["alignment"].get("aligned"):
        named = ", ".join(f"{sid} {turn}" for sid, turn in list(turned.items())[:8])
        more = f" and {len(turned) - 8} more" if len(turned) > 8 else ""
        lines.append(f"  aligned to {summary['alignment']['reference']}: {len(turned)} shape(s) turned ({named}{more})")
    lines += [f"  warning: {summary['warning']}"] if summary.get("warning") else []
    lines += [f"  DAMAGED {damage}" for damage in summary.get("damaged", [])]
    lines += [f"  FAILED {f['source']}: {f['reason']}" for f in summary["failed"]]
    lines += [f"  gone (no longer in the catalog, data kept): {shape_id}" for shape_id in summary["gone"]]
    return "\n".join([*lines, f"  store: {summary['store']}"])
