"""The one stage runner: list the work, compare cache keys, chunk it onto Dask, guard each item, record
failures, report progress (a bar on a terminal; otherwise lines on stderr every few minutes, with the rate
and the time left: `observe.Progress`; lines in the run log). Every item stage runs through
`run_stage`.

The per-item work is `pipeline.stages.base.process_items` (plain Python, each item guarded and bounded by
the catalog's `limits:`), run here in one Prefect task per chunk on the flow's task runner (Dask). A chunk
whose task dies (a crashed worker) fails its items, recorded; the run goes on; a chunk task that raises an
I/O error that may pass is retried by Prefect (`transient`), a bad input never is. Dask is started only when
a stage submits its first chunk (flows/cluster.py). A record is current only when its key matches and its
files pass their checksums (`plan_work`); damaged ones are recomputed and named in the summary. The
store's writer lock is the command's (flows.cli) or the pipeline flow's.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from prefect import task
from prefect.cache_policies import NO_CACHE
from prefect.futures import as_completed
from tqdm import tqdm

from flows import observe
from flows.interrupts import reraise_if_interrupted
from pipeline import diskspace
from pipeline.catalog import Catalog
from pipeline.errors import DiskFullError
from pipeline.stages.base import (
    Item,
    ItemStage,
    Outcome,
    StageRun,
    crashed,
    finish_run,
    is_transient,
    plan_work,
    process_items,
    record_outcome,
)
from pipeline.stages.limits import DEFAULT_LIMITS, ItemLimits

LOG_EVERY_S = observe.LOG_EVERY_S  # progress lines in the run log, at most this often


def transient(task, task_run, state) -> bool:
    """Prefect retry condition: retry a task whose failure was I/O that may pass (a bad input is not)."""
    try:
        state.result()
    except Exception as exc:  # noqa: BLE001 - the failure's exception is what we classify
        return is_transient(exc)
    return False


# Retries where a retry can help: a task that raised an I/O error (a busy shared filesystem, the API).
IO_RETRIES = {"retries": 2, "retry_delay_seconds": 2, "retry_condition_fn": transient}


@task(name="stage-chunk", cache_policy=NO_CACHE, **IO_RETRIES)
def stage_chunk(stage: ItemStage, items: list[Item], context: Any, limits: ItemLimits) -> list[Outcome]:
    """A chunk of a stage's items, each guarded and bounded (on a Dask worker)."""
    return process_items(stage, items, context, limits)


def chunked(items: Sequence, size: int) -> list[list]:
    size = max(1, int(size))
    return [list(items[i : i + size]) for i in range(0, len(items), size)]


def run_stage(
    stage: ItemStage,
    catalog: Catalog,
    items: Sequence[Item],
    context: Any,
    retry_failed: bool = False,
    chunk_size: int | None = None,
    show_progress: bool = True,
) -> StageRun:
    """Do every item of `items` whose record is not current; returns what came of it (see the module doc)."""
    store_path = catalog.store_path
    work = plan_work(stage, store_path, items, retry_failed)
    todo = work.todo
    if todo and stage.check is not None:
        stage.check(context)
    needed, space = _check_space(stage, catalog, len(todo)) if todo else (0, "")
    limits = catalog.settings.get("limits") or DEFAULT_LIMITS
    submit = stage_chunk.with_options(name=f"{stage.name}-chunk").submit
    futures = {submit(stage, chunk, context, limits): chunk for chunk in chunked(todo, chunk_size or stage.chunk_size)}
    by_id = {item.id: item for item in todo}
    outcomes: list[Outcome] = []
    # a bar on a terminal; lines otherwise (--no-progress, stderr to a file): observe.Progress
    bar = tqdm(
        total=len(todo), desc=f"{stage.name} {catalog.name}", unit=stage.unit, disable=None if show_progress else True
    )
    log = _progress_log(stage, catalog.name, len(items), len(todo), space, observe.lines_wanted(show_progress))
    for future in as_completed(list(futures)):
        try:
            done = future.result()
        except Exception as exc:  # noqa: BLE001 - isolate the chunk, keep the run going (not an interrupt)
            reraise_if_interrupted(exc)
            done = crashed(futures[future], stage.name, exc)
        _stop_when_disk_full(stage, catalog, done, needed)
        for outcome in done:
            record_outcome(stage, store_path, by_id[outcome.id], outcome)
        outcomes.extend(done)
        bar.update(len(done))
        bar.set_postfix(failed=sum(not o.ok for o in outcomes))
        log(outcomes)
    bar.close()
    return finish_run(stage, store_path, items, todo, outcomes, work.damaged)


def _check_space(stage: ItemStage, catalog: Catalog, todo: int) -> tuple[int, str]:
    """(bytes needed, what was checked); DiskFullError when the store's filesystem has less free than the
    stage's estimate: `todo` records sized like those it holds (the assets' files as much again)."""
    needed = diskspace.estimate(catalog.store_path / (stage.group or "failures"), todo)
    needed *= 2 if stage.group == "assets" else 1
    return needed, diskspace.require(stage.name, catalog.store_path.parent, needed)


def _stop_when_disk_full(stage: ItemStage, catalog: Catalog, outcomes: Sequence[Outcome], needed: int) -> None:
    """An item failed for want of disk space is not its own failure: the stage stops, naming the file."""
    for outcome in outcomes:
        path = None if outcome.ok else diskspace.full_in_reason(outcome.reason)
        if path is not None:
            where = path or catalog.store_path
            raise DiskFullError(stage.name, where, diskspace.free_bytes(where), needed)


def _progress_log(stage: ItemStage, catalog: str, total: int, todo: int, space: str = "", lines: bool = True):
    """A function of the outcomes so far that reports progress now and then (`observe.Progress`: lines on
    stderr when `lines`, and the run log): what there is to do first, the counts, the rate and the time left
    every few minutes, the counts and the time at the end."""
    what = stage.name if stage.group in (None, stage.name) else f"{stage.name} ({stage.group})"
    unit = stage.unit or "item"
    plural = unit if total == 1 else f"{unit}s"
    to_do = f"{what}: {todo} of {total} {plural} to do"
    observe.say(catalog, to_do, stderr=lines, log=False)
    observe.say(catalog, f"{to_do}; {space}" if space else to_do, stderr=False)  # the run log: and the disk
    progress = observe.Progress(catalog, what, todo, unit, lines)

    def log(outcomes: list[Outcome]) -> None:
        counts = f"{len(outcomes)}/{todo} done, {sum(not o.ok for o in outcomes)} failed"
        (progress.end if len(outcomes) == todo else progress.update)(len(outcomes), counts)

    return log


def describe_counts(stage: str, summary: dict[str, Any], total: int) -> list[str]:
    """The CLI's lines for an item stage: counts, then each failure."""
    lines = [
        f"{stage} {summary['catalog']}: {total} items, {summary['processed']} computed, "
        f"{summary['skipped']} up to date, {len(summary['failed'])} failed ({summary['seconds']:.1f} s)"
    ]
    lines += [f"  DAMAGED {damage}" for damage in summary.get("damaged", [])]
    return lines + [f"  FAILED {f['shape_id']}: {f['reason'].splitlines()[0][:300]}" for f in summary["failed"]]
