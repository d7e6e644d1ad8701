"""What a run shows in Prefect: each stage's summary in its run log, artifacts (tables, Markdown, links,
training progress) and the catalog's outputs as Prefect assets, so that the UI draws their lineage.

Artifact keys are `<what>-<catalog>` (lowercase letters, digits and dashes, as Prefect requires), so that
each catalog has one current version of each and its history. Asset keys are `file://` URIs of the store,
the model run folder, the asset library and the report page: a stage's flow "materializes" them, with the
assets it read as upstream dependencies. Nothing here raises for a run: without a run context (a stage
function called from a test) there is nothing to publish to.

A long run is also readable without a terminal (`say`, `Progress`, `stage_started`/`stage_finished`): when
no progress bar shows (`--no-progress`, or stderr not a terminal) each stage's start and end and, every
`progress_every_s()` seconds (default 180; SHAPEFLOW_PROGRESS_EVERY_S), its progress are lines on stderr,
each `shapeflow <command> <catalog>: ...` (greppable: `started`, `done,`, `left`, `finished in`); the run
log gets the same lines.
"""

from __future__ import annotations

import contextlib
import os
import re
import sys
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
PROGRESS_EVERY_S = 180.0  # a progress line at most this often (SHAPEFLOW_PROGRESS_EVERY_S overrides it)
LOG_EVERY_S = 10.0  # the run log's progress lines, at most this often
MAX_WRONG_LINES = 20  # a stage's FAILED / DAMAGED lines after its `finished` line, at most
COMMAND = ["shapeflow"]  # what the lines start with: the CLI sets `shapeflow <command>` (`announce_as`)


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


def announce_as(command: str) -> None:
    """The lines' prefix for this process (the CLI: `shapeflow run`, `shapeflow train`, ...)."""
    COMMAND[:] = [command]


def progress_every_s() -> float:
    """Seconds between two progress lines: SHAPEFLOW_PROGRESS_EVERY_S, else PROGRESS_EVERY_S."""
    try:
        return max(0.0, float(os.environ.get("SHAPEFLOW_PROGRESS_EVERY_S", PROGRESS_EVERY_S)))
    except ValueError:
        return PROGRESS_EVERY_S


def lines_wanted(show_progress: bool) -> bool:
    """Whether progress goes out as lines: when no bar shows (turned off, or stderr is not a terminal)."""
    return not show_progress or not sys.stderr.isatty()


def say(catalog: str, text: str, stderr: bool = True, log: bool = True) -> None:
    """One line, `shapeflow <command> <catalog>: text`, on stderr and in the run log (when in one)."""
    line = f"{COMMAND[0]} {catalog}: {text}"
    if stderr:
        with suppressed():  # a closed stderr must not stop the work
            print(line, file=sys.stderr, flush=True)
    if log and in_run():
        get_run_logger().info(line)


def duration(seconds: float) -> str:
    """`8 s`, `20 min`, `2.5 h`: a duration as a person reads it in a log."""
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 90 * 60:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


class Progress:
    """A long step's progress as lines: `<what>: 6/12 done, 0 failed, 0.8 shapes/s, about 8 s left` on
    stderr every `progress_every_s()` (when `lines`; a bar shows it otherwise) and in the run log every
    LOG_EVERY_S; the rate is of this process's work (a resumed run counts from where it resumed)."""

    def __init__(self, catalog: str, what: str, total: int, unit: str = "item", lines: bool = True, start: int = 0):
        self.catalog, self.what, self.total, self.unit, self.lines = catalog, what, total, unit, lines
        self.started = self.printed = self.logged = time.monotonic()
        self.start = start
        self.every = progress_every_s()

    def text(self, done: int, counts: str) -> str:
        rate = (done - self.start) / max(time.monotonic() - self.started, 1e-9)
        left = f", about {duration((self.total - done) / rate)} left" if rate > 0 and done < self.total else ""
        return f"{self.what}: {counts}, {rate:.2g} {self.unit}s/s{left}"

    def update(self, done: int, counts: str) -> None:
        """`counts` (`6/12 done, 0 failed`, `step 500/3000, loss 0.0123`) with the rate and the time left, when
        one is due."""
        now = time.monotonic()
        due_line = self.lines and now - self.printed >= self.every
        due_log = in_run() and now - self.logged >= LOG_EVERY_S
        if not (due_line or due_log) or done >= self.total:
            return
        self.printed = now if due_line else self.printed
        self.logged = now if due_log else self.logged
        say(self.catalog, self.text(done, counts), stderr=due_line, log=due_log)

    def end(self, done: int, counts: str) -> None:
        """The step's last line (always): `<what>: 12/12 done, 0 failed in 15 s`."""
        say(self.catalog, f"{self.what}: {counts} in {duration(time.monotonic() - self.started)}", self.lines)


def stage_started(stage: str, catalog: str, detail: str = "") -> float:
    """`<stage> started` on stderr and in the run log; returns the time to pass to `stage_finished`."""
    say(catalog, f"{stage} started" + (f" ({detail})" if detail else ""))
    return time.perf_counter()


def stage_finished(stage: str, catalog: str, began: float, summary: str) -> None:
    """`<stage> finished in 15 s: <the first line of its summary>`, then its lines that say something went
    wrong (`<stage>: FAILED ...`, DAMAGED, warning), the first MAX_WRONG_LINES of them."""
    first, *rest = (summary or "").splitlines() or [""]
    say(catalog, f"{stage} finished in {duration(time.perf_counter() - began)}: {first}")
    wrong = [line.strip() for line in rest if line.strip().startswith(("DAMAGED", "FAILED", "warning"))]
    for line in wrong[:MAX_WRONG_LINES]:
        say(catalog, f"{stage}: {line}")
    if len(wrong) > MAX_WRONG_LINES:
        say(catalog, f"{stage}: ... and {len(wrong) - MAX_WRONG_LINES} more (`shapeflow status` lists them)")
