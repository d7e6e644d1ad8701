"""Prefect flow `report`: one self-contained HTML page about a catalog's outputs, next to them.

The stage is `pipeline.stages.report` (what the page shows, its cache key); the page is rewritten only when
a stage manifest, a failure or an embedded table changed.
"""

from __future__ import annotations

from typing import Any

from prefect import flow

from flows.registry import PIPELINE, load_catalog
from pipeline.records import ReportManifest, read_manifest
from pipeline.report import write_report
from pipeline.stages import report
from pipeline.stages.base import now


@flow(name="report")
def report_flow(
    catalog_name: str,
    catalog_file: str = "data_catalog.yaml",
    run: dict | None = None,
    show_progress: bool = False,
) -> dict[str, Any]:
    """Write the catalog's report.html (skipped when nothing it shows changed since the last one)."""
    catalog = load_catalog(catalog_file, catalog_name)
    manifests = {stage: read_manifest(catalog.store_path, stage) for stage in PIPELINE if stage != report.STAGE}
    key = report.report_key(catalog, manifests)
    page = catalog.layout.report_page
    previous = ReportManifest.read(catalog.store_path)
    if previous is not None and previous.key == key and page.is_file():
        return {"catalog": catalog.name, "report": str(page), "written": False, "did_work": False}
    write_report(page, report.build_report_data(catalog, manifests, run))
    ReportManifest(key=key, report=str(page), last_run=now()).write(catalog.store_path)
    return {"catalog": catalog.name, "report": str(page), "written": True, "did_work": True}


def describe(summary: dict[str, Any]) -> str:
    return f"report {summary['catalog']}: {summary['report']}" + ("" if summary["written"] else " (unchanged)")
