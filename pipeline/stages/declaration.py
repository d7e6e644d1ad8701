"""What a stage's declaration is made of (`pipeline.stages.registry` holds the list): `Stage`, its
command-line `Option`s, the run-wide options `shapeflow run` passes on, and the argparse types they use."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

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
