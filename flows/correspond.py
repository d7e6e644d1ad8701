"""Stage `correspond` in Prefect: its artifacts and its report line (the generic `flows.stage` flow runs it).

The stage is `pipeline.stages.correspond`: maps per shape (each guarded: a bad shape fails alone), cached on
the canonical keys of both ends; the Semantic Matching Score over the ready shapes, recomputed only when a
map or the config changed (its `finish_stage`).
"""

from __future__ import annotations

from typing import Any

from flows import observe
from flows.runner import describe_counts
from pipeline.catalog import Catalog
from pipeline.stages import correspond
from pipeline.stages.base import StageRun


def published(catalog: Catalog, run: StageRun, summary: dict[str, Any]) -> None:
    observe.materialize(
        catalog.store_path / "correspondence",
        f"correspondence {catalog.name}",
        "dense maps to the reference templates (Zarr)",
        [catalog.store_path / "canonical"],
        {"templates": summary["templates"], "sms": summary["sms"]},
    )
    observe.markdown(
        "sms",
        catalog.name,
        f"# Semantic Matching Score: {catalog.name}\n\n{summary['sms_markdown']}",
        "label transfer through canonical space vs the original-space baseline",
    )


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
