"""The Zarr store of a catalog: one record (a child group of arrays + attrs) per shape and stage.

Layout (Zarr v3, local directory store)::

    STORE/                      root group; its attrs hold one manifest per stage (written by flows only)
      shapes/<shape_id>/        preprocessed shape: vertices, faces, samples, occupancy, labels, transform
      canonical/<shape_id>/     shape deformed to the hub
      correspondence/<shape_id>/ dense maps to the reference templates
      assets/<asset_id>/        per-vertex maps of a deformed asset
      failures/<stage>__<id>/   a failed shape: attrs {stage, shape_id, source, reason, key}

Why records are written the way they are (see STACK.md): concurrent writers lose attribute updates on a
shared group, so each task writes only its own child group, under a temporary name, and renames it into
place when complete. A killed task therefore leaves either the old record or the new one, never half of
one, and the record's own attrs (its cache key) are the truth a restarted run reads. Root attrs are
written by one flow at the end of a stage, never by tasks.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import time
import uuid
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from pipeline.errors import StoreError
from pipeline.files import TMP_PREFIX, replace_dir

STAGE_GROUPS = ("shapes", "canonical", "correspondence", "assets", "failures")


@dataclass(frozen=True)
class FailureRecord:
    """An item that failed a stage: the file or id it came from and why; kept until the item succeeds."""

    stage: str
    shape_id: str  # the item's id (a shape, or an asset's template__to__target)
    source: str
    reason: str
    key: str  # the item's cache key when it failed: the same key is not retried unless asked
    time: str = ""


def init_store(store_path: Path) -> None:
    """Create the store and its stage groups if missing (called once by a flow before any task runs)."""
    root = zarr.open_group(store_path, mode="a")
    for name in STAGE_GROUPS:
        root.require_group(name)


def _require_store(store_path: Path) -> None:
    if not (Path(store_path) / "zarr.json").is_file():
        raise StoreError(f"no store at {store_path}: run the preprocess stage first")


def write_record(
    store_path: Path, group: str, name: str, arrays: dict[str, np.ndarray], attrs: dict[str, Any]
) -> None:
    """Write one record atomically: arrays and attrs land together or not at all."""
    _require_store(store_path)
    group_dir = Path(store_path) / group
    final_dir = group_dir / name
    tmp_name = f"{TMP_PREFIX}{name}-{uuid.uuid4().hex[:8]}"
    record = zarr.open_group(store_path, mode="r+").require_group(group).create_group(tmp_name)
    for key, value in arrays.items():
        value = np.ascontiguousarray(value)
        chunks = value.shape if value.size else None
        record.create_array(key, data=value, chunks=chunks if chunks else "auto")
    record.attrs.update(json.loads(json.dumps(attrs)))  # plain JSON types only, fail here if not
    replace_dir(group_dir / tmp_name, final_dir)


def read_record(store_path: Path, group: str, name: str, keys: list[str] | None = None):
    """(arrays, attrs) of one record; `keys` limits which arrays are read. StoreError if it is missing."""
    _require_store(store_path)
    try:
        record = zarr.open_group(Path(store_path) / group / name, mode="r")
    except (FileNotFoundError, zarr.errors.GroupNotFoundError) as exc:
        raise StoreError(f"{store_path}: no record {group}/{name}") from exc
    names = keys if keys is not None else sorted(record.array_keys())
    try:
        arrays = {key: record[key][...] for key in names}
    except KeyError as exc:
        raise StoreError(f"{store_path}: record {group}/{name} has no array {exc}") from exc
    return arrays, dict(record.attrs)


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
            records[child.name] = json.loads(meta.read_text()).get("attributes", {})
        except (OSError, json.JSONDecodeError):
            continue  # unreadable metadata: treated as absent, so the stage redoes it
    return records


def remove_record(store_path: Path, group: str, name: str) -> None:
    shutil.rmtree(Path(store_path) / group / name, ignore_errors=True)


def clean_temporaries(store_path: Path) -> int:
    """Delete what killed tasks left under temporary names. Returns how many were removed."""
    removed = 0
    for group in STAGE_GROUPS:
        group_dir = Path(store_path) / group
        if group_dir.is_dir():
            for child in group_dir.iterdir():
                if child.name.startswith(TMP_PREFIX):
                    shutil.rmtree(child, ignore_errors=True)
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


def read_root_attrs(store_path: Path) -> dict[str, Any]:
    _require_store(store_path)
    return dict(zarr.open_group(store_path, mode="r").attrs)


def write_manifest(store_path: Path, stage: str, manifest: dict[str, Any]) -> None:
    """Store the stage's summary in the root attrs (flows only, once per stage run)."""
    root = zarr.open_group(store_path, mode="r+")
    root.attrs[stage] = json.loads(json.dumps(manifest))


def read_manifest(store_path: Path, stage: str) -> dict[str, Any]:
    return read_root_attrs(store_path).get(stage, {})


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class StoreLock:
    """An exclusive lock on a store for one pipeline run (a second run is refused, not interleaved).

    The lock file holds the owner's host and PID; a lock left by a dead process on this host is taken over.
    """

    def __init__(self, store_path: Path, owner: str = "pipeline run"):
        self.store_path = Path(store_path)
        self.path = self.store_path.with_name(self.store_path.name + ".lock")
        self.owner = owner
        self.nested = False

    def __enter__(self) -> StoreLock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        info = {"pid": os.getpid(), "host": socket.gethostname(), "owner": self.owner,
                "since": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                holder = self._holder()
                if holder and holder.get("host") == socket.gethostname() and holder.get("pid") == os.getpid():
                    self.nested = True  # a stage flow inside a pipeline run that already holds it
                    return self
                if holder and (holder.get("host") != socket.gethostname() or _pid_alive(holder["pid"])):
                    raise StoreError(
                        f"{self.store_path}: another run holds this store ({holder.get('owner')}, pid "
                        f"{holder.get('pid')} on {holder.get('host')} since {holder.get('since')}); "
                        f"wait for it to finish, or delete {self.path} if that process is gone"
                    ) from None
                self.path.unlink(missing_ok=True)  # stale lock of a dead process
                continue
            with os.fdopen(fd, "w") as handle:
                json.dump(info, handle)
            return self
        raise StoreError(f"could not take the lock {self.path}")

    def _holder(self) -> dict[str, Any] | None:
        try:
            return json.loads(self.path.read_text())
        except (OSError, json.JSONDecodeError):
            return None

    def __exit__(self, *exc_info) -> None:
        if not self.nested:
            self.path.unlink(missing_ok=True)
