"""Typed records of a catalog's store: each stage's manifest, failures, and the latent table file.

A manifest is what a stage leaves in the store's root attrs once per run (written by the flow only, never
by tasks, docs/STACK.md): which items are ready under which key, and the stage's own figures. The files a
manifest names (`PATHS`: checkpoint, latent table, index, report) are stored relative to the store's folder
and read back as absolute paths, so that a data root can be moved or copied whole. Later stages and
`status` read manifests through these classes, never as loose dicts. Reading is lenient about keys it
does not know (a store written by an older version still opens); every field has a default.
"""

from __future__ import annotations

import dataclasses
import os
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import numpy as np

from pipeline import store
from pipeline.errors import CheckpointError, StoreError
from pipeline.files import atomic_path, content_key, file_sha256

M = TypeVar("M", bound="Manifest")
# stage name -> its manifest class: every subclass of Manifest registers itself (a new stage's module can
# define its own); a stage without one reads as a plain Manifest.
MANIFESTS: dict[str, type[Manifest]] = {}


def _plain(value: Any) -> Any:
    """JSON form: dataclasses as dicts, tuples as lists."""
    if dataclasses.is_dataclass(value):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


@dataclass(frozen=True)
class Manifest:
    """What every stage records: the items ready now and their keys, and when and how much it worked."""

    STAGE: ClassVar[str] = ""
    PATHS: ClassVar[tuple[str, ...]] = ()  # fields holding file paths (a path, or a tuple of paths)

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if cls.STAGE:
            MANIFESTS[cls.STAGE] = cls

    ready: tuple[str, ...] = ()
    keys: dict[str, str] = field(default_factory=dict)
    last_run: str = ""
    processed: int = 0
    seconds: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return _plain(self)

    @classmethod
    def from_dict(cls: type[M], data: dict[str, Any]) -> M:
        hints = typing.get_type_hints(cls)
        kwargs = {}
        for f in dataclasses.fields(cls):
            if f.name not in data:
                continue
            value, hint = data[f.name], hints[f.name]
            if typing.get_origin(hint) is tuple and isinstance(value, list):
                value = tuple(value)
            elif hint == dict[str, ShapeInfo]:
                value = {k: ShapeInfo(**v) for k, v in value.items()}
            kwargs[f.name] = value
        return cls(**kwargs)

    @classmethod
    def read(cls: type[M], store_path: Path) -> M | None:
        """The stage's manifest in the store, or None when the stage has not run (or there is no store)."""
        try:
            data = store.read_manifest(store_path, cls.STAGE)
        except StoreError:
            return None
        return cls.from_dict(_resolve_paths(cls, data, store_path, _absolute)) if data else None

    def stored(self, store_path: Path) -> dict[str, Any]:
        """The manifest as the store keeps it: its files named relative to the store's folder."""
        return _resolve_paths(type(self), self.to_dict(), store_path, _relative)

    def write(self, store_path: Path) -> None:
        store.write_manifest(store_path, self.STAGE, self.stored(store_path))


def _relative(path: str, base: Path) -> str:
    return os.path.relpath(path, base) if path and os.path.isabs(path) else path


def _absolute(path: str, base: Path) -> str:
    return os.path.normpath(os.path.join(base, path)) if path and not os.path.isabs(path) else path


def _resolve_paths(cls: type[Manifest], data: dict[str, Any], store_path: Path, how) -> dict[str, Any]:
    """`data` with the class's path fields made relative to (or absolute from) the store's folder."""
    base = Path(store_path).absolute().parent
    out = dict(data)
    for name in cls.PATHS:
        value = out.get(name)
        if isinstance(value, str):
            out[name] = how(value, base)
        elif isinstance(value, list | tuple):
            out[name] = [how(v, base) for v in value]
    return out


@dataclass(frozen=True)
class PreprocessManifest(Manifest):
    STAGE: ClassVar[str] = "preprocess"

    failed: tuple[str, ...] = ()
    gone: tuple[str, ...] = ()  # records kept in the store for shapes no longer in the catalog
    label_names: tuple[str, ...] = ()
    config: dict[str, Any] = field(default_factory=dict)
    # the catalog's frames (pipeline.normalisation.CatalogFrames.to_dict), what they were computed from
    # ("key") and the reference shape's survey key: the next run reuses them, or keeps the reference
    alignment: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class ShapeInfo:
    """A shape of the trained space: what it was trained or embedded from, and its latent's key."""

    preprocess_key: str
    origin: str  # "train", "validation" (held out of training) or "embedded" (added later)
    latent_key: str


@dataclass(frozen=True)
class ModelManifest(Manifest):
    """The current deformation space: checkpoint, latent table, and every shape it holds (`ready`)."""

    STAGE: ClassVar[str] = "train"
    PATHS: ClassVar[tuple[str, ...]] = ("checkpoint", "latent_table")

    checkpoint: str = ""
    checkpoint_sha: str = ""
    config_key: str = ""
    preset: str = ""
    latent_table: str = ""
    latent_table_sha: str = ""
    shapes: dict[str, ShapeInfo] = field(default_factory=dict)
    history: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def current(cls, store_path: Path, catalog_name: str) -> ModelManifest:
        """The catalog's trained model; StoreError saying what to run when there is none."""
        model = cls.read(store_path)
        if model is None or not model.checkpoint:
            raise StoreError(f"catalog {catalog_name!r}: no trained model yet; run `shapeflow train {catalog_name}`")
        damage = model.damage()  # checked on every use, also when no record needs recomputing
        if damage:
            raise CheckpointError(f"catalog {catalog_name!r}: {damage}; `shapeflow train {catalog_name}` trains anew")
        return model

    def damage(self) -> str | None:
        """None when the checkpoint and the latent table are the files recorded (sha256), else what is wrong."""
        for what, path, sha in (
            ("checkpoint", self.checkpoint, self.checkpoint_sha),
            ("latent table", self.latent_table, self.latent_table_sha),
        ):
            if not path:
                continue
            if not Path(path).is_file():
                return f"the {what} {path} is missing"
            if sha and file_sha256(path) != sha:
                return f"the {what} {path} is damaged (its sha256 differs from the one recorded when it was written)"
        return None

    def ids(self, origin: str) -> list[str]:
        return sorted(sid for sid, info in self.shapes.items() if info.origin == origin)

    def latents(self) -> dict[str, np.ndarray]:
        return load_latent_table(Path(self.latent_table))


@dataclass(frozen=True)
class CanonicalManifest(Manifest):
    STAGE: ClassVar[str] = "canonicalize"
    PATHS: ClassVar[tuple[str, ...]] = ("checkpoint",)

    checkpoint: str = ""
    round_trip_mean: float | None = None
    round_trip_max: float | None = None


@dataclass(frozen=True)
class CorrespondManifest(Manifest):
    STAGE: ClassVar[str] = "correspond"

    templates: tuple[str, ...] = ()
    sms_key: str = ""  # the key of the scores: the SMS and the correspondence error
    sms: dict[str, Any] = field(default_factory=dict)
    # against ground truth (shapes sharing connectivity): {"canonical"|"original": {mean_error, within, n,
    # pairs}}; empty without ground truth. The curves are in the catalog's correspondence.json.
    correspondence_error: dict[str, Any] = field(default_factory=dict)
    # the score files in the catalog's reports (sms.json, sms.md, correspondence.json): pipeline.outputs.ledger
    files: dict[str, dict[str, int]] = field(default_factory=dict)


@dataclass(frozen=True)
class AssetsManifest(Manifest):
    STAGE: ClassVar[str] = "assets"
    PATHS: ClassVar[tuple[str, ...]] = ("index",)

    index: tuple[str, ...] = ()
    mean_chamfer_l1: float | None = None
    self_intersecting: int = 0
    # assets not self-intersecting and closed where their template is (the index's "clean"); None: the
    # manifest predates the measure
    clean: int | None = None
    full_assets: int = 0  # assets with a full-resolution mesh, and how many of those are clean ("full_clean")
    full_clean: int = 0


@dataclass(frozen=True)
class ReportManifest(Manifest):
    STAGE: ClassVar[str] = "report"
    PATHS: ClassVar[tuple[str, ...]] = ("report",)

    key: str = ""
    report: str = ""
    files: dict[str, dict[str, int]] = field(default_factory=dict)  # the page's files: pipeline.outputs.ledger


def read_manifest(store_path: Path, stage: str) -> Manifest | None:
    """Any stage's manifest by stage name (its own class, else a plain Manifest); None when it has not run."""
    try:
        data = store.read_manifest(store_path, stage)
    except StoreError:
        return None
    cls = MANIFESTS.get(stage, Manifest)
    return cls.from_dict(_resolve_paths(cls, data, store_path, _absolute)) if data else None


def preprocessed(store_path: Path, catalog_name: str) -> PreprocessManifest:
    """The preprocess manifest; StoreError saying what to run when preprocessing never ran."""
    manifest = PreprocessManifest.read(store_path)
    if manifest is None:
        raise StoreError(
            f"catalog {catalog_name!r}: no preprocessed shapes in {store_path}; "
            f"run `shapeflow preprocess {catalog_name}`"
        )
    return manifest


# ---------------------------------------------------------------------------------------------------
# The latent table: {shape_id: latent (c,) float32} as .npz beside the checkpoints


def save_latent_table(path: Path, latents: dict[str, np.ndarray]) -> str:
    """Write {shape_id: latent} as .npz atomically; returns the file's sha256."""
    ids = sorted(latents)
    with atomic_path(path) as tmp, open(tmp, "wb") as handle:
        np.savez(handle, ids=np.array(ids), latents=np.stack([np.asarray(latents[sid], np.float32) for sid in ids]))
    return file_sha256(path)


def load_latent_table(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as data:
        return {str(sid): vector for sid, vector in zip(data["ids"], data["latents"], strict=True)}


def latent_key(vector: np.ndarray) -> str:
    """The cache key of one latent code (its float32 bytes)."""
    return content_key(np.asarray(vector, np.float32).tobytes().hex())
