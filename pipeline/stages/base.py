"""What every item stage shares: work items with cache keys, the per-item guard, and a run's outcome.

A stage that works item by item (preprocess, canonicalize, correspond, assets) is an `ItemStage`: how to
prepare a chunk (load what its items share, e.g. the model, once), how to do one item (read its inputs,
call the stage's pure function, write its record), and optionally how to do several at once (one batched
solve). This module is the plain-Python half of the stage runner (`flows.runner.run_stage` is the other,
which chunks the work onto Dask and shows progress):

- `plan_work` (`todo_items`): the items whose record is missing, carries another cache key or is damaged
  (its files checked against their checksums: a damaged record is recomputed); an item that failed under
  the same key is not retried unless asked, or unless an input record caused the failure;
- `process_items`: one chunk, each item guarded and bounded in time and memory (`limits.run_bounded`):
  a failure is that item's outcome and the others go on; a batch that fails is redone one item at a
  time, so that a bad item fails alone;
- `record_outcome` / `finish_run`: failure records kept or cleared, and what is ready afterwards (a
  damaged record whose recompute failed is a failure and not ready, though it carries the current key).
Tests call them directly, with no Prefect or Dask.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from pipeline import store
from pipeline.errors import ShapeFlowError
from pipeline.stages.limits import DEFAULT_LIMITS, ItemLimits, failure_reason, retried, run_bounded
from pipeline.store import FailureRecord


@dataclass(frozen=True)
class Item:
    """One unit of a stage's work: a shape, an asset, an observation."""

    id: str  # the name of its record in the stage's store group
    key: str  # its cache key: what changes its output, and nothing else
    source: str = ""  # what a failure names (a file, or the id)
    data: Any = None  # its own small inputs (a catalog entry, a template/target pair)


@dataclass(frozen=True)
class Outcome:
    """What came of one item: ok, or failed with the reason; `info` is a small JSON summary."""

    id: str
    ok: bool
    seconds: float = 0.0
    reason: str = ""
    info: dict[str, Any] = field(default_factory=dict)
    retry: bool = False  # failed because of an input record (damaged, missing): retried by the next run


@dataclass(frozen=True)
class ItemStage:
    """How a stage does its items (module-level functions, so that Dask pickles them by reference)."""

    name: str  # failures are filed under it
    group: str | None  # the store group with one record per item; None: outcomes are the results
    prepare: Callable[[Any], Any]  # context -> what a chunk's items share (loaded once per chunk)
    run: Callable[[Item, Any], dict[str, Any]]  # one item: writes its record, returns a small summary
    run_batch: Callable[[list[Item], Any], list[dict[str, Any]]] | None = None  # several at once
    check: Callable[[Any], None] | None = None  # once in the flow before any work (a model that loads)
    chunk_size: int = 4  # items per Dask task: tasks should take seconds (docs/STACK.md)
    unit: str = "shape"


def current_records(stage: ItemStage, store_path: Path, items: Sequence[Item]) -> tuple[set[str], dict[str, str]]:
    """(ids whose record is current: its key and whole files, {id: what is wrong} for the damaged ones).

    A record under the item's key is checked against its checksums before it is trusted (reads the
    files, decompresses nothing); a damaged one, or one of an older version's ledger, is not current."""
    records = store.list_records(store_path, stage.group) if stage.group else {}
    current, damaged = set(), {}
    for item in items:
        if records.get(item.id, {}).get("key") != item.key:
            continue
        problem = store.record_problem(store_path, stage.group, item.id)
        if problem is None:
            current.add(item.id)
        else:
            damaged[item.id] = problem
    return current, damaged


@dataclass(frozen=True)
class Work:
    """What a run of a stage has to do: the items, and the records found damaged (recomputed among them)."""

    todo: list[Item]
    damaged: dict[str, str]  # {item id: what is wrong with its record, naming the file}


def plan_work(stage: ItemStage, store_path: Path, items: Sequence[Item], retry_failed: bool = False) -> Work:
    """The items that need work: no current record under their key, and not known to fail with it."""
    current, damaged = current_records(stage, store_path, items) if stage.group else (set(), {})
    failed = {f.shape_id: f.key for f in store.list_failures(store_path, stage.name) if not f.retry}
    todo = [
        item
        for item in items
        if (stage.group is None or item.id not in current)
        and (retry_failed or item.id in damaged or failed.get(item.id) != item.key)
    ]
    return Work(todo, damaged)


def todo_items(stage: ItemStage, store_path: Path, items: Sequence[Item], retry_failed: bool = False) -> list[Item]:
    return plan_work(stage, store_path, items, retry_failed).todo


# OSErrors that another try cannot fix: the input is missing or forbidden, not the filesystem busy.
_PERMANENT_OS_ERRORS = (FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError)


def is_transient(exc: BaseException) -> bool:
    """An I/O error that may pass on a second try (a busy or remote filesystem); never a bad input."""
    return isinstance(exc, OSError | TimeoutError) and not isinstance(exc, _PERMANENT_OS_ERRORS + (ShapeFlowError,))


def run_retrying_io(run: Callable[[Item, Any], dict], item: Item, state: Any, tries: int = 2, delay_s: float = 1.0):
    """`run(item, state)`, tried again after `delay_s` when it failed with a transient I/O error."""
    for attempt in range(tries):
        try:
            return run(item, state)
        except Exception as exc:
            if attempt + 1 == tries or not is_transient(exc):
                raise
            time.sleep(delay_s)
    return None


def _guarded(run: Callable[[Item, Any], dict], item: Item, state: Any, limits: ItemLimits) -> Outcome:
    started = time.perf_counter()
    try:
        info = run_bounded(lambda: run_retrying_io(run, item, state), limits)
    except Exception as exc:  # noqa: BLE001 - one bad item must never stop the others
        return Outcome(item.id, False, time.perf_counter() - started, failure_reason(exc), retry=retried(exc))
    return Outcome(item.id, True, time.perf_counter() - started, info=info or {})


def process_items(
    stage: ItemStage, items: Sequence[Item], context: Any, limits: ItemLimits = DEFAULT_LIMITS
) -> list[Outcome]:
    """Do a chunk of items, each guarded and bounded (see the module docstring); never raises for an item."""
    items = list(items)
    started = time.perf_counter()
    try:
        state = stage.prepare(context)
    except Exception as exc:  # noqa: BLE001 - what the chunk shares is broken: every item says so
        reason = f"{stage.name}: {failure_reason(exc)}"
        return [Outcome(item.id, False, 0.0, reason, retry=retried(exc)) for item in items]
    if stage.run_batch is not None and len(items) > 1:
        try:
            infos = run_bounded(lambda: stage.run_batch(items, state), limits, scale=len(items))
        except Exception:  # noqa: BLE001, S110 - a bad item spoils a shared solve: redo them one by one
            pass
        else:
            each = (time.perf_counter() - started) / len(items)
            return [Outcome(item.id, True, each, info=info) for item, info in zip(items, infos, strict=True)]
    return [_guarded(stage.run, item, state, limits) for item in items]


def crashed(items: Sequence[Item], stage: str, exc: BaseException) -> list[Outcome]:
    """Outcomes of a chunk whose task itself died (a worker crash, a native abort): every item failed."""
    reason = f"{stage} task failed (worker crash or error outside the per-item guard): {failure_reason(exc)}"
    return [Outcome(item.id, False, 0.0, reason) for item in items]


def record_outcome(stage: ItemStage, store_path: Path, item: Item, outcome: Outcome) -> None:
    """Keep the store's failure records true: an item that succeeded loses its old one, a failure gets one."""
    if outcome.ok:
        store.remove_record(store_path, "failures", store.failure_name(stage.name, item.id))
    else:
        failure = FailureRecord(
            stage.name, item.id, item.source or item.id, outcome.reason, item.key, retry=outcome.retry
        )
        store.write_failure(store_path, failure)


@dataclass
class StageRun:
    """The outcome of one run of an item stage over its current items."""

    stage: str
    items: list[Item]
    todo: list[Item]
    outcomes: list[Outcome]
    records: dict[str, dict[str, Any]]  # attrs of the stage group's records after the run
    failures: list[FailureRecord]  # failure records of the current items
    stored: bool = True  # the stage keeps a record per item (else its outcomes are its results)
    damaged: dict[str, str] = field(default_factory=dict)  # records found damaged (recomputed, or not)
    broken: frozenset[str] = frozenset()  # damaged records whose recompute failed: still damaged, not ready

    @property
    def ready(self) -> list[str]:
        """Items whose record is current (for a stage without records: those that succeeded now)."""
        if not self.stored:
            return [o.id for o in self.outcomes if o.ok]
        return [item.id for item in self.items if _current(item, self.records, self.broken)]

    @property
    def keys(self) -> dict[str, str]:
        ready = set(self.ready)
        return {item.id: item.key for item in self.items if item.id in ready}

    def counts(self) -> dict[str, Any]:
        """The figures every stage summary carries."""
        return {
            "attempted": len(self.outcomes),
            "processed": sum(o.ok for o in self.outcomes),
            "skipped": len(self.items) - len(self.todo),
            "failed": [asdict(f) for f in self.failures],
            "damaged": [
                f"{self.stage} {sid}: {problem}; {'recompute failed' if sid in self.broken else 'recomputed'}"
                for sid, problem in sorted(self.damaged.items())
            ],
            "did_work": bool(self.outcomes),
        }


def finish_run(
    stage: ItemStage,
    store_path: Path,
    items: Sequence[Item],
    todo: Sequence[Item],
    outcomes: Sequence[Outcome],
    damaged: dict[str, str] | None = None,
) -> StageRun:
    records = store.list_records(store_path, stage.group) if stage.group else {}
    # A damaged record is current again only when its recompute succeeded now; one that failed is as damaged
    # as before, under the current key: its failure stands and it is not ready.
    broken = frozenset(set(damaged or {}) - {o.id for o in outcomes if o.ok})
    # A failure record of an item whose record is current is stale (a run killed between the two writes).
    ids = {item.id for item in items if not _current(item, records, broken)}
    return StageRun(
        stage=stage.name,
        items=list(items),
        todo=list(todo),
        outcomes=list(outcomes),
        records=records,
        failures=[f for f in store.list_failures(store_path, stage.name) if f.shape_id in ids],
        stored=stage.group is not None,
        damaged=dict(damaged or {}),
        broken=broken,
    )


def _current(item: Item, records: dict[str, dict[str, Any]], broken: frozenset[str]) -> bool:
    """Whether an item's record after a run is current: its key, and not left damaged by a failed recompute."""
    return records.get(item.id, {}).get("key") == item.key and item.id not in broken


def now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


def run_items(
    stage: ItemStage,
    store_path: Path,
    items: Sequence[Item],
    context: Any,
    retry_failed: bool = False,
    limits: ItemLimits = DEFAULT_LIMITS,
) -> StageRun:
    """A whole stage run in this process, in one chunk: what `flows.runner.run_stage` does on Dask."""
    work = plan_work(stage, store_path, items, retry_failed)
    if work.todo and stage.check is not None:
        stage.check(context)
    outcomes = process_items(stage, work.todo, context, limits) if work.todo else []
    for item, outcome in zip(work.todo, outcomes, strict=True):
        record_outcome(stage, store_path, item, outcome)
    return finish_run(stage, store_path, items, work.todo, outcomes, work.damaged)
