"""Checksums on every stored array, and the checks that find a damaged record before anything trusts it.

Every array of a record is written with Zarr v3's crc32c codec after zstd (`ARRAY_CODECS`, the one place
the codecs are chosen): each chunk file ends with the CRC32C of the bytes before it, and Zarr verifies it
on every read. A missing chunk, though, reads back as the fill value (zeros), silently; so each record's
attrs also list its arrays and the size of every chunk file as written (`INTEGRITY_ATTR`). The metadata is in
the same ledger: the sha256 of every array's zarr.json (an edited data type, byte order, shape or codec
would decode the chunks into other numbers, each chunk's checksum still holding), and of the record's own
attributes (its cache key, its frame: the group's zarr.json, less the ledger itself). Two checks:

- `check_record(..., deep=False)`: the record's attributes and every array's metadata are as written,
  every listed chunk file exists with its size (stat calls and a few small reads: done before every read
  of a record);
- `check_record(..., deep=True)`: and every chunk's checksum holds (reads the files, decompresses nothing:
  done on a stage's own records before it trusts them as current, and by `shapeflow verify`).

A record written by an older version (no listing, or a listing of its chunks only: `LEDGER_VERSION` 1)
reads as before, checked as far as its listing goes, and is not current: its stage recomputes it once.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import google_crc32c
from zarr.codecs import Crc32cCodec, ZstdCodec

# The codecs of every array the store writes (zstd as Zarr's default, then the checksum of the result).
ARRAY_CODECS: dict[str, Any] = {"compressors": (ZstdCodec(level=0), Crc32cCodec())}
INTEGRITY_ATTR = "_integrity"
METADATA = "zarr.json"
LEDGER_VERSION = 2  # 2: chunks, array metadata and the record's attributes; 1 (older): chunks only


def digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def attributes_digest(attrs: dict[str, Any]) -> str:
    """The sha256 of a record's attributes as JSON (keys sorted), less the ledger itself."""
    plain = {k: v for k, v in attrs.items() if k != INTEGRITY_ATTR}
    return digest(json.dumps(plain, sort_keys=True).encode())


def listing(record_dir: Path, attrs: dict[str, Any]) -> dict[str, Any]:
    """What a record holds as written (the attr): its arrays, the bytes of every chunk file, the sha256 of
    every array's metadata file and of the record's attributes `attrs`."""
    arrays, chunks, metadata = [], {}, {}
    for child in sorted(Path(record_dir).iterdir()):
        if not child.is_dir():
            continue
        arrays.append(child.name)
        metadata[f"{child.name}/{METADATA}"] = digest((child / METADATA).read_bytes())
        for path in sorted(child.rglob("*")):
            if path.is_file() and path.name != METADATA:
                chunks[path.relative_to(record_dir).as_posix()] = path.stat().st_size
    return {
        "version": LEDGER_VERSION,
        "arrays": arrays,
        "chunks": chunks,
        "metadata": metadata,
        "attributes": attributes_digest(attrs),
    }


def _checksum_ok(data: bytes) -> bool:
    return len(data) >= 4 and google_crc32c.value(data[:-4]) == int.from_bytes(data[-4:], "little")


def _metadata_problem(path: Path, written: str | None) -> str | None:
    try:
        data = path.read_bytes()
        json.loads(data)
    except (OSError, ValueError) as exc:
        return f"{path}: array metadata unreadable ({type(exc).__name__})"
    if written is not None and digest(data) != written:
        return f"{path}: array metadata differs from what was written (data type, byte order, shape or codecs edited)"
    return None


def size_problem(path: Path, written: Any, what: str = "file") -> str | None:
    """None when the file at `path` has the `written` size, else what is wrong (gone, unreadable, another
    size), naming it as `what`."""
    try:
        size = os.stat(path).st_size
    except FileNotFoundError:
        return f"{path}: {what} missing"
    except OSError as exc:
        return f"{path}: cannot be read ({exc.strerror})"
    if size != written:
        return f"{path}: {size} bytes where {written} were written (truncated or overwritten)"
    return None


def _unlisted(record_dir: Path, array: str, chunks: dict[str, int]) -> Path | None:
    """The first file of an array's folder that is neither its metadata nor a chunk the ledger lists (a
    chunk of fill values is never written: one added there would be read)."""
    for path in sorted((record_dir / array).rglob("*")):
        if path.is_file() and path.name != METADATA and path.relative_to(record_dir).as_posix() not in chunks:
            return path
    return None


def check_record(
    record_dir: Path, attrs: dict[str, Any], arrays: list[str] | None = None, deep: bool = False
) -> str | None:
    """None when the record's files are as written (only `arrays`, when given), else what is wrong,
    naming the file. Without a listing (a record of an older version) there is nothing to check: None."""
    record_dir = Path(record_dir)
    written = attrs.get(INTEGRITY_ATTR)
    if not isinstance(written, dict):
        return None
    shapes = (("arrays", list), ("chunks", dict), ("metadata", dict), ("version", int))
    if not all(isinstance(written.get(key, kind()), kind) for key, kind in shapes) or not all(
        isinstance(name, str) for name in written.get("arrays", [])
    ):
        return f"{record_dir / METADATA}: the record's ledger is not one (edited)"
    current = written.get("version", 1) >= LEDGER_VERSION  # everything listed: a digest missing is damage
    if (current or "attributes" in written) and attributes_digest(attrs) != written.get("attributes"):
        return f"{record_dir / METADATA}: the record's attributes differ from what was written (edited)"
    listed = set(written.get("arrays", []))
    wanted = listed if arrays is None else set(arrays)
    metadata = written.get("metadata", {})
    for name in sorted(wanted):
        if name not in listed:
            if current and (record_dir / name).exists():
                return f"{record_dir / name}: an array its record's ledger does not list (added or the ledger edited)"
            continue
        problem = _metadata_problem(
            record_dir / name / METADATA, metadata.get(f"{name}/{METADATA}", "" if current else None)
        )
        if problem:
            return problem
        if deep and current and (extra := _unlisted(record_dir, name, written["chunks"])):
            return f"{extra}: a chunk file its record's ledger does not list (added)"
    for relative, size in written.get("chunks", {}).items():
        if relative.split("/", 1)[0] not in wanted:
            continue
        path = record_dir / relative
        if problem := size_problem(path, size, "chunk file"):
            return problem
        if deep and not _checksum_ok(path.read_bytes()):
            return f"{path}: checksum mismatch (the chunk's bytes changed)"
    return None


def array_names(attrs: dict[str, Any]) -> list[str]:
    """The arrays a record was written with (none listed for a record of an older version)."""
    arrays = attrs.get(INTEGRITY_ATTR, {}).get("arrays") if isinstance(attrs.get(INTEGRITY_ATTR), dict) else None
    return [name for name in arrays if isinstance(name, str)] if isinstance(arrays, list) else []


def has_listing(attrs: dict[str, Any]) -> bool:
    """Whether the record was written with this version's ledger (its chunks and its metadata)."""
    written = attrs.get(INTEGRITY_ATTR)
    version = written.get("version", 1) if isinstance(written, dict) else 0
    return isinstance(version, int) and version >= LEDGER_VERSION
