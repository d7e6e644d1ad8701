"""Stage `preprocess`: every shape of a catalog, raw mesh -> watertight, normalised, simplified mesh + samples.

The pure function is ``preprocess_shape(raw, cfg)``: validate/clean, make watertight, normalise to the
unit cube, simplify, sample the surface, sample occupancy (arrays in, arrays out, deterministic for
``cfg.seed``); it raises ``InvalidMeshError(raw.source, reason)`` for any input it cannot turn into a
closed mesh. Every stored array describes the simplified mesh: surface samples, their normals and
labels, and the occupancy labels all come from it, so that one ProcessedShape is one consistent shape.

Around it, the stage over a catalog: a shape's cache key is the sha256 of its source file(s) (or
generator parameters) plus the config and code version, stored inside the shape's record
(`store/shapes/<id>`), so that a rerun redoes only shapes whose key changed.
"""

from __future__ import annotations

import hashlib
import json
import time
from contextlib import contextmanager
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import geometry as geo
from pipeline import store
from pipeline.catalog import Catalog, ShapeEntry
from pipeline.config import config_dict, load_config
from pipeline.errors import ConfigError, InvalidMeshError, ShapeFlowError
from pipeline.mesh_io import LABEL_OVERLAP_RULES, RawShape, load_mesh_file
from pipeline.records import PreprocessManifest
from pipeline.shapes.procedural import GENERATOR_VERSION, generate_shape
from pipeline.stages.base import Item, ItemStage, StageRun, now

STAGE = "preprocess"
# Bump when the algorithm's output changes for the same config: it enters every shape's key.
PREPROCESS_VERSION = "1"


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

    def __post_init__(self) -> None:
        problems = []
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
        """Stable hash of every field and of the algorithm version (part of cache keys)."""
        payload = json.dumps({"version": PREPROCESS_VERSION, **self.to_dict()}, sort_keys=True)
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
    occupancy_points: (
        np.ndarray
    )  # (n_occupancy, 3) float32; the first stats["n_occupancy_uniform"] are uniform
    occupancy: np.ndarray  # (n_occupancy,) bool, True inside
    center: np.ndarray  # (3,) float64: normalised = (original - center) * scale
    scale: float
    stats: dict = field(default_factory=dict)  # JSON-able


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


def preprocess_shape(raw: RawShape, cfg: PreprocessConfig) -> ProcessedShape:
    """Run the whole preprocess stage on one shape (see module docstring)."""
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
        nv, center, scale = geo.normalise_to_unit_cube(wt.vertices)
    n_wt = len(wt.faces)
    target = cfg.target_faces if cfg.target_faces is not None else int(round(cfg.simplify_ratio * n_wt))
    target = max(target, cfg.min_faces)
    with _step(src, "simplify", seconds):
        simp = geo.simplify_mesh(
            nv, wt.faces, wt.face_labels, target, src, max_volume_change=cfg.max_volume_change
        )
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
    return ProcessedShape(
        vertices=simp.vertices.astype(np.float32),
        faces=simp.faces.astype(np.int32),
        face_labels=simp.face_labels.astype(np.int32),
        surface_points=surf.points.astype(np.float32),
        surface_normals=surf.normals.astype(np.float32),
        surface_labels=surf.labels.astype(np.int32),
        occupancy_points=occ.points.astype(np.float32),
        occupancy=occ.occupancy.astype(bool),
        center=np.asarray(center, dtype=np.float64),
        scale=float(scale),
        stats=_jsonable(stats),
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


def shape_key(entry: ShapeEntry, cfg: PreprocessConfig, label_names: tuple[str, ...]) -> str:
    generator = GENERATOR_VERSION if entry.procedural else ""
    salt = f"{STAGE}/{PREPROCESS_VERSION}/{generator}/{cfg.fingerprint()}/{','.join(label_names)}"
    return entry.content_hash(salt)


def load_raw_shape(entry: ShapeEntry, label_names: tuple[str, ...], cfg: PreprocessConfig) -> RawShape:
    if entry.procedural is not None:
        return generate_shape(*entry.procedural)
    if entry.refused:
        raise InvalidMeshError(entry.source, entry.refused)
    return load_mesh_file(entry.mesh_path, entry.label_path, list(label_names) or None,
                          max_faces=cfg.max_input_faces, label_overlap=cfg.label_overlap)  # fmt: skip


def to_record(processed: ProcessedShape) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Split a ProcessedShape into its arrays and its JSON attrs."""
    arrays, attrs = {}, {}
    for item in fields(processed):
        value = getattr(processed, item.name)
        if isinstance(value, np.ndarray) and item.name != "center":
            arrays[item.name] = value
        else:
            attrs[item.name] = value.tolist() if isinstance(value, np.ndarray) else value
    return arrays, attrs


@dataclass(frozen=True)
class Context:
    cfg: PreprocessConfig
    label_names: tuple[str, ...]
    store_path: Path


def plan(catalog: Catalog) -> tuple[list[Item], list[str]]:
    """Every shape of the catalog as an item with its key, and the ids of records no longer listed."""
    cfg: PreprocessConfig = catalog.config(STAGE)
    items = [
        Item(entry.shape_id, shape_key(entry, cfg, catalog.label_names), entry.source, entry)
        for entry in catalog.list_shapes()
    ]
    listed = {item.id for item in items}
    gone = sorted(set(store.list_records(catalog.store_path, "shapes")) - listed)
    return items, gone


def _run(item: Item, ctx: Context) -> dict[str, Any]:
    raw = load_raw_shape(item.data, ctx.label_names, ctx.cfg)
    arrays, attrs = to_record(preprocess_shape(raw, ctx.cfg))
    frame = {"name": store.NORMALISED, "to_original": store.to_original_matrix(attrs["center"], attrs["scale"])}
    attrs.update(key=item.key, source=item.source, label_names=list(ctx.label_names), metadata=raw.metadata,
                 frame=frame)  # fmt: skip
    store.write_record(ctx.store_path, "shapes", item.id, arrays, attrs)
    return {}


def _prepare(ctx: Context) -> Context:
    return ctx


SHAPES = ItemStage(name=STAGE, group="shapes", prepare=_prepare, run=_run, chunk_size=4)


def finish(catalog: Catalog, run: StageRun, gone: list[str], seconds: float) -> dict[str, Any]:
    """Write the stage's manifest; returns its summary."""
    summary = {
        "catalog": catalog.name,
        "store": str(catalog.store_path),
        "listed": len(run.items),
        **run.counts(),
        "gone": gone,
        "seconds": seconds,
        "shape_seconds": [o.seconds for o in run.outcomes if o.ok],
        "warning": f"the catalog lists no shape ({catalog.source.get('path')})" if not run.items else "",
    }
    PreprocessManifest(
        ready=tuple(run.ready),
        keys=run.keys,
        failed=tuple(sorted(f.shape_id for f in run.failures)),
        gone=tuple(gone),
        label_names=catalog.label_names,
        config=config_dict(catalog.config(STAGE)),
        last_run=now(),
        processed=summary["processed"],
        seconds=seconds,
    ).write(catalog.store_path)
    return summary
