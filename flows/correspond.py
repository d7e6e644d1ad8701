"""Prefect flow `correspond`: dense correspondence maps to the reference templates, and the SMS, on Dask.

The stage is `pipeline.stages.correspond`: maps per shape (each guarded: a bad shape fails alone), cached on
the canonical keys of both ends; the Semantic Matching Score over the ready shapes, recomputed only when a
map or the config changed.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from prefect import flow, task
from prefect.cache_policies import NO_CACHE

from flows import observe
from flows.registry import load_catalog
from flows.runner import IO_RETRIES, describe_counts, run_stage
from pipeline.records import CorrespondManifest, ModelManifest
from pipeline.stages import correspond


@task(name="semantic-matching-score", cache_policy=NO_CACHE, **IO_RETRIES)
def scores_task(store_path: Path, shape_ids: list[str], cfg: correspond.CorrespondConfig):
    return correspond.score(store_path, shape_ids, cfg)


@flow(name="correspond")
def correspond_flow(
    catalog_name: str,
    catalog_file: str = "data_catalog.yaml",
    shapes_per_task: int = 8,
    retry_failed: bool = False,
    show_progress: bool = True,
) -> dict[str, Any]:
    """Materialise maps to the reference templates and score label transfer (SMS vs baseline)."""
    started = time.perf_counter()
    catalog = load_catalog(catalog_file, catalog_name)
    items, context = correspond.plan(catalog, ModelManifest.current(catalog.store_path, catalog.name))
    run = run_stage(correspond.SHAPES, catalog, items, context, retry_failed, shapes_per_task, show_progress)
    cfg = catalog.config("correspond")
    previous = CorrespondManifest.read(catalog.store_path)
    current = previous is not None and previous.sms_key == correspond.scores_key(run, cfg)
    if current and correspond.scores_problem(catalog, previous) is None:
        sms, errors, files = previous.sms, previous.correspondence_error or None, previous.files
    else:  # the maps or the config changed, or a score file is missing or altered: scored and written anew
        sms, errors = scores_task(catalog.store_path, run.ready, cfg)
        files = correspond.write_scores(catalog, sms, errors)
    summary = correspond.finish(catalog, run, context.templates, sms, errors, time.perf_counter() - started, files)
    observe.materialize(
        catalog.store_path / "correspondence",
        f"correspondence {catalog.name}",
        "dense maps to the reference templates (Zarr)",
        [catalog.store_path / "canonical"],
        {"templates": list(context.templates), "sms": summary["sms"]},
    )
    observe.markdown(
        "sms",
        catalog.name,
        f"# Semantic Matching Score: {catalog.name}\n\n{summary['sms_markdown']}",
        "label transfer through canonical space vs the original-space baseline",
    )
    return observe.publish("correspond", summary, describe)


def describe(summary: dict[str, Any]) -> str:
    lines = describe_counts("correspond", summary, summary["shapes"])
    lines[0] += f"; templates {', '.join(summary['templates'])}"
    lines.append(summary["sms_markdown"])
    if summary.get("correspondence_error"):
        lines += [
            "correspondence error against ground truth (share of the target's bounding-box diagonal):",
            correspond.error_markdown(summary["correspondence_error"]),
        ]
    return "\n".join(lines)
