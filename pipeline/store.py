"""The Zarr store of a catalog: one record (a child group of arrays + attrs) per shape and stage.

Layout (Zarr v3, local directory store; consolidated metadata at the root, so that
``zarr.open_consolidated(STORE)`` and ``xarray.open_datatree(STORE, engine="zarr")`` read the whole tree in one
go, and every array carries ``dimension_names`` and ``units``/``frame`` attrs, so that
``xarray.open_zarr(STORE, group="canonical/<id>", consolidated=False)`` opens any record as a Dataset, reading
that record's files alone: with the default, xarray parses the root's copy of the whole tree first, 30 s at
4,000 shapes (bench/results/store.md))::

    STORE/                      root group; its attrs hold one manifest per stage (written by flows only)
      survey/<shape_id>/        what deciding the catalog's frames needs of each input mesh (preprocess)
      shapes/<shape_id>/        preprocessed shape: vertices, faces, samples, occupancy, labels, transform,
                                and the input mesh in the same frame (original_vertices, original_faces)
      canonical/<shape_id>/     shape deformed to the hub
      correspondence/<shape_id>/ dense maps to the reference templates
      assets/<asset_id>/        per-vertex maps of a deformed asset
      failures/<stage>__<id>/   a failed shape: attrs {stage, shape_id, source, reason, key}

Why records are written the way they are (see docs/STACK.md): concurrent writers lose attribute updates on a
shared group, so each task writes only its own child group, under a temporary name, and renames it into
place when complete. A killed task therefore leaves either the old record or the new one, never half of
one, and the record's own attrs (its cache key) are the truth a restarted run reads. Root attrs are
written by one flow at the end of a stage, never by tasks, and the flow consolidates the metadata then
(records added later are on disk at once but in the consolidated view only after their stage's manifest).
The copy is made from the nodes' zarr.json files as they are (`tree_metadata`, what zarr's own pass writes,
at a tenth of its cost), and the root's attributes come first in its document, so that reading the
manifests (`read_root_attrs`, `shapeflow status`) never parses the copy after them.

Frames: a shape's arrays are in its *normalised* frame (the unit cube, after the catalog's rigid
pre-alignment: original = R^T (normalised / scale + center); the record's attrs `frame.to_original` is that
4x4 matrix, `rotation`, `center` and `scale` its parts: pipeline.normalisation); canonical coordinates are in the
*canonical* (hub) frame shared by every shape, in the same units; an asset's vertices are in its target's
normalised frame.

Every array carries a checksum and every record's ledger lists its chunk files and the sha256 of its
metadata (`pipeline.integrity`): a read checks them (`DamagedRecordError` names the file), and
`record_problem` says whether a record is whole. The consolidated copy is checked against the files it
copies (`consolidated_problem`, by `verify`) and rewritten at a stage's end when it differs; the stage
groups' own zarr.json (empty groups) are rewritten when edited (`restore_groups`); each manifest's sha256
is kept beside it (`MANIFEST_DIGESTS`): an edited manifest reads as none, and its stage writes it anew.
"""

from __future__ import annotations

import json
import os
import re
import time
import uuid
from collections.abc import Collection
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from pipeline import integrity, outputs
from pipeline.errors import DamagedRecordError, StoreError
from pipeline.files import TMP_PREFIX, atomic_write, remove_path, replace_dir

FAILURES = "failures"
# The record groups of the declared stages, in their order: `pipeline.stages.registry.declare` adds a
# stage's (the store knows no stage itself).
_DECLARED: dict[str, None] = {}


def declare_groups(*groups: str) -> None:
    _DECLARED.update(dict.fromkeys(g for g in groups if g != FAILURES))


def forget_groups(*groups: str) -> None:
    for group in groups:
        _DECLARED.pop(group, None)


def stage_groups(store_path: Path | None = None) -> tuple[str, ...]:
    """The store's groups: the declared stages' record groups, those found in the store at `store_path`
    (a store written with another stage declared), and `failures` last."""
    found = []
    if store_path is not None and Path(store_path).is_dir():
        found = sorted(
            c.name
            for c in Path(store_path).iterdir()
            if c.is_dir() and not c.name.startswith((TMP_PREFIX, ".")) and c.name not in _DECLARED
        )
    return tuple(dict.fromkeys([*_DECLARED, *found, FAILURES]))


UNCHECKED = "written by an older version (without checksums of its metadata)"


@dataclass(frozen=True)
class FailureRecord:
    """An item that failed a stage: the file or id it came from and why; kept until the item succeeds."""

    stage: str
    shape_id: str  # the item's id (a shape, or an asset's template__to__target)
    source: str
    reason: str
    key: str  # the item's cache key when it failed: the same key is not retried unless asked
    time: str = ""
    retry: bool = False  # its cause was a damaged or missing input record: the next run retries it


# Axis names of every stored array (xarray reads them from `dimension_names`): by array name, and for the
# correspondence maps (<template>__vertex_index, <template>__sample_labels, ...) by their middle part.
DIMENSIONS: dict[str, tuple[str, ...]] = {
    "vertices": ("vertex", "xyz"),
    "faces": ("face", "corner"),
    "face_labels": ("face",),
    "surface_points": ("point", "xyz"),
    "surface_normals": ("point", "xyz"),
    "surface_labels": ("point",),
    "occupancy_points": ("query", "xyz"),
    "occupancy": ("query",),
    "surface_canonical": ("point", "xyz"),
    "vertices_canonical": ("vertex", "xyz"),
    "original_vertices": ("original_vertex", "xyz"),
    "original_faces": ("original_face", "corner"),
    "original_face_labels": ("original_face",),
    "original_canonical": ("original_vertex", "xyz"),
    "original_labels": ("original_vertex",),
    "original_target_vertex": ("original_vertex",),
    "original_target_distance": ("original_vertex",),
    "points": ("point", "xyz"),
    "hull": ("hull_point", "xyz"),
    "centroid": ("xyz",),
    "canonical": ("vertex", "xyz"),
    "labels": ("vertex",),
    "target_vertex": ("vertex",),
    "target_distance": ("vertex",),
}
_MAP_DIMENSIONS = {"vertex": ("vertex",), "sample": ("point",), "original": ("original_vertex",)}
NORMALISED = "normalised"  # the shape's unit cube (record attrs frame.to_original maps it back)
CANONICAL = "canonical"  # the hub frame every shape is deformed to
TARGET = "target normalised"  # an asset's target's normalised frame
# What the numbers of an array are, and in which frame coordinates live (array attrs `units`, `frame`).
_LENGTH, _INDEX, _LABEL = "unit-cube length", "index", "part label (-1: none; names in the record attrs)"
ARRAY_ATTRS: dict[tuple[str, str], dict[str, str]] = {
    ("shapes", "vertices"): {"units": _LENGTH, "frame": NORMALISED},
    ("shapes", "surface_points"): {"units": _LENGTH, "frame": NORMALISED},
    ("shapes", "occupancy_points"): {"units": _LENGTH, "frame": NORMALISED},
    ("shapes", "surface_normals"): {"units": "unit vector", "frame": NORMALISED},
    ("shapes", "original_vertices"): {"units": _LENGTH, "frame": NORMALISED},
    ("shapes", "original_faces"): {"units": "original vertex index"},
    ("survey", "points"): {"units": "source units", "frame": "original"},
    ("survey", "hull"): {"units": "source units", "frame": "original"},
    ("survey", "centroid"): {"units": "source units", "frame": "original"},
    ("survey", "vertices"): {"units": "source units", "frame": "original"},
    ("shapes", "faces"): {"units": "vertex index"},
    ("shapes", "occupancy"): {"units": "inside (boolean)"},
    ("canonical", "surface_canonical"): {"units": _LENGTH, "frame": CANONICAL},
    ("canonical", "vertices_canonical"): {"units": _LENGTH, "frame": CANONICAL},
    ("canonical", "original_canonical"): {"units": _LENGTH, "frame": CANONICAL},
    ("assets", "vertices"): {"units": _LENGTH, "frame": TARGET},
    ("assets", "canonical"): {"units": _LENGTH, "frame": CANONICAL},
    ("assets", "target_vertex"): {"units": "target vertex index"},
    ("assets", "target_distance"): {"units": _LENGTH, "frame": CANONICAL},
    ("assets", "original_vertices"): {"units": _LENGTH, "frame": TARGET},
    ("assets", "original_canonical"): {"units": _LENGTH, "frame": CANONICAL},
    ("assets", "original_target_vertex"): {"units": "target input-mesh vertex index"},
    ("assets", "original_target_distance"): {"units": _LENGTH, "frame": CANONICAL},
}


def dimension_names(name: str, ndim: int) -> tuple[str, ...]:
    """The axis names of array `name` (the table above; otherwise `<name>_0`, `<name>_1`, ...)."""
    dims = DIMENSIONS.get(name)
    if dims is None and "__" in name:
        dims = _MAP_DIMENSIONS.get(name.rsplit("__", 1)[1].split("_", 1)[0])
    if dims is None or len(dims) != ndim:
        dims = tuple(f"{name}_{k}" for k in range(ndim))
    return dims


def array_attrs(group: str, name: str) -> dict[str, str]:
    """The `units` (and `frame`, for coordinates) of array `name` in a record of `group`."""
    if (group, name) in ARRAY_ATTRS:
        return ARRAY_ATTRS[group, name]
    if name.endswith("labels"):
        return {"units": _LABEL}
    if name.endswith("_index"):
        return {"units": _INDEX}
    if name.endswith("_distance"):
        return {"units": _LENGTH, "frame": CANONICAL}
    return {}


def create_array(record: zarr.Group, group: str, name: str, value: np.ndarray) -> None:
    """One array of a record: chunked whole, with its checksum, its dimension names and units/frame attrs."""
    value = np.ascontiguousarray(value)
    chunks = value.shape if value.size else "auto"
    array = record.create_array(
        name, data=value, chunks=chunks, dimension_names=dimension_names(name, value.ndim), **integrity.ARRAY_CODECS
    )
    if attrs := array_attrs(group, name):
        array.attrs.update(attrs)


def _stale_marker(store_path: Path, suffix: str = ".stale") -> Path:
    """A file beside the store that says records changed since the metadata was last consolidated (or, with
    `.consolidating`, that a consolidation began and has not ended)."""
    store_path = Path(store_path)
    return store_path.with_name(store_path.name + suffix)


def _stale(store_path: Path) -> bool:
    """Whether the consolidated copy may lag the records (it is rewritten when a stage ends)."""
    return _stale_marker(store_path).exists() or _stale_marker(store_path, ".consolidating").exists()


def consolidate(store_path: Path) -> None:
    """Rewrite the root's consolidated metadata (flows only, when a stage ends: see the module docstring).
    While a record's metadata is unreadable (named by `verify`, recomputed by its stage) the copy cannot be
    made: it is left marked stale, and rewritten at the end of a stage once the store is whole."""
    restore_groups(store_path)
    busy = _stale_marker(store_path, ".consolidating")
    busy.touch()  # a command killed before the copy is whole leaves it known to lag
    _stale_marker(store_path).unlink(missing_ok=True)  # before: a record written meanwhile marks it again
    try:
        entries = tree_metadata(store_path)
    except (OSError, ValueError):  # a node's metadata unreadable: the copy waits until the store is whole
        _stale_marker(store_path).touch()
    else:
        document = _root_document(store_path)
        document["consolidated_metadata"] = {"kind": "inline", "must_understand": False, "metadata": entries}
        atomic_write(Path(store_path) / "zarr.json", json.dumps({"attributes": {}} | document, indent=2))
    busy.unlink(missing_ok=True)


_INLINE_EMPTY = {"kind": "inline", "must_understand": False, "metadata": {}}


def tree_metadata(store_path: Path) -> dict[str, dict[str, Any]]:
    """Every node's zarr.json below the root, by path: the root's consolidated copy, as
    `zarr.consolidate_metadata` writes it (a flat listing, each group with an empty inline copy of its own),
    read as the JSON files they are: zarr's own pass parses each node into its objects, 222 s at 4,000
    shapes against 2 s here (bench/results/store.md). ValueError names a node that is not a Zarr v3 node's
    metadata (zarr would refuse it too); temporaries (records being written) are left out."""
    root = Path(store_path)
    entries: dict[str, dict[str, Any]] = {}
    for folder, children, files in os.walk(root):
        children[:] = sorted(c for c in children if not c.startswith((TMP_PREFIX, ".")))
        here = Path(folder)
        if here == root:
            continue
        if "zarr.json" not in files:  # not a node: zarr's pass does not look below it either
            children[:] = []
            continue
        path = here / "zarr.json"
        document = json.loads(path.read_bytes())
        kind = document.get("node_type") if isinstance(document, dict) else None
        if kind not in ("array", "group") or document.get("zarr_format") != 3:
            raise ValueError(f"{path}: not the metadata of a Zarr v3 array or group")
        if kind == "array":
            children[:] = []  # its chunks
        else:
            document = _node(document) | {"consolidated_metadata": _INLINE_EMPTY}
        entries[here.relative_to(root).as_posix()] = document
    return dict(sorted(entries.items(), key=lambda item: (item[0].count("/"), item[0])))


PLAIN_GROUP = {"attributes": {}, "zarr_format": 3, "node_type": "group"}  # every stage group's zarr.json


def group_problem(store_path: Path, group: str) -> str | None:
    """None when a stage group's zarr.json is what it always is (an empty group; or the group is not there
    yet), else what is wrong with it, naming the file (`restore_groups` rewrites it)."""
    path = Path(store_path) / group / "zarr.json"
    try:
        document = json.loads(path.read_bytes())
    except FileNotFoundError:
        return f"{path}: missing" if path.parent.is_dir() else None
    except (OSError, ValueError) as exc:
        return f"{path}: unreadable ({type(exc).__name__})"
    if not isinstance(document, dict) or _node(document) != PLAIN_GROUP:
        return f"{path}: not the empty group's metadata it was written as (edited)"
    return None


def restore_groups(store_path: Path) -> None:
    """Write each stage group's zarr.json that is missing or not what it always is (it holds nothing else)."""
    for group in stage_groups(store_path):
        path = Path(store_path) / group / "zarr.json"
        if not path.is_file() or group_problem(store_path, group):
            path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write(path, json.dumps(PLAIN_GROUP, indent=2))


def init_store(store_path: Path) -> None:
    """Create the store and its stage groups if missing, or their metadata if edited (called once by a flow
    before any task runs)."""
    path = Path(store_path)
    if path.exists() and not path.is_dir():
        raise StoreError(f"{store_path} is a file, not a Zarr store folder: move it away or change the layout")
    if not (path / "zarr.json").is_file():  # (an existing root is not opened: its consolidated tree is big)
        zarr.open_group(store_path, mode="a", use_consolidated=False)
    restore_groups(path)


def _require_store(store_path: Path) -> None:
    if Path(store_path).is_file():
        raise StoreError(f"{store_path} is a file, not a Zarr store folder: move it away or change the layout")
    if not (Path(store_path) / "zarr.json").is_file():
        raise StoreError(f"no store at {store_path}: run the preprocess stage first")


def write_record(store_path: Path, group: str, name: str, arrays: dict[str, np.ndarray], attrs: dict[str, Any]) -> None:
    """Write one record atomically: arrays and attrs land together or not at all."""
    _require_store(store_path)
    group_dir = Path(store_path) / group
    final_dir = group_dir / name
    tmp_name = f"{TMP_PREFIX}{name}-{uuid.uuid4().hex[:8]}"
    # The record is opened at its own folder: the root's zarr.json holds the whole consolidated tree, and
    # parsing it for every record would cost more than writing the record; nor does a record depend on its
    # stage group's metadata (rewritten by `restore_groups` when it is damaged).
    record = zarr.open_group(group_dir / tmp_name, mode="w")
    for key, value in arrays.items():
        create_array(record, group, key, value)
    attrs = json.loads(json.dumps(attrs))  # plain JSON types only, fail here if not
    record.attrs.update({**attrs, integrity.INTEGRITY_ATTR: integrity.listing(group_dir / tmp_name, attrs)})
    _stale_marker(store_path).touch()
    replace_dir(group_dir / tmp_name, final_dir)


def read_record(store_path: Path, group: str, name: str, keys: list[str] | None = None):
    """(arrays, attrs) of one record; `keys` limits which arrays are read. StoreError if it is missing."""
    _require_store(store_path)
    record_dir = Path(store_path) / group / name
    where = f"{group}/{name} of {store_path}"
    try:
        record = zarr.open_group(record_dir, mode="r")
        attrs = dict(record.attrs)
    except (FileNotFoundError, zarr.errors.GroupNotFoundError) as exc:
        raise StoreError(f"{store_path}: no record {group}/{name}") from exc
    except Exception as exc:  # unreadable metadata: zarr raises JSON, value and type errors
        raise DamagedRecordError(where, f"{record_dir / 'zarr.json'}: {type(exc).__name__}: {exc}") from exc
    names = keys if keys is not None else integrity.array_names(attrs) or sorted(record.array_keys())
    problem = integrity.check_record(record_dir, attrs, names)
    if problem:
        raise DamagedRecordError(where, problem)
    arrays = {}
    for key in names:
        try:
            arrays[key] = record[key][...]
        except KeyError as exc:
            raise StoreError(f"{store_path}: record {group}/{name} has no array {exc}") from exc
        except Exception as exc:  # a checksum that fails, bytes that do not decompress: name the chunk file
            problem = integrity.check_record(record_dir, attrs, [key], deep=True)
            raise DamagedRecordError(where, problem or f"{record_dir / key}: {type(exc).__name__}: {exc}") from exc
    attrs.pop(integrity.INTEGRITY_ATTR, None)
    return arrays, attrs


def list_records(store_path: Path, group: str) -> dict[str, dict[str, Any]]:
    """{name: attrs} of every complete record of a group (temporary and half-written ones are skipped)."""
    group_dir = Path(store_path) / group
    if not group_dir.is_dir():
        return {}
    records = {}
    for child in sorted(group_dir.iterdir()):
        meta = child / "zarr.json"
        if child.name.startswith(TMP_PREFIX) or not meta.is_file():
            continue
        try:
            attrs = json.loads(meta.read_text()).get("attributes", {})
        except (OSError, ValueError, AttributeError):
            continue  # unreadable metadata: treated as absent, so the stage redoes it
        if not isinstance(attrs, dict):
            continue  # as unreadable
        attrs.pop(integrity.INTEGRITY_ATTR, None)
        records[child.name] = attrs
    return records


def record_problem(store_path: Path, group: str, name: str, deep: bool = True) -> str | None:
    """None when a record is whole (its metadata and every chunk as written; `deep`: and each chunk's checksum
    holds), else what is wrong with it, naming the file. A record of an older version (no ledger, or one of
    its chunks only) is not whole: UNCHECKED, its stage recomputes it once."""
    record_dir = Path(store_path) / group / name
    try:
        attrs = json.loads((record_dir / "zarr.json").read_bytes()).get("attributes", {})
    except (OSError, ValueError, AttributeError) as exc:
        return f"{record_dir / 'zarr.json'}: record metadata unreadable ({type(exc).__name__})"
    if not isinstance(attrs, dict):
        return f"{record_dir / 'zarr.json'}: record metadata unreadable (its attributes are not a mapping)"
    # and the files it owns outside the store (an asset's PLY and GLB files): pipeline.outputs
    problem = integrity.check_record(record_dir, attrs, deep=deep) or outputs.problem(
        record_dir, attrs.get(outputs.FILES_ATTR), deep
    )
    return problem or (None if integrity.has_listing(attrs) else UNCHECKED)


def remove_record(store_path: Path, group: str, name: str) -> None:
    if (Path(store_path) / group / name).exists():
        _stale_marker(store_path).touch()
        remove_path(Path(store_path) / group / name)


def clean_temporaries(store_path: Path) -> int:
    """Delete what killed tasks left under temporary names. Returns how many were removed."""
    removed = 0
    for group in stage_groups(store_path):
        group_dir = Path(store_path) / group
        if group_dir.is_dir():
            for child in group_dir.iterdir():
                if child.name.startswith(TMP_PREFIX):
                    remove_path(child)
                    removed += 1
    return removed


def failure_name(stage: str, shape_id: str) -> str:
    return f"{stage}__{shape_id}"


def write_failure(store_path: Path, failure: FailureRecord) -> None:
    """Record that an item failed a stage, with the file and the reason (kept until it succeeds)."""
    if not failure.time:
        failure = replace(failure, time=time.strftime("%Y-%m-%dT%H:%M:%S%z"))
    write_record(store_path, "failures", failure_name(failure.stage, failure.shape_id), {}, asdict(failure))


def list_failures(store_path: Path, stage: str | None = None) -> list[FailureRecord]:
    """Every failure record (of one stage), sorted by stage and item."""
    fields = set(FailureRecord.__dataclass_fields__)
    failures = [
        FailureRecord(**{k: v for k, v in attrs.items() if k in fields})
        for attrs in list_records(store_path, "failures").values()
        if stage is None or attrs.get("stage") == stage
    ]
    return sorted(failures, key=lambda f: (f.stage, f.shape_id))


def _root_document(store_path: Path) -> dict[str, Any]:
    # The root's zarr.json read as the JSON it is: zarr would parse the whole consolidated tree first (2 s
    # for a demo-sized store, measured), and the manifests are one key of the root's attributes.
    _require_store(store_path)
    return json.loads((Path(store_path) / "zarr.json").read_text())


def read_root_attrs(store_path: Path) -> dict[str, Any]:
    """The root's attributes (the manifests), parsed alone: they are the root document's first member
    (`write_manifest` puts them there), and the whole tree's consolidated metadata after them (13 MB at 400
    shapes, 0.6 s to parse: bench/results/store.md) is neither parsed nor, past the first MB, read."""
    _require_store(store_path)
    path = Path(store_path) / "zarr.json"
    with open(path, "rb") as handle:
        text, size = b"", ROOT_READ_BYTES
        while chunk := handle.read(size):
            text += chunk
            size *= 2
            if (found := _leading_attributes(text)) is not None:
                return dict(found)
    document = json.loads(text)  # not attributes first (a root zarr wrote): the whole document
    return dict(document.get("attributes", {}))


ROOT_READ_BYTES = 1 << 20
_ATTRIBUTES_FIRST = re.compile(rb'\A\s*\{\s*"attributes"\s*:\s*')


def _leading_attributes(text: bytes) -> dict[str, Any] | None:
    """The value of a document's first member when it is "attributes" and `text` (the document's first
    bytes) holds all of it; else None."""
    start = _ATTRIBUTES_FIRST.match(text)
    if start is None:
        return None
    try:
        value, _ = json.JSONDecoder().raw_decode(text[start.end() :].decode(errors="ignore"))
    except ValueError:
        return None  # cut short: more of the file is needed
    return value if isinstance(value, dict) else None


def write_manifest(store_path: Path, stage: str, manifest: dict[str, Any]) -> None:
    """Store the stage's summary in the root attrs (the document replaced atomically, its consolidated
    metadata kept), then consolidate when records changed since the last time (flows only, once per stage
    run)."""
    document = _root_document(store_path)
    attributes = document.setdefault("attributes", {})
    attributes[stage] = json.loads(json.dumps(manifest))
    digests = attributes.get(MANIFEST_DIGESTS)
    attributes[MANIFEST_DIGESTS] = {**(digests if isinstance(digests, dict) else {}), stage: _digest(attributes[stage])}
    document = {"attributes": attributes} | document  # first: `read_root_attrs` reads no further
    atomic_write(Path(store_path) / "zarr.json", json.dumps(document, indent=2))
    stale = _stale(store_path) or not document.get("consolidated_metadata")
    if stale or consolidated_problem(store_path, document):
        consolidate(store_path)


def _node(document: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in document.items() if k != "consolidated_metadata"}


def consolidated_problem(
    store_path: Path, document: dict[str, Any] | None = None, damaged: Collection[str] = ()
) -> str | None:
    """None when every entry of the root's consolidated metadata (what `zarr.open_consolidated` and xarray
    read instead of the files) equals its node's own zarr.json, else the first that differs, named; the
    nodes of the `damaged` records ("group/name", already named as such) are not compared. A store without
    consolidated metadata, or whose records changed since it was written (the stale marker: it is rewritten
    when the stage ends), has nothing to compare. The store's own readers never use the copy."""
    document = _root_document(store_path) if document is None else document
    copy = document.get("consolidated_metadata") or {}
    entries = (copy.get("metadata") or {}) if isinstance(copy, dict) else None
    if _stale(store_path):
        return None
    root = Path(store_path) / "zarr.json"
    if not isinstance(entries, dict):
        return f"{root}: the consolidated metadata is not a listing of nodes (edited)"
    for name, entry in sorted(entries.items()):
        if any(part.startswith(TMP_PREFIX) for part in name.split("/")) or "/".join(name.split("/")[:2]) in damaged:
            continue  # a record being written when the copy was made, or one found damaged
        path = Path(store_path) / name / "zarr.json"
        try:
            own = json.loads(path.read_bytes())
        except (OSError, ValueError):
            return f"{root}: the consolidated metadata lists {name}, whose {path} is missing or unreadable"
        if not isinstance(entry, dict) or _node(own) != _node(entry):
            return f"{root}: the consolidated metadata of {name} differs from {path} (edited)"
    return None


MANIFEST_DIGESTS = "_manifests"  # root attr: {stage: sha256 of its manifest as written}


def _digest(manifest: Any) -> str:
    return integrity.digest(json.dumps(manifest, sort_keys=True).encode())


def manifest_problem(store_path: Path, stage: str, attributes: dict[str, Any] | None = None) -> str | None:
    """None when the stage's manifest in the root attrs is as written (or absent, or of an older version
    without a digest), else what is wrong, naming the file."""
    attributes = read_root_attrs(store_path) if attributes is None else attributes
    digests = attributes.get(MANIFEST_DIGESTS)
    written = digests.get(stage) if isinstance(digests, dict) else None
    if stage in attributes and written is not None and _digest(attributes[stage]) != written:
        return f"{Path(store_path) / 'zarr.json'}: the {stage} manifest differs from what was written (edited)"
    return None


def manifest_stages(store_path: Path) -> list[str]:
    """The stages with a manifest in the root attrs."""
    return sorted(k for k in read_root_attrs(store_path) if k != MANIFEST_DIGESTS)


def read_manifest(store_path: Path, stage: str) -> dict[str, Any]:
    """The stage's manifest; an edited one reads as none (`verify` names it): the stage runs again and
    writes it anew, finding its records by their keys."""
    attributes = read_root_attrs(store_path)
    return {} if manifest_problem(store_path, stage, attributes) else attributes.get(stage, {})


def drop_manifest(store_path: Path, stage: str) -> None:
    """Remove a stage's manifest from the root attrs (`verify --repair` of an edited one)."""
    document = _root_document(store_path)
    document.get("attributes", {}).pop(stage, None)
    atomic_write(Path(store_path) / "zarr.json", json.dumps(document, indent=2))
