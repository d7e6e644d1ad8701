"""A stage that turns each preprocessed shape into one record of its own, written from its pure function.

`per_shape(name, function, config, group, reads, help)` is the whole declaration of such a stage: its
pure `function(arrays, cfg) -> arrays` (the arrays it `reads` of the shape's preprocessed record in, the
arrays of its own record out), the class of its catalog section, and its record group. It gives the
`Stage` its plan (every preprocessed shape, keyed by its preprocess key, the config and `version`), its
`ItemStage` (each shape read, computed and written on a Dask worker, guarded like every item) and its
finish (a plain `records.Manifest` of the ready shapes, and the summary of counts the CLI prints).
`pipeline.stages.registry.declare(per_shape(...))` makes it a command, a step of `shapeflow run`, a row of
`status`, a store group `verify` checks and `--repair` hands back to it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import store
from pipeline.catalog import Catalog
from pipeline.config import config_dict
from pipeline.files import content_key
from pipeline.records import Manifest, preprocessed
from pipeline.stages.base import Item, ItemStage, StageRun, now
from pipeline.stages.declaration import RETRY, Stage, chunk_option

ShapeFunction = Callable[[Mapping[str, np.ndarray], Any], Mapping[str, np.ndarray]]


@dataclass(frozen=True)
class Context:
    """What every item of a per-shape stage shares (pickled to the workers; the function by reference)."""

    store_path: Path
    group: str
    function: ShapeFunction
    reads: tuple[str, ...]
    cfg: Any


def _prepare(ctx: Context) -> Context:
    return ctx


def _run(item: Item, ctx: Context) -> dict[str, Any]:
    arrays, _ = store.read_record(ctx.store_path, "shapes", item.id, list(ctx.reads))
    out = {name: np.asarray(value) for name, value in ctx.function(arrays, ctx.cfg).items()}
    store.write_record(ctx.store_path, ctx.group, item.id, out, {"key": item.key})
    return {}


def per_shape(
    name: str,
    function: ShapeFunction,
    config: type | None,
    group: str,
    reads: tuple[str, ...] = ("vertices",),
    help: str = "",
    version: str = "1",
    chunk_size: int = 4,
) -> Stage:
    """The declaration of a per-shape stage (see the module doc)."""

    def plan(catalog: Catalog) -> tuple[list[Item], Context]:
        cfg = catalog.config(name) if config is not None else None
        shapes = preprocessed(catalog.store_path, catalog.name)
        settings = config_dict(cfg) if cfg is not None else {}
        items = [Item(sid, content_key(name, version, shapes.keys[sid], settings)) for sid in shapes.ready]
        return items, Context(catalog.store_path, group, function, tuple(reads), cfg)

    def finish(catalog: Catalog, run: StageRun, context: Context, seconds: float) -> dict[str, Any]:
        summary = {"catalog": catalog.name, "shapes": len(run.items), **run.counts(), "seconds": seconds}
        manifest = Manifest(ready=tuple(run.ready), keys=run.keys, last_run=now(), processed=summary["processed"])
        store.write_manifest(catalog.store_path, name, manifest.to_dict() | {"seconds": seconds})
        return summary

    items = ItemStage(name=name, group=group, prepare=_prepare, run=_run, chunk_size=chunk_size)
    help = help or f"{name}: one {group} record per preprocessed shape"
    return Stage(
        name, help, config, items=items, plan=plan, finish=finish, options=(chunk_option(unit="shapes"), RETRY)
    )
