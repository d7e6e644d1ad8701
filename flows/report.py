"""Prefect flow `report`: one HTML page about a catalog's outputs, next to them (its data files beside it).

The stage is `pipeline.stages.report` (what the page shows, its cache key); the page is rewritten only when
a stage manifest, a failure or an embedded table changed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefect import flow

from flows import observe
from flows.registry import load_catalog, pipeline_stages
from pipeline.records import ReportManifest, read_manifest
from pipeline.stages import report


@flow(name="report")
def report_flow(
    catalog_name: str,
    catalog_file: str = "data_catalog.yaml",
    run: dict | None = None,
    show_progress: bool = False,
) -> dict[str, Any]:
    """Write the catalog's report.html (skipped when nothing it shows changed since the last one)."""
    catalog = load_catalog(catalog_file, catalog_name)
    manifests = {
        stage: read_manifest(catalog.store_path, stage) for stage in pipeline_stages() if stage != report.STAGE
    }
    key = report.report_key(catalog, manifests)
    page = catalog.layout.report_page
    why = report.page_problem(catalog, ReportManifest.read(catalog.store_path), key)
    if why is None:
        summary = {"catalog": catalog.name, "report": str(page), "written": False, "did_work": False}
        return observe.publish(report.STAGE, summary, describe)
    report.write_page(catalog, manifests, key, run).write(catalog.store_path)
    observe.link("report", catalog.name, page, f"the HTML report of catalog {catalog.name}")
    if (errors := report.correspondence_error_markdown(catalog)) is not None:
        observe.markdown("correspondence-error", catalog.name, errors, "dense correspondence error vs ground truth")
    model = manifests.get("train")
    upstream = [catalog.store_path / "correspondence", catalog.layout.assets]
    upstream += [Path(model.checkpoint).parent] if model is not None and getattr(model, "checkpoint", "") else []
    observe.materialize(page, f"report {catalog.name}", "the HTML report", upstream)
    summary = {"catalog": catalog.name, "report": str(page), "written": True, "did_work": True, "why": why}
    return observe.publish(report.STAGE, summary, describe)


def describe(summary: dict[str, Any]) -> str:
    return f"report {summary['catalog']}: {summary['report']}" + ("" if summary["written"] else " (unchanged)")
