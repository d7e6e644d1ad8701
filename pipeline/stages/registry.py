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

A new per-shape stage is its module (the pure function, its config, `per_shape(...)`), one `declare(...)`
line (here, in `BUILT_IN`'s order; or anywhere, with `after=`) and its test. `declared(stage)` is the same
for the duration of a block (tests).
"""

from __future__ import annotations

import argparse
import contextlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

from pipeline import store
from pipeline.errors import CatalogError
from pipeline.stages.base import ItemStage

ITEM_FLOW = "flows.stage:item_flow"  # the one generic flow of a stage of items (plan, run_stage, finish)


@dataclass(frozen=True)
class Option:
    """A command-line option of a stage: argparse flags and arguments; it sets flow parameter `param`.

    Run-wide options (`RUN_OPTIONS`: `--retry-failed`, `--preset`, ...) are shared objects: `shapeflow run`
    passes a stage the value of each of them the stage declares, and nothing else."""

    flags: tuple[str, ...]
    param: str
    args: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Stage:
    name: str
    help: str
    config: type | None = None  # the class of its catalog section; None: the stage has no section
    items: ItemStage | None = None  # its per-item work (for the generic flow)
    plan: Callable[..., tuple[list, Any]] | None = None  # (catalog) -> (items, context)
    finish: Callable[..., dict[str, Any]] | None = None  # (catalog, run, context, seconds) -> summary
    groups: tuple[str, ...] = ()  # store groups it writes besides `items.group` (its records)
    flow: str = ITEM_FLOW  # "module:attribute" of its Prefect flow
    hooks: str | None = None  # module of its `describe(summary)`, `check(catalog, **options)`, `published(...)`
    dask: bool = True  # its items run on Dask (a LocalCluster or --dask-address)
    pipeline: bool = True  # one of `shapeflow run`'s stages
    catalog: bool = True  # its command names a catalog (interpolate's is optional: --catalog)
    run_summary: bool = False  # its flow takes `run`: the summaries of the run's stages so far (report)
    options: tuple[Option, ...] = ()

    @property
    def record_groups(self) -> tuple[str, ...]:
        own = (self.items.group,) if self.items is not None and self.items.group else ()
        return tuple(dict.fromkeys((*self.groups, *own)))


RETRY = Option(("--retry-failed",), "retry_failed", {"action": "store_true", "help": "retry items that failed"})
FAIL = Option(("--fail-on-error",), "fail_on_error", {"action": "store_true", "help": "exit non-zero on failures"})
STEPS = Option(("--steps",), "steps", {"type": int, "default": None, "help": "training steps (overrides the catalog)"})
RETRAIN = Option(("--retrain",), "retrain", {"action": "store_true", "help": "train anew even if reusable"})
WORLD = Option(
    ("--world-size",),
    "world_size",
    {
        "type": int,
        "default": None,
        "help": "data-parallel training processes (torchrun; one GPU each); default: --gpus, or 1",
    },
)
GPUS = Option(
    ("--gpus",),
    "gpus",
    {
        "type": int,
        "default": None,
        "help": "GPUs the train task asks a --dask-address cluster for (workers: --resources GPU=n)",
    },
)


def preset_option() -> Option:
    from shapeflow_model import TrainConfig

    presets = tuple(TrainConfig.PRESETS)
    return Option(
        ("--preset",), "preset", {"default": None, "choices": presets, "help": "model preset: light or paper"}
    )


PRESET = preset_option()


def chunk_option(default: int | None = None, unit: str = "items") -> Option:
    """`--chunk-size`: the one name of a stage's items per Dask task (default: the stage's own)."""
    shown = f" (default {default})" if default else " (default: the stage's own)"
    return Option(
        ("--chunk-size",), "chunk_size", {"type": int, "default": default, "help": f"{unit} per Dask task{shown}"}
    )


def at_least(minimum: int) -> Callable[[str], int]:
    """argparse type: an integer >= `minimum` (a LocalCluster of 0 workers would wait forever for one)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value

    return parse


def variant_list(text: str) -> list[str]:
    """argparse type: a comma-separated subset of the pose-interpolation variants."""
    from shapeflow_model import POSE_VARIANTS as VARIANTS

    names = [v for v in text.split(",") if v]
    unknown = sorted(set(names) - set(VARIANTS))
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"unknown variant(s) {unknown}; valid are {list(VARIANTS)}")
    return names


RECONSTRUCT_OPTIONS = (
    Option(("--input",), "input_dir", {"default": None, "help": "folder of point clouds (PLY, XYZ, NPY)"}),
    Option(("--heldout",), "heldout", {"default": None, "help": "a preprocessed catalog giving noisy inputs"}),
    Option(
        ("--no-finetune",),
        "fine_tune",
        {"action": "store_const", "const": False, "default": None, "help": "deform with the trained network as it is"},
    ),
    Option(("--top-k",), "top_k", {"type": int, "default": None, "help": "templates per observation (5)"}),
    Option(
        ("--retrieval",),
        "retrieval",
        {
            "choices": ("latent", "fit"),
            "default": None,
            "help": "latent: nearest in latent space (the paper, default); "
            "fit: every template deformed, best fits kept",
        },
    ),
    Option(("--points",), "n_points", {"type": int, "default": None, "help": "input points per shape (300)"}),
    Option(("--noise",), "noise", {"type": float, "default": None, "help": "noise std on inputs (0.005)"}),
    Option(
        ("--no-normalize",), "normalize", {"action": "store_false", "help": "input points are already in the unit cube"}
    ),
    Option(("--force",), "force", {"action": "store_true", "help": "recompute even if up to date"}),
    Option(
        ("--out",),
        "out_dir",
        {
            "default": None,
            "help": "output folder (default: the catalog's reports/reconstruction); "
            "an earlier run there is kept beside it",
        },
    ),
)
INTERPOLATE_OPTIONS = (
    Option(
        ("meshes",), "meshes", {"nargs": "*", "help": "two or more key-frame meshes (default: the built-in figure)"}
    ),
    Option(("--out",), "out_dir", {"default": None, "help": "output folder (default data/05_reports/pose)"}),
    Option(
        ("--variants",),
        "variants",
        {"default": None, "type": variant_list, "help": "comma-separated subset of the flow variants (default all)"},
    ),
    Option(("--steps",), "steps", {"type": int, "default": None, "help": "training steps per variant (paper: 1000)"}),
    Option(
        ("--vertices-per-step",),
        "vertices_per_step",
        {"type": int, "default": None, "help": "vertices drawn per step (0: all; CPU default 128)"},
    ),
    Option(
        ("--edges-per-step",),
        "edges_per_step",
        {"type": int, "default": None, "help": "edges drawn per step (0: all; CPU default 32)"},
    ),
    Option(
        ("--max-seconds",),
        "max_seconds",
        {"type": float, "default": None, "help": "wall-clock budget per variant (CPU default 160)"},
    ),
    Option(
        ("--frames",),
        "frames_per_segment",
        {"type": at_least(2), "default": 21, "help": "frames per segment in the outputs (>= 2)"},
    ),
)

# The options `shapeflow run` takes for its stages: each stage that declares one gets the run's value.
RUN_OPTIONS = (PRESET, STEPS, RETRAIN, FAIL, RETRY, WORLD, GPUS)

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
