"""The stages, declared once: every other list of them derives from `STAGES` here.

A `Stage` names everything the rest of the project asks of a stage: its command's help, the class of its
catalog section (validated when the catalog is loaded; a section no stage reads is refused), its per-item
work (`items`, an `ItemStage`: its record group; `plan` lists the items, `finish` writes the manifest), the
record groups it owns, whether it runs on Dask and in `shapeflow run` (in this order), its command-line
options and its Prefect flow (`flow`, "module:attribute"; the default is the one generic per-item flow,
`flows.stage:item_flow`). What derives from it:

- the CLI's commands and options, `shapeflow run`'s stages and the options it passes each stage
  (`flows.registry`, `flows.cli`, `flows.pipeline`), and `status`'s rows (`flows.status`);
- the store's groups (`pipeline.store.stage_groups`: created by `init_store`, swept by
  `clean_temporaries`, checked by `verify`) and the stage that recomputes a group's records (`owners`:
  `verify --repair` files a retried failure under it).

A new per-shape stage is its module (the pure function, its config), one declaration line (`per_shape(...)`
in `_built_in`'s list, at its place in the order; or `declare(per_shape(...), after=...)` anywhere) and
its test. `declared(stage)` is the same for the duration of a block (tests).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

from pipeline import store
from pipeline.errors import CatalogError
from pipeline.stages.declaration import (  # noqa: F401 - the declaration's parts, named here too
    FAIL,
    GPUS,
    INTERPOLATE_OPTIONS,
    ITEM_FLOW,
    PRESET,
    RECONSTRUCT_OPTIONS,
    RETRAIN,
    RETRY,
    RUN_OPTIONS,
    STEPS,
    WORLD,
    Option,
    Stage,
    at_least,
    chunk_option,
    preset_option,
    variant_list,
)

STAGES: list[Stage] = []


def declare(stage: Stage, after: str | None = None) -> Stage:
    """Add a stage to the declaration (at the end, or right after the stage named `after`)."""
    if any(s.name == stage.name for s in STAGES):
        raise CatalogError(f"a stage named {stage.name!r} is declared already")
    taken = {group for s in STAGES for group in s.record_groups}
    if clash := sorted(taken & set(stage.record_groups)):
        raise CatalogError(f"stage {stage.name!r}: store group(s) {clash} belong to another stage")
    at = len(STAGES) if after is None else [s.name for s in STAGES].index(after) + 1
    STAGES.insert(at, stage)
    store.declare_groups(*stage.record_groups)
    return stage


def undeclare(name: str) -> None:
    for stage in [s for s in STAGES if s.name == name]:
        STAGES.remove(stage)
        store.forget_groups(*stage.record_groups)


@contextlib.contextmanager
def declared(stage: Stage, after: str | None = None) -> Iterator[Stage]:
    """`stage` declared for the duration of the block."""
    declare(stage, after)
    try:
        yield stage
    finally:
        undeclare(stage.name)


def stages() -> tuple[Stage, ...]:
    return tuple(STAGES)


def by_name() -> dict[str, Stage]:
    return {stage.name: stage for stage in STAGES}


def pipeline_stages() -> tuple[str, ...]:
    """`shapeflow run`'s stages, in order."""
    return tuple(stage.name for stage in STAGES if stage.pipeline)


def sections() -> dict[str, type]:
    """{stage name: the class of its catalog section} for the stages that have one."""
    return {stage.name: stage.config for stage in STAGES if stage.config is not None}


def record_groups() -> tuple[str, ...]:
    """Every store group a stage writes, in the stages' order, and `failures` last (the store's groups)."""
    return tuple(dict.fromkeys([g for stage in STAGES for g in stage.record_groups] + [store.FAILURES]))


def owners() -> dict[str, str]:
    """{store group: the stage that recomputes its records} (a group of a stage's per-item work)."""
    return {s.items.group: s.name for s in STAGES if s.items is not None and s.items.group}


def run_options(stage: Stage, given: dict[str, Any]) -> dict[str, Any]:
    """The run-wide options `stage` declares, with the values of `given` ({param: value})."""
    return {o.param: given[o.param] for o in stage.options if o in RUN_OPTIONS and o.param in given}


def _built_in() -> None:
    """The project's stages, in `shapeflow run`'s order (imported once, with this module)."""
    from pipeline.stages import assets, canonicalize, correspond, preprocess
    from pipeline.stages.reconstruct import ReconstructSettings
    from pipeline.stages.train import TrainSettings

    for stage in (
        Stage(
            "preprocess",
            "repair, normalise, simplify and sample every shape into Zarr",
            preprocess.PreprocessConfig,
            items=preprocess.SHAPES,
            groups=(preprocess.SURVEY.group,),
            flow="flows.preprocess:preprocess_flow",
            options=(chunk_option(4, "shapes"), FAIL, RETRY),
        ),
        Stage(
            "train",
            "train the hub-and-spoke deformation space (or embed new shapes)",
            TrainSettings,
            flow="flows.train:train_flow",
            options=(PRESET, STEPS, RETRAIN, WORLD, GPUS),
        ),
        Stage(
            "canonicalize",
            "deform every shape to the hub (canonical coordinates)",
            items=canonicalize.SHAPES,
            plan=canonicalize.plan_catalog,
            finish=canonicalize.finish_stage,
            hooks="flows.canonicalize",
            options=(chunk_option(unit="shapes"), RETRY),
        ),
        Stage(
            "correspond",
            "dense correspondence maps, label transfer and the SMS table",
            correspond.CorrespondConfig,
            items=correspond.SHAPES,
            plan=correspond.plan_catalog,
            finish=correspond.finish_stage,
            hooks="flows.correspond",
            options=(chunk_option(unit="shapes"), RETRY),
        ),
        Stage(
            "assets",
            "deform templates into every target: the annotated asset library",
            assets.AssetsConfig,
            items=assets.PAIRS,
            groups=(assets.TEMPLATES,),
            plan=assets.plan_catalog,
            finish=assets.finish_stage,
            hooks="flows.assets",
            options=(chunk_option(unit="assets"), RETRY),
        ),
        Stage(
            "report",
            "write the HTML report of a catalog's outputs",
            flow="flows.report:report_flow",
            dask=False,
            run_summary=True,
        ),
        Stage(
            "reconstruct",
            "complete meshes from point clouds by retrieval + deformation",
            ReconstructSettings,
            flow="flows.reconstruct:reconstruct_flow",
            pipeline=False,
            options=RECONSTRUCT_OPTIONS,
        ),
        Stage(
            "interpolate",
            "pose interpolation between meshes of one connectivity",
            flow="flows.interpolate:interpolate_flow",
            dask=False,
            pipeline=False,
            catalog=False,
            options=INTERPOLATE_OPTIONS,
        ),
    ):
        declare(stage)


_built_in()
