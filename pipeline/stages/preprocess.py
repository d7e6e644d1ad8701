"""Stage `preprocess`: every shape of a catalog, raw mesh -> watertight, normalised, simplified mesh + samples.

The pure function is ``preprocess_shape(raw, cfg, frame)``: validate/clean, make watertight, normalise to
the unit cube (in the shape's `Frame`: its rigid pre-alignment and its scale), simplify, sample the surface,
sample occupancy (arrays in, arrays out, deterministic for ``cfg.seed``); it raises
``InvalidMeshError(raw.source, reason)`` for any input it cannot turn into a closed mesh. Every sample array
describes the simplified mesh: surface samples, their normals and labels, and the occupancy labels all come
from it, so that one ProcessedShape is one consistent shape. Beside it, the input mesh itself in the same
frame (`original_vertices`, `original_faces`, `original_face_labels`: the file's own vertex order), which
every later stage maps too (full-resolution canonical coordinates, correspondence maps and assets).

Around it, the stage over a catalog, in three steps (`preprocess_catalog`):
1. a survey of every shape (`SURVEY`, per shape: `normalisation.survey_mesh`), keyed by its source;
2. the catalog's frames (`decide_frames`, once, in the flow: `normalisation.catalog_frames`, reusing the
   last run's when no survey and no option changed; the alignment keeps its reference shape run to run);
3. every shape processed in its frame (`SHAPES`): its key is the sha256 of its source file(s) (or generator
   parameters) plus the config, the code version and its frame, stored inside the shape's record
   (`store/shapes/<id>`), so that a rerun redoes only shapes whose key changed.
A shape whose survey fails has that failure (filed under `preprocess`, like every other) and no record.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import geometry as geo
from pipeline import store
from pipeline.alignment import AXES, describe_rotation
from pipeline.catalog import Catalog, ShapeEntry
from pipeline.config import config_dict, load_config
from pipeline.errors import ConfigError, InvalidMeshError, ShapeFlowError
from pipeline.files import content_key
from pipeline.mesh_io import LABEL_OVERLAP_RULES, RawShape, load_mesh_file
from pipeline.normalisation import (
    SCALE_MODES,
    CatalogFrames,
    Frame,
    Survey,
    bbox_frame,
    catalog_frames,
    connectivity_key,
    survey_mesh,
)
from pipeline.records import PreprocessManifest
from pipeline.shapes.procedural import generate_shape, generator_version
from pipeline.stages.base import Item, ItemStage, StageRun, now, run_items
from pipeline.stages.limits import DEFAULT_LIMITS, ItemLimits

STAGE = "preprocess"
# Bump when the algorithm's output changes for the same config: it enters every shape's key.
PREPROCESS_VERSION = "2"
SURVEY_VERSION = "1"


@dataclass(frozen=True)
class PreprocessConfig:
    """Settings of the preprocess stage (one per catalog)."""

    simplify_ratio: float = 0.1
    """Keep this fraction of the watertight mesh's faces (paper: 1/10)."""
    target_faces: int | None = None
    """Face budget instead of a ratio; when set it wins over ``simplify_ratio``."""
    min_faces: int = 500
    """Never simplify below this many faces (small meshes are kept as they are)."""
    n_surface: int = 16384
    """Surface samples stored per shape (training draws subsets)."""
    n_occupancy: int = 100_000
    """Occupancy samples per shape: uniform ones first, then near-surface ones."""
    near_surface_fraction: float = 0.5
    """Fraction of occupancy samples near the surface; the rest are uniform in the padded cube."""
    near_surface_sigma: float = 0.01
    """Std of the Gaussian displacement of near-surface samples, in unit-cube units."""
    padding: float = 0.1
    """Uniform samples fill [-0.5 - padding/2, 0.5 + padding/2]^3 (OccNet)."""
    max_input_faces: int = 5_000_000
    """Refuse meshes with more faces than this (InvalidMeshError), counted before the parse where possible."""
    label_overlap: str = "first"
    """A vertex under two parts of a per-vertex (.json) label file: the part listed first keeps it, or the
    one listed last (`last`), or the shape fails (`error`); the record counts them (metadata.label_overlaps)."""
    remesh_resolution: int = 96
    """Grid cells along the longest side for the winding-number remesh (last repair resort)."""
    union_overlaps: bool = True
    """Union overlapping closed components (removes internal faces of interpenetrating parts)."""
    max_volume_change: float = 0.1
    """A simplification changing the enclosed volume by more than this fraction is rejected."""
    seed: int = 0
    """Seed of every random draw (surface and occupancy samples)."""
    align: bool = True
    """Rigid pre-alignment: up axis and facing made consistent across the catalog (mirror-free; the rotation
    is kept in each record's transform). Off: shapes stay as they come, and those that look inconsistently
    oriented are named in a warning (pipeline.normalisation)."""
    up_axis: str = "y"
    """The catalog's up axis (x, y or z): alignment refines the facing by turns about it."""
    normalise: str = "bbox"
    """Scale to the unit cube: `bbox` (each shape's own bounding box), `catalog` (one scale for the whole
    catalog, relative sizes kept) or `area` (pose-robust: the same surface area for every shape, centred on
    its area centroid). Articulated or registered collections want `catalog` or `area`."""
    keep_original: bool = True
    """Keep the input mesh (the file's vertices, in the shape's frame) for full-resolution outputs."""

    def __post_init__(self) -> None:
        problems = []
        if self.normalise not in SCALE_MODES:
            problems.append(f"normalise must be one of {list(SCALE_MODES)}, got {self.normalise!r}")
        if self.up_axis not in AXES:
            problems.append(f"up_axis must be one of {sorted(AXES)}, got {self.up_axis!r}")
        if not 0.0 < self.simplify_ratio <= 1.0:
            problems.append(f"simplify_ratio must be in (0, 1], got {self.simplify_ratio}")
        if self.target_faces is not None and self.target_faces < 4:
            problems.append(f"target_faces must be >= 4 or null, got {self.target_faces}")
        if self.min_faces < 4:
            problems.append(f"min_faces must be >= 4, got {self.min_faces}")
        for name in ("n_surface", "n_occupancy", "max_input_faces", "remesh_resolution"):
            if getattr(self, name) < 1:
                problems.append(f"{name} must be positive, got {getattr(self, name)}")
        if not 0.0 <= self.near_surface_fraction <= 1.0:
            problems.append(f"near_surface_fraction must be in [0, 1], got {self.near_surface_fraction}")
        if self.near_surface_sigma < 0 or self.padding < 0 or self.max_volume_change <= 0:
            problems.append("near_surface_sigma and padding must be >= 0, max_volume_change > 0")
        if self.seed < 0:
            problems.append(f"seed must be >= 0, got {self.seed}")
        if self.label_overlap not in LABEL_OVERLAP_RULES:
            problems.append(f"label_overlap must be one of {list(LABEL_OVERLAP_RULES)}, got {self.label_overlap!r}")
        if problems:
            raise ConfigError("invalid preprocess config: " + "; ".join(problems))

    @classmethod
    def from_dict(cls, d: dict) -> PreprocessConfig:
        """Build from a mapping (e.g. a catalog's YAML); see `pipeline.config.load_config`."""
        return load_config(cls, d, "preprocess config")

    @classmethod
    def preset(cls, name: str) -> PreprocessConfig:
        """A named preset (see PRESETS)."""
        if name not in PRESETS:
            raise ConfigError(f"unknown preprocess preset {name!r}; valid presets: {sorted(PRESETS)}")
        return PRESETS[name]

    def to_dict(self) -> dict:
        return config_dict(self)

    def fingerprint(self) -> str:
        """Stable hash of every field but the catalog-wide ones (they enter through each shape's frame) and
        of the algorithm version (part of cache keys)."""
        own = {k: v for k, v in self.to_dict().items() if k not in ("align", "up_axis", "normalise")}
        payload = json.dumps({"version": PREPROCESS_VERSION, **own}, sort_keys=True)
        return hashlib.sha256(payload.encode()).hexdigest()[:16]


PRESETS: dict[str, PreprocessConfig] = {
    "paper": PreprocessConfig(),
    # Small sample counts for tests and smoke runs.
    "quick": PreprocessConfig(n_surface=2048, n_occupancy=8192),
}


@dataclass
class ProcessedShape:
    """One shape ready for training and evaluation, in normalised (unit-cube) coordinates."""

    vertices: np.ndarray  # (V, 3) float32, simplified watertight mesh
    faces: np.ndarray  # (F, 3) int32
    face_labels: np.ndarray  # (F,) int32, -1 where unlabelled
    surface_points: np.ndarray  # (n_surface, 3) float32, area-weighted on the simplified mesh
    surface_normals: np.ndarray  # (n_surface, 3) float32, unit
    surface_labels: np.ndarray  # (n_surface,) int32
    occupancy_points: np.ndarray  # (n_occupancy, 3) float32; the first stats["n_occupancy_uniform"] are uniform
    occupancy: np.ndarray  # (n_occupancy,) bool, True inside
    center: np.ndarray  # (3,) float64: normalised = (rotation @ original - center) * scale
    scale: float
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))  # (3, 3) the rigid pre-alignment
    original_vertices: np.ndarray | None = None  # (V0, 3) float32, the input's vertices (its order), normalised
    original_faces: np.ndarray | None = None  # (F0, 3) int32
    original_face_labels: np.ndarray | None = None  # (F0,) int32, -1 where unlabelled
    stats: dict = field(default_factory=dict)  # JSON-able

    @property
    def frame(self) -> Frame:
        return Frame(self.rotation, self.center, self.scale)


@contextmanager
def _step(source: str, name: str, seconds: dict):
    """Time one step into ``seconds[name]``; library errors on hostile geometry become an
    InvalidMeshError naming the shape and the step (a recorded failure, not a crash)."""
    t0 = time.perf_counter()
    try:
        yield
    except ShapeFlowError:
        raise
    except Exception as exc:
        raise InvalidMeshError(source, f"{name} step failed: {type(exc).__name__}: {exc}") from exc
    finally:
        seconds[name] = round(time.perf_counter() - t0, 4)


def preprocess_shape(raw: RawShape, cfg: PreprocessConfig, frame: Frame | None = None) -> ProcessedShape:
    """Run the whole preprocess stage on one shape (see module docstring). `frame`: the shape's frame as the
    catalog decided it; None: its own bounding box, as it comes (no rotation)."""
    src = raw.source
    t_start = time.perf_counter()
    seconds: dict = {}
    n_in = int(len(raw.faces)) if raw.faces is not None and np.ndim(raw.faces) == 2 else 0
    if n_in > cfg.max_input_faces:
        raise InvalidMeshError(src, f"mesh is too large ({n_in} faces > limit {cfg.max_input_faces})")

    with _step(src, "clean", seconds):
        v, f, labels, clean_stats = geo.clean_mesh(raw.vertices, raw.faces, raw.face_labels, src)
    with _step(src, "watertight", seconds):
        wt = geo.make_watertight(
            v, f, labels, src, remesh_resolution=cfg.remesh_resolution, union_overlaps=cfg.union_overlaps
        )
    with _step(src, "normalise", seconds):
        frame = frame or bbox_frame(wt.vertices)
        nv = frame.apply(wt.vertices)
    n_wt = len(wt.faces)
    target = cfg.target_faces if cfg.target_faces is not None else int(round(cfg.simplify_ratio * n_wt))
    target = max(target, cfg.min_faces)
    with _step(src, "simplify", seconds):
        simp = geo.simplify_mesh(nv, wt.faces, wt.face_labels, target, src, max_volume_change=cfg.max_volume_change)
    with _step(src, "surface", seconds):
        surf = geo.sample_surface(
            simp.vertices, simp.faces, cfg.n_surface, np.random.default_rng([cfg.seed, 1]), simp.face_labels
        )
    with _step(src, "occupancy", seconds):
        occ = geo.sample_occupancy(
            simp.vertices,
            simp.faces,
            cfg.n_occupancy,
            np.random.default_rng([cfg.seed, 2]),
            near_surface_fraction=cfg.near_surface_fraction,
            near_surface_sigma=cfg.near_surface_sigma,
            padding=cfg.padding,
        )
    seconds["total"] = round(time.perf_counter() - t_start, 4)

    final_topo = geo.mesh_topology(simp.faces)
    stats = {
        "input_faces": n_in,
        "clean": clean_stats,
        "repair_method": wt.method,
        "repair": wt.stats,
        "repaired_faces": n_wt,
        "simplified": bool(simp.stats.get("simplified")),
        "simplify": simp.stats,
        "simplified_faces": int(len(simp.faces)),
        "genus": final_topo.genus,
        "components": final_topo.n_components,
        "volume": round(geo.mesh_volume(simp.vertices, simp.faces), 6),
        "n_occupancy_uniform": int(occ.n_uniform),
        "occupancy_uniform_inside_fraction": round(float(occ.occupancy[: occ.n_uniform].mean()), 6)
        if occ.n_uniform
        else None,
        "labelled": raw.face_labels is not None,
        "config_fingerprint": cfg.fingerprint(),
        "seconds": seconds,
    }
    original = {}
    if cfg.keep_original:
        labels = raw.face_labels if raw.face_labels is not None else np.full(len(raw.faces), -1)
        original = {
            "original_vertices": frame.apply(raw.vertices).astype(np.float32),
            "original_faces": np.asarray(raw.faces, np.int32),
            "original_face_labels": np.asarray(labels, np.int32),
        }
    return ProcessedShape(
        vertices=simp.vertices.astype(np.float32),
        faces=simp.faces.astype(np.int32),
        face_labels=simp.face_labels.astype(np.int32),
        surface_points=surf.points.astype(np.float32),
        surface_normals=surf.normals.astype(np.float32),
        surface_labels=surf.labels.astype(np.int32),
        occupancy_points=occ.points.astype(np.float32),
        occupancy=occ.occupancy.astype(bool),
        center=np.asarray(frame.center, dtype=np.float64),
        scale=float(frame.scale),
        rotation=np.asarray(frame.rotation, dtype=np.float64),
        stats=_jsonable(stats),
        **original,
    )


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


# ---------------------------------------------------------------------------------------------------
# The stage over a catalog


def _generator(entry: ShapeEntry) -> str:
    return generator_version(entry.procedural[0]) if entry.procedural else ""


def survey_key(entry: ShapeEntry, cfg: PreprocessConfig) -> str:
    return entry.content_hash(f"survey/{SURVEY_VERSION}/{_generator(entry)}/{cfg.max_input_faces}")


def shape_key(entry: ShapeEntry, cfg: PreprocessConfig, label_names: tuple[str, ...], frame: Frame) -> str:
    salt = f"{STAGE}/{PREPROCESS_VERSION}/{_generator(entry)}/{cfg.fingerprint()}/{','.join(label_names)}"
    return entry.content_hash(f"{salt}/{frame.key()}")


def load_raw_shape(
    entry: ShapeEntry, label_names: tuple[str, ...], cfg: PreprocessConfig, labels: bool = True
) -> RawShape:
    if entry.procedural is not None:
        return generate_shape(*entry.procedural)
    if entry.refused:
        raise InvalidMeshError(entry.source, entry.refused)
    return load_mesh_file(
        entry.mesh_path,
        entry.label_path if labels else None,
        list(label_names) or None,
        max_faces=cfg.max_input_faces,
        label_overlap=cfg.label_overlap,
    )


def to_record(processed: ProcessedShape) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Split a ProcessedShape into its arrays and its JSON attrs (its frame among them)."""
    arrays, attrs = {}, {}
    for item in fields(processed):
        value = getattr(processed, item.name)
        if isinstance(value, np.ndarray) and item.name not in ("center", "rotation"):
            arrays[item.name] = value
        elif value is not None:
            attrs[item.name] = value.tolist() if isinstance(value, np.ndarray) else value
    frame = processed.frame
    attrs["frame"] = {"name": store.NORMALISED, "to_original": frame.to_original()}
    attrs["turn"] = describe_rotation(frame.rotation)
    if processed.original_faces is not None:
        attrs["connectivity"] = connectivity_key(len(processed.original_vertices), processed.original_faces)
    return arrays, attrs


@dataclass(frozen=True)
class Context:
    cfg: PreprocessConfig
    label_names: tuple[str, ...]
    store_path: Path
    family: str = ""  # the procedural family, if the catalog is one


def survey_items(catalog: Catalog) -> list[Item]:
    """Every shape of the catalog as a survey item (keyed by its source)."""
    cfg: PreprocessConfig = catalog.config(STAGE)
    return [Item(e.shape_id, survey_key(e, cfg), e.source, e) for e in catalog.list_shapes()]


def _survey(item: Item, ctx: Context) -> dict[str, Any]:
    raw = load_raw_shape(item.data, ctx.label_names, ctx.cfg, labels=False)
    seconds: dict = {}
    with _step(raw.source, "survey", seconds):
        geo.clean_mesh(raw.vertices, raw.faces, None, raw.source)  # the checks: a bad file fails here
        survey = survey_mesh(raw.vertices, raw.faces, source=raw.source)
    attrs = {"key": item.key, "source": item.source, "area": survey.area, "connectivity": survey.connectivity}
    store.write_record(ctx.store_path, "survey", item.id, survey.arrays(), attrs)
    return {}


def _run(item: Item, ctx: Context) -> dict[str, Any]:
    entry, frame = item.data
    raw = load_raw_shape(entry, ctx.label_names, ctx.cfg)
    arrays, attrs = to_record(preprocess_shape(raw, ctx.cfg, frame))
    attrs.update(key=item.key, source=item.source, label_names=list(ctx.label_names), metadata=raw.metadata)
    store.write_record(ctx.store_path, "shapes", item.id, arrays, attrs)
    return {}


def _prepare(ctx: Context) -> Context:
    if ctx.family == "figure":
        # the family's rest mesh is built once per worker, before each item's bounded child is forked
        from pipeline.shapes.figure_family import FAMILY_FACES, make_figure

        make_figure(FAMILY_FACES)
    return ctx


# The survey's failures are the shape's preprocess failures (one record per bad file, under `preprocess`).
SURVEY = ItemStage(name=STAGE, group="survey", prepare=_prepare, run=_survey, chunk_size=8)
SHAPES = ItemStage(name=STAGE, group="shapes", prepare=_prepare, run=_run, chunk_size=4)


def read_surveys(store_path: Path, ids: list[str]) -> dict[str, Survey]:
    surveys = {}
    for sid in ids:
        arrays, attrs = store.read_record(store_path, "survey", sid)
        surveys[sid] = Survey(
            arrays["points"],
            arrays["hull"],
            float(attrs["area"]),
            arrays["centroid"],
            arrays["vertices"],
            attrs["connectivity"],
        )
    return surveys


def _survey_keys(catalog: Catalog) -> dict[str, str]:
    """{id: survey key} of every listed shape whose survey record is current."""
    cfg: PreprocessConfig = catalog.config(STAGE)
    records = store.list_records(catalog.store_path, "survey")
    keys = {e.shape_id: survey_key(e, cfg) for e in catalog.list_shapes()}
    return {sid: key for sid, key in keys.items() if records.get(sid, {}).get("key") == key}


def frames_key(cfg: PreprocessConfig, survey_keys: dict[str, str]) -> str:
    """What the catalog's frames depend on: every survey and the catalog-wide options."""
    return content_key("frames", SURVEY_VERSION, sorted(survey_keys.items()), cfg.align, cfg.up_axis, cfg.normalise)


def decide_frames(catalog: Catalog, surveyed: StageRun) -> CatalogFrames:
    """The frame of every surveyed shape: the last run's when nothing they depend on changed, else computed
    anew, aligning to the last run's reference shape when its survey is unchanged."""
    cfg: PreprocessConfig = catalog.config(STAGE)
    previous = PreprocessManifest.read(catalog.store_path)
    cache = previous.alignment if previous is not None else {}
    if cache.get("key") == frames_key(cfg, surveyed.keys):
        return CatalogFrames.from_dict(cache)
    reference = cache.get("reference")
    if reference and cache.get("reference_survey") != surveyed.keys.get(reference):
        reference = None
    surveys = read_surveys(catalog.store_path, sorted(surveyed.keys))
    return catalog_frames(surveys, cfg.normalise, cfg.align, cfg.up_axis, reference)


def plan(catalog: Catalog, frames: CatalogFrames) -> tuple[list[Item], list[str]]:
    """Every surveyed shape as an item with its key (its frame in it), and the ids of records no longer
    listed."""
    cfg: PreprocessConfig = catalog.config(STAGE)
    entries = catalog.list_shapes()
    items = [
        Item(
            e.shape_id,
            shape_key(e, cfg, catalog.label_names, frames.frames[e.shape_id]),
            e.source,
            (e, frames.frames[e.shape_id]),
        )
        for e in entries
        if e.shape_id in frames.frames
    ]
    listed = {e.shape_id for e in entries}
    gone = sorted(set(store.list_records(catalog.store_path, "shapes")) - listed)
    return items, gone


def preprocess_catalog(catalog: Catalog, run: Callable[[ItemStage, list[Item], Context], StageRun]):
    """The whole stage: survey, frames, shapes; `run(stage, items, context)` does a step's items (the flow's
    stage runner on Dask, or `base.run_items` in memory). Returns (run, frames, gone): one StageRun over every
    listed shape (a shape whose survey failed counts as attempted and failed), the frames, the ids gone."""
    family = catalog.source.get("family", "") if catalog.source["kind"] == "procedural" else ""
    context = Context(catalog.config(STAGE), catalog.label_names, catalog.store_path, family)
    surveyed = run(SURVEY, survey_items(catalog), context)
    frames = decide_frames(catalog, surveyed)
    items, gone = plan(catalog, frames)
    shaped = run(SHAPES, items, context)
    unsurveyed = {item.id for item in surveyed.items} - {item.id for item in items}
    failed_survey = [o for o in surveyed.outcomes if not o.ok]
    merged = dataclasses.replace(
        shaped,
        items=sorted([*shaped.items, *(i for i in surveyed.items if i.id in unsurveyed)], key=lambda i: i.id),
        todo=[*shaped.todo, *(i for i in surveyed.todo if i.id in unsurveyed)],
        outcomes=[*shaped.outcomes, *failed_survey],
        failures=sorted(
            [*shaped.failures, *(f for f in surveyed.failures if f.shape_id in unsurveyed)], key=lambda f: f.shape_id
        ),
        damaged={**surveyed.damaged, **shaped.damaged},
        broken=shaped.broken | surveyed.broken,
    )
    return merged, frames, gone


def finish(catalog: Catalog, run: StageRun, frames: CatalogFrames, gone: list[str], seconds: float) -> dict[str, Any]:
    """Write the stage's manifest; returns its summary."""
    cfg: PreprocessConfig = catalog.config(STAGE)
    keys = _survey_keys(catalog)
    summary = {
        "catalog": catalog.name,
        "store": str(catalog.store_path),
        "listed": len(run.items),
        **run.counts(),
        "gone": gone,
        "seconds": seconds,
        "shape_seconds": [o.seconds for o in run.outcomes if o.ok],
        "alignment": frames.summary(),
        "warning": "; ".join(
            w
            for w in (
                f"the catalog lists no shape ({catalog.source.get('path')})" if not run.items else "",
                frames.warning(),
            )
            if w
        ),
    }
    PreprocessManifest(
        ready=tuple(run.ready),
        keys=run.keys,
        failed=tuple(sorted(f.shape_id for f in run.failures)),
        gone=tuple(gone),
        label_names=catalog.label_names,
        config=config_dict(cfg),
        alignment={
            **frames.to_dict(),
            "key": frames_key(cfg, keys),
            "reference_survey": keys.get(frames.reference, ""),
        },
        last_run=now(),
        processed=summary["processed"],
        seconds=seconds,
    ).write(catalog.store_path)
    return summary


def run_in_memory(catalog: Catalog, retry_failed: bool = False, limits: ItemLimits = DEFAULT_LIMITS):
    """The whole stage in this process, with no Prefect or Dask (tests, scripts): (run, summary)."""
    started = time.perf_counter()
    store.init_store(catalog.store_path)

    def runner(stage: ItemStage, items: list[Item], context: Context) -> StageRun:
        return run_items(stage, catalog.store_path, items, context, retry_failed, limits)

    run, frames, gone = preprocess_catalog(catalog, runner)
    return run, finish(catalog, run, frames, gone, time.perf_counter() - started)
