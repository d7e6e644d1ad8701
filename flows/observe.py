"""What a run shows in Prefect: each stage's summary in its run log, artifacts (tables, Markdown, links,
training progress) and the catalog's outputs as Prefect assets, so that the UI draws their lineage.

Artifact keys are `<what>-<catalog>` (lowercase letters, digits and dashes, as Prefect requires), so that
each catalog has one current version of each and its history. Asset keys are `file://` URIs of the store,
the model run folder, the asset library and the report page: a stage's flow "materializes" them, with the
assets it read as upstream dependencies. Nothing here raises for a run: without a run context (a stage
function called from a test) there is nothing to publish to.
"""

from __future__ import annotations

import contextlib
import re
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from prefect import get_run_logger
from prefect.artifacts import (
    create_link_artifact,
    create_markdown_artifact,
    create_progress_artifact,
    create_table_artifact,
    update_progress_artifact,
)
from prefect.assets import Asset, AssetProperties, add_asset_metadata
from prefect.cache_policies import NO_CACHE
from prefect.context import FlowRunContext
from prefect.tasks import MaterializingTask

from flows.interrupts import suppressed

MAX_TABLE_ROWS = 500  # an artifact is for reading in the UI; the full table lives in the files


def in_run() -> bool:
    return FlowRunContext.get() is not None


def artifact_key(what: str, catalog: str) -> str:
    return re.sub(r"[^a-z0-9-]+", "-", f"{what}-{catalog}".lower()).strip("-")


def publish(stage: str, summary: dict[str, Any], describe: Callable[[dict[str, Any]], str]) -> dict[str, Any]:
    """Log the stage's summary (what the CLI prints) with the run logger, and its failures as a table."""
    if not in_run():
        return summary
    get_run_logger().info(describe(summary))
    failed = summary.get("failed") or []
    if failed:
        rows = [
            {
                "item": f.get("shape_id", f.get("file", "")),
                "source": f.get("source", f.get("file", "")),
                "reason": str(f.get("reason", "")).splitlines()[0][:300],
            }
            for f in failed
        ]
        table(f"{stage}-failures", summary.get("catalog", ""), rows, f"{stage}: {len(rows)} item(s) failed")
    return summary


def table(what: str, catalog: str, rows: Sequence[dict[str, Any]], description: str) -> None:
    if in_run():
        create_table_artifact(list(rows)[:MAX_TABLE_ROWS], key=artifact_key(what, catalog), description=description)


def markdown(what: str, catalog: str, text: str, description: str) -> None:
    if in_run():
        create_markdown_artifact(text, key=artifact_key(what, catalog), description=description)


def link(what: str, catalog: str, path: Path, description: str) -> None:
    if in_run():
        uri = Path(path).absolute().as_uri()
        create_link_artifact(uri, link_text=Path(path).name, key=artifact_key(what, catalog), description=description)


@contextlib.contextmanager
def progress(what: str, catalog: str, total: int, every_s: float = 5.0) -> Iterator[Callable[[int, str], None]]:
    """A progress artifact (0-100 %) for a long step; yields `update(done, note)`, sent at most every
    `every_s` seconds, and 100 % at the end of the block when it ends normally."""
    if not in_run() or total <= 0:
        yield lambda done, note="": None
        return
    artifact = create_progress_artifact(0.0, key=artifact_key(what, catalog), description=f"{what} {catalog}")
    last = [0.0]

    def update(done: int, note: str = "") -> None:
        if time.monotonic() - last[0] >= every_s:
            last[0] = time.monotonic()
            with suppressed():  # the UI's progress bar must never stop the work
                update_progress_artifact(artifact, min(100.0, 100.0 * done / total), description=note or None)

    yield update
    update_progress_artifact(artifact, 100.0, description=f"{what} {catalog}: done")


def asset_key(path: Path) -> str:
    """The Prefect asset key of a file or folder: its file:// URI, with the characters keys refuse replaced."""
    return re.sub(r"[\s#?&%\"'<>\[\]{}|\\^`]", "-", Path(path).absolute().as_uri())


def _record_materialization(key: str, metadata: dict[str, Any]) -> None:
    add_asset_metadata(key, metadata)


def materialize(
    path: Path, name: str, description: str, upstream: Sequence[Path] = (), metadata: dict[str, Any] | None = None
) -> None:
    """Declare that this stage (re)wrote the asset at `path` from the `upstream` ones (a lineage edge in the
    UI), with `metadata` (small JSON) on the materialization event."""
    if not in_run():
        return
    asset = Asset(key=asset_key(path), properties=AssetProperties(name=name, description=description))
    task = MaterializingTask(
        fn=_record_materialization,
        assets=[asset],
        asset_deps=[asset_key(p) for p in upstream],
        name=f"materialize-{name.split()[0].lower()}",
        cache_policy=NO_CACHE,
        retries=2,
        retry_delay_seconds=1,
    )
    task(asset.key, metadata or {})
