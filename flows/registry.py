"""The stages as the flows and the CLI use them, all read from the one declaration
(`pipeline.stages.registry.STAGES`): each stage's Prefect flow (imported on first use, so that `status`
needs no Prefect), the module of its `describe(summary)` (the CLI's report of a run), `check(catalog,
**options)` (option checks before any server starts) and `prepare(catalog, options)` (the command's
options resolved once, before the flow runs), and the catalog with every declared section validated.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from types import ModuleType
from typing import Any

from pipeline import catalog as catalog_io
from pipeline.catalog import Catalog
from pipeline.errors import CatalogError
from pipeline.stages.limits import ItemLimits
from pipeline.stages.registry import (
    ITEM_FLOW,
    RUN_OPTIONS,
    Stage,
    by_name,
    pipeline_stages,
    run_options,
    sections,
    stages,
)

__all__ = [
    "RUN_OPTIONS",
    "Stage",
    "by_name",
    "catalog_sections",
    "check",
    "describe",
    "flow_parameters",
    "hooks",
    "load_catalog",
    "load_catalog_file",
    "load_flow",
    "parse_stages",
    "pipeline_stages",
    "prepare",
    "run_options",
    "sections",
    "stages",
]


def hooks(stage: Stage) -> ModuleType:
    """The module of the stage's `describe`, `check`, `prepare` and `published` (default: its flow's)."""
    return importlib.import_module(stage.hooks or stage.flow.split(":")[0])


def load_flow(stage: Stage):
    """The stage's Prefect flow; the generic item flow under the stage's name."""
    module, attribute = stage.flow.split(":")
    flow = getattr(importlib.import_module(module), attribute)
    return flow.with_options(name=stage.name) if flow.name != stage.name else flow


def flow_parameters(
    stage: Stage, catalog_name: str | None, catalog_file: str, show_progress: bool, options: dict[str, Any]
) -> dict[str, Any]:
    """The parameters of the stage's flow: the catalog, its options and, for the generic item flow, its name."""
    named = {"stage": stage.name} if stage.flow == ITEM_FLOW else {}
    where = {"catalog_name": catalog_name, "catalog_file": catalog_file} if stage.catalog else {}
    return {**where, **named, "show_progress": show_progress, **options}


def describe(stage: Stage, summary: dict[str, Any]) -> str:
    own = getattr(hooks(stage), "describe", None)
    if own is None:
        from flows.runner import describe_counts

        return "\n".join(describe_counts(stage.name, summary, summary.get("shapes", len(summary.get("failed", ())))))
    return own(summary)


def catalog_sections() -> dict[str, type]:
    """What a catalog entry may hold besides its source: the declared stage sections, and `limits:` (the time
    and memory bounds one item of any stage runs under)."""
    return {**sections(), "limits": ItemLimits}


def load_catalog(catalog_file: str | Path, name: str) -> Catalog:
    """The catalog `name`, every section validated (parsed once per process and file content)."""
    return catalog_io.load_catalog(catalog_file, name, catalog_sections())


def load_catalog_file(catalog_file: str | Path) -> dict[str, Catalog]:
    return catalog_io.load_catalog_file(catalog_file, catalog_sections())


def parse_stages(stages: list[str] | str | None) -> list[str]:
    """Pipeline stages to run, in order; None or "all" means every stage."""
    names = pipeline_stages()
    if stages is None or stages == "all" or stages == ["all"]:
        return list(names)
    if isinstance(stages, str):
        stages = [s for s in stages.replace(",", " ").split() if s]
    unknown = sorted(set(stages) - set(names))
    if unknown:
        raise CatalogError(f"unknown stage(s) {unknown}; valid stages are {list(names)}")
    return [s for s in names if s in stages]


def check(stage: Stage, catalog: Catalog, options: dict[str, Any]) -> None:
    """The stage's own option checks, if it has any (before any server or cluster starts)."""
    own = getattr(hooks(stage), "check", None)
    if own is not None:
        own(catalog, **{k: v for k, v in options.items() if k in {o.param for o in stage.options}})


def prepare(stage: Stage, catalog: Catalog | None, options: dict[str, Any]) -> dict[str, Any]:
    """The flow's parameters from the command's options, resolved once before any server starts: by the
    stage's `prepare` (which checks them: the catalog's section with the overrides applied, train's and
    reconstruct's configs), else its `check` and the options as they are."""
    own = getattr(hooks(stage), "prepare", None)
    if own is not None:
        return own(catalog, options)
    check(stage, catalog, options)
    return options
