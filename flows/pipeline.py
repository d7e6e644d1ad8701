"""The top-level Prefect flow: preprocess -> train -> canonicalize -> correspond -> assets -> report.

Each stage is its own (sub)flow, cached and restartable on its own, so a rerun with nothing changed
finishes with no stage doing work. One Dask cluster serves every stage of a run, and the catalog's store
is locked for the whole run: a second run on the same catalog is refused with a clear message.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from prefect import flow

from flows.common import now
from flows.runtime import dask_cluster, dask_task_runner
from pipeline.catalog import load_catalog
from pipeline.errors import CatalogError, ShapeFlowError
from pipeline.store import StoreLock, init_store

STAGES = ("preprocess", "train", "canonicalize", "correspond", "assets", "report")


def parse_stages(stages: list[str] | str | None) -> list[str]:
    """Stages to run, in pipeline order; None or "all" means every stage."""
    if stages is None or stages == "all" or stages == ["all"]:
        return list(STAGES)
    if isinstance(stages, str):
        stages = [s for s in stages.replace(",", " ").split() if s]
    unknown = sorted(set(stages) - set(STAGES))
    if unknown:
        raise CatalogError(f"unknown stage(s) {unknown}; valid stages are {list(STAGES)}")
    return [s for s in STAGES if s in stages]


def stage_did_work(summary: dict[str, Any]) -> bool:
    return bool(summary.get("attempted") or summary.get("trained") or summary.get("embedded") or summary.get("written"))


@flow(name="shapeflow-pipeline")
def pipeline_flow(
    catalog_name: str,
    catalog_file: str = "data_catalog.yaml",
    stages: list[str] | str | None = None,
    preset: str | None = None,
    steps: int | None = None,
    retrain: bool = False,
    dask_address: str | None = None,
    workers: int = 2,
    fail_on_error: bool = False,
    show_progress: bool = True,
) -> dict[str, Any]:
    """Run the chosen stages on one catalog. Returns {stage: summary} plus the run's timing."""
    from flows.assets import assets_flow
    from flows.canonicalize import canonicalize_flow
    from flows.correspond import correspond_flow
    from flows.preprocess import preprocess_flow
    from flows.report import report_flow
    from flows.train import train_flow

    started = time.perf_counter()
    chosen = parse_stages(stages)
    catalog = load_catalog(catalog_file, catalog_name)
    common = {"catalog_name": catalog_name, "catalog_file": catalog_file, "show_progress": show_progress}
    summaries: dict[str, Any] = {}
    init_store(catalog.store_path)
    with (
        StoreLock(catalog.store_path, owner=f"pipeline run of {catalog_name}"),
        dask_cluster(dask_address, workers) as address,
    ):
        on_dask = {"task_runner": dask_task_runner(address)}
        for stage in chosen:
            t0 = time.perf_counter()
            if stage == "preprocess":
                result = preprocess_flow.with_options(**on_dask)(**common, fail_on_error=fail_on_error)
            elif stage == "train":
                result = train_flow(**common, preset=preset, steps=steps, retrain=retrain)
            elif stage == "canonicalize":
                result = canonicalize_flow.with_options(**on_dask)(**common)
            elif stage == "correspond":
                result = correspond_flow.with_options(**on_dask)(**common)
            elif stage == "assets":
                result = assets_flow.with_options(**on_dask)(**common)
            else:
                result = report_flow(catalog_name=catalog_name, catalog_file=catalog_file, run=summaries)
            result["stage_seconds"] = time.perf_counter() - t0
            summaries[stage] = result
            failed = result.get("failed") or []
            if fail_on_error and failed:
                raise ShapeFlowError(f"stage {stage}: {len(failed)} item(s) failed; see the summary")
    run = {
        "catalog": catalog_name,
        "stages": chosen,
        "finished": now(),
        "seconds": time.perf_counter() - started,
        "did_work": {stage: stage_did_work(s) for stage, s in summaries.items()},
        "summaries": summaries,
    }
    runs_dir = Path(catalog.paths["reports"]) / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    (runs_dir / f"{time.strftime('%Y%m%d-%H%M%S')}.json").write_text(json.dumps(run, indent=1, default=str))
    return run
