"""The stages, written once: the pipeline flow, the CLI and `status` all read this list.

Each `Stage` names its Prefect flow (imported on first use, so that `status` needs no Prefect), the class
of its catalog section (every section is validated when the catalog is loaded, before any server or
cluster starts; a section no stage reads is refused), whether it runs on Dask (its items; train: its one
task, when it asks a cluster of the user's for GPUs), whether `shapeflow
run` includes it (in this order), and its own command-line options (each sets the flow parameter of the
same name). A flow module also holds `describe(summary) -> str` (the CLI's report of a run) and may hold
`check(catalog, **options)` (option checks before any server starts).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

from pipeline import catalog as catalog_io
from pipeline.catalog import Catalog
from pipeline.errors import CatalogError
from pipeline.stages.assets import AssetsConfig
from pipeline.stages.correspond import CorrespondConfig
from pipeline.stages.limits import ItemLimits
from pipeline.stages.preprocess import PreprocessConfig
from pipeline.stages.reconstruct import ReconstructSettings
from pipeline.stages.train import TrainSettings
from shapeflow_model import TrainConfig


@dataclass(frozen=True)
class Option:
    """A command-line option of a stage: argparse flags and arguments; it sets flow parameter `param`."""

    flags: tuple[str, ...]
    param: str
    args: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Stage:
    name: str
    flow: str  # "module:attribute" of its Prefect flow
    help: str
    config: type | None = None  # the class of its catalog section; None: the stage has no section
    dask: bool = True  # its items run on Dask (a LocalCluster or --dask-address)
    pipeline: bool = True  # one of `shapeflow run`'s stages
    options: tuple[Option, ...] = ()

    def module(self) -> ModuleType:
        return importlib.import_module(self.flow.split(":")[0])

    def load_flow(self):
        return getattr(self.module(), self.flow.split(":")[1])


RETRY = Option(("--retry-failed",), "retry_failed", {"action": "store_true", "help": "retry items that failed"})
PRESETS = tuple(TrainConfig.PRESETS)
PRESET = Option(
    ("--preset",), "preset", {"default": None, "choices": PRESETS, "help": "model preset: light (CPU default) or paper"}
)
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
FAIL = Option(("--fail-on-error",), "fail_on_error", {"action": "store_true", "help": "exit non-zero on failures"})

STAGES: tuple[Stage, ...] = (
    Stage(
        "preprocess",
        "flows.preprocess:preprocess_flow",
        "repair, normalise, simplify and sample every shape into Zarr",
        PreprocessConfig,
        options=(
            Option(("--chunk-size",), "chunk_size", {"type": int, "default": 4, "help": "shapes per Dask task"}),
            FAIL,
            RETRY,
        ),
    ),
    Stage(
        "train",
        "flows.train:train_flow",
        "train the hub-and-spoke deformation space (or embed new shapes)",
        TrainSettings,
        options=(PRESET, STEPS, RETRAIN, WORLD, GPUS),
    ),
    Stage(
        "canonicalize",
        "flows.canonicalize:canonicalize_flow",
        "deform every shape to the hub (canonical coordinates)",
        options=(RETRY,),
    ),
    Stage(
        "correspond",
        "flows.correspond:correspond_flow",
        "dense correspondence maps, label transfer and the SMS table",
        CorrespondConfig,
        options=(RETRY,),
    ),
    Stage(
        "assets",
        "flows.assets:assets_flow",
        "deform templates into every target: the annotated asset library",
        AssetsConfig,
        options=(RETRY,),
    ),
    Stage("report", "flows.report:report_flow", "write the HTML report of a catalog's outputs", dask=False),
    Stage(
        "reconstruct",
        "flows.reconstruct:reconstruct_flow",
        "complete meshes from point clouds by retrieval + deformation",
        ReconstructSettings,
        pipeline=False,
        options=(
            Option(("--input",), "input_dir", {"default": None, "help": "folder of point clouds (PLY, XYZ, NPY)"}),
            Option(("--heldout",), "heldout", {"default": None, "help": "a preprocessed catalog giving noisy inputs"}),
            Option(
                ("--no-finetune",),
                "fine_tune",
                {
                    "action": "store_const",
                    "const": False,
                    "default": None,
                    "help": "deform with the trained network as it is",
                },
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
                ("--no-normalize",),
                "normalize",
                {"action": "store_false", "help": "input points are already in the unit cube"},
            ),
            Option(("--force",), "force", {"action": "store_true", "help": "recompute even if up to date"}),
            Option(
                ("--out",),
                "out_dir",
                {
                    "default": None,
                    "help": "output folder (default: the catalog's "
                    "reports/reconstruction); an earlier run there is kept beside it",
                },
            ),
        ),
    ),
)

BY_NAME = {stage.name: stage for stage in STAGES}
PIPELINE = tuple(stage.name for stage in STAGES if stage.pipeline)
SECTIONS = {stage.name: stage.config for stage in STAGES if stage.config is not None}
# What a catalog entry may hold besides its source: the stage sections, and `limits:` (the time and memory
# bounds one item of any stage runs under).
CATALOG_SECTIONS = {**SECTIONS, "limits": ItemLimits}


def load_catalog(catalog_file: str | Path, name: str) -> Catalog:
    """The catalog `name`, every section validated (parsed once per process and file content)."""
    return catalog_io.load_catalog(catalog_file, name, CATALOG_SECTIONS)


def load_catalog_file(catalog_file: str | Path) -> dict[str, Catalog]:
    return catalog_io.load_catalog_file(catalog_file, CATALOG_SECTIONS)


def parse_stages(stages: list[str] | str | None) -> list[str]:
    """Pipeline stages to run, in order; None or "all" means every stage."""
    if stages is None or stages == "all" or stages == ["all"]:
        return list(PIPELINE)
    if isinstance(stages, str):
        stages = [s for s in stages.replace(",", " ").split() if s]
    unknown = sorted(set(stages) - set(PIPELINE))
    if unknown:
        raise CatalogError(f"unknown stage(s) {unknown}; valid stages are {list(PIPELINE)}")
    return [s for s in PIPELINE if s in stages]


def check(stage: Stage, catalog: Catalog, options: dict[str, Any]) -> None:
    """The stage's own option checks, if it has any (before any server or cluster starts)."""
    own = getattr(stage.module(), "check", None)
    if own is not None:
        own(catalog, **{k: v for k, v in options.items() if k in {o.param for o in stage.options}})
