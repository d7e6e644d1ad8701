"""Checksums on every stored array, and the checks that find a damaged record before anything trusts it.

Every array of a record is written with Zarr v3's crc32c codec after zstd (`ARRAY_CODECS`, the one place
the codecs are chosen): each chunk file ends with the CRC32C of the bytes before it, and Zarr verifies it
on every read. A missing chunk, though, reads back as the fill value (zeros), silently; so each record's
attrs also list its arrays and the size of every chunk file as written (`INTEGRITY_ATTR`). Two checks:

- `check_record(..., deep=False)`: every listed chunk file exists with its size, every array's metadata
  parses (stat calls and a few small reads: done before every read of a record);
- `check_record(..., deep=True)`: and every chunk's checksum holds (reads the files, decompresses nothing:
  done on a stage's own records before it trusts them as current, and by `shapeflow verify`).

A record written before checksums existed has no listing: it reads as before, and its stage recomputes it.
"""

from __future__ import annotations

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


def listing(record_dir: Path) -> dict[str, Any]:
    """What a record holds as written: {"arrays": [names], "chunks": {relative path: bytes}} (the attr)."""
    arrays, chunks = [], {}
    for child in sorted(Path(record_dir).iterdir()):
        if not child.is_dir():
            continue
        arrays.append(child.name)
        for path in sorted(child.rglob("*")):
            if path.is_file() and path.name != METADATA:
                chunks[path.relative_to(record_dir).as_posix()] = path.stat().st_size
    return {"arrays": arrays, "chunks": chunks}


def _checksum_ok(data: bytes) -> bool:
    return len(data) >= 4 and google_crc32c.value(data[:-4]) == int.from_bytes(data[-4:], "little")


def check_record(record_dir: Path, attrs: dict[str, Any], arrays: list[str] | None = None,
                 deep: bool = False) -> str | None:  # fmt: skip
    """None when the record's files are as written (only `arrays`, when given), else what is wrong,
    naming the file. Without a listing (a record of an older version) there is nothing to check: None."""
    record_dir = Path(record_dir)
    written = attrs.get(INTEGRITY_ATTR)
    if not isinstance(written, dict):
        return None
    wanted = set(written.get("arrays", [])) if arrays is None else set(arrays)
    for name in sorted(wanted & set(written.get("arrays", []))):
        try:
            json.loads((record_dir / name / METADATA).read_bytes())
        except (OSError, ValueError) as exc:
            return f"{record_dir / name / METADATA}: array metadata unreadable ({type(exc).__name__})"
    for relative, size in written.get("chunks", {}).items():
        if relative.split("/", 1)[0] not in wanted:
            continue
        path = record_dir / relative
        try:
            actual = os.stat(path).st_size
        except FileNotFoundError:
            return f"{path}: chunk file missing"
        except OSError as exc:
            return f"{path}: cannot be read ({exc.strerror})"
        if actual != size:
            return f"{path}: {actual} bytes where {size} were written (truncated or overwritten)"
        if deep and not _checksum_ok(path.read_bytes()):
            return f"{path}: checksum mismatch (the chunk's bytes changed)"
    return None


def array_names(attrs: dict[str, Any]) -> list[str]:
    """The arrays a record was written with (none listed for a record of an older version)."""
    written = attrs.get(INTEGRITY_ATTR)
    return list(written.get("arrays", [])) if isinstance(written, dict) else []


def has_listing(attrs: dict[str, Any]) -> bool:
    """Whether the record was written with checksums and a listing of its files (this version)."""
    return isinstance(attrs.get(INTEGRITY_ATTR), dict)
