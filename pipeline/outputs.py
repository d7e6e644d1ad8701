"""Files that a record or a manifest owns outside the store (an asset's PLY and GLB files, the report page),
under the same integrity as the chunks.

When they are written their ledger is kept with their owner: {path relative to a base folder: {"bytes",
"crc32c"}} (a store record keeps it in its attrs under `FILES_ATTR`, paths relative to the record's own
folder, so that a data root moved whole still checks). `problem` says what is wrong with them, naming the
file: missing, another size, other bytes (`deep`); such an owner is damaged, and its stage writes it again.
`sweep` removes the files of a folder that no ledger owns (assets of a pair no longer wanted).
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import google_crc32c

from pipeline.integrity import size_problem

FILES_ATTR = "_files"


def crc32c(path: str | os.PathLike) -> int:
    checksum = google_crc32c.Checksum()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            checksum.update(block)
    return int.from_bytes(checksum.digest(), "big")


def ledger(base: str | os.PathLike, paths: Iterable[str | os.PathLike]) -> dict[str, dict[str, int]]:
    """{path relative to `base`: {"bytes", "crc32c"}} of files just written."""
    return {
        os.path.relpath(path, base): {"bytes": os.stat(path).st_size, "crc32c": crc32c(path)} for path in sorted(paths)
    }


def problem(base: str | os.PathLike, files: dict[str, Any] | None, deep: bool = True) -> str | None:
    """None when every file of the ledger is as written (`deep`: its bytes too, else its size), else what is
    wrong, naming the file."""
    for relative, written in sorted((files or {}).items()):
        path = Path(os.path.abspath(Path(base) / relative))
        if wrong := size_problem(path, written.get("bytes")):
            return wrong
        if deep and crc32c(path) != written.get("crc32c"):
            return f"{path}: checksum mismatch (the file's bytes changed)"
    return None


def owned(base: str | os.PathLike, files: dict[str, Any] | None) -> set[Path]:
    """The absolute paths of a ledger's files."""
    return {Path(os.path.abspath(Path(base) / relative)) for relative in files or {}}


def sweep(folder: str | os.PathLike, keep: set[Path]) -> list[Path]:
    """Remove every file under `folder` not in `keep` (absolute, normalised paths), then the folders left
    empty; returns the files removed. Call it holding the store's writer lock."""
    folder = Path(os.path.abspath(folder))
    if not folder.is_dir():
        return []
    removed = [path for path in sorted(folder.rglob("*")) if path.is_file() and path not in keep]
    for path in removed:
        path.unlink(missing_ok=True)
    for sub in sorted((p for p in folder.rglob("*") if p.is_dir()), reverse=True):
        if not any(sub.iterdir()):
            sub.rmdir()
    return removed
