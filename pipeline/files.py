"""Files on disk: the one atomic-write helper, folder swaps, content hashes and cache keys.

Every artifact the pipeline writes goes through `atomic_write` (or `atomic_path` for writers that want a
file name, or `replace_dir` for a folder built aside): it lands under a temporary name in the same folder
and is renamed into place, so a kill never leaves a half-written file that looks complete.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

# Temporary names start with this (the store skips and cleans them). It holds a "~", which no shape or
# asset id can hold (catalog ids keep letters, digits, "_", "." and "-"), so that no user file ever
# takes a temporary's name: a mesh `.tmp-a.obj` is the shape `.tmp-a` like any other.
TMP_PREFIX = ".~tmp-"
# The mode of every file we write: what a plain open() gives under this process's umask (0644 under the
# usual 022), also for files that a library wrote through mkstemp (0600): outputs are for other users too.
_UMASK = os.umask(0o022)
os.umask(_UMASK)
FILE_MODE = 0o666 & ~_UMASK


def make_readable(path: str | os.PathLike) -> None:
    """Give `path` (a file, or every file under a folder) the mode of a plainly created file."""
    path = Path(path)
    for item in [path] if path.is_file() else (p for p in path.rglob("*") if p.is_file()):
        os.chmod(item, FILE_MODE)


def temporary_name(path: Path, tag: str = "") -> Path:
    """A fresh temporary path beside `path` (same folder, so that the final rename is atomic)."""
    return path.with_name(f"{TMP_PREFIX}{tag}{path.name}-{uuid.uuid4().hex[:8]}")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path to write to; on success it replaces `path`, on failure it is removed."""
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_name(final)
    try:
        yield tmp
        make_readable(tmp)
        os.replace(tmp, final)
    except OSError as exc:
        if exc.filename is None:  # a write() that found no space names no file: name the one written
            raise OSError(exc.errno, exc.strerror, str(final)) from exc
        raise
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write(path: str | os.PathLike, data: bytes | str) -> Path:
    """Write bytes (or UTF-8 text) to `path` atomically; returns the path."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data.encode("utf-8") if isinstance(data, str) else data)
    return Path(path)


def write_if_changed(path: str | os.PathLike, data: bytes | str) -> bool:
    """Write `data` to `path` atomically unless the file already holds exactly it; whether it wrote."""
    data = data.encode("utf-8") if isinstance(data, str) else data
    with contextlib.suppress(OSError):
        if Path(path).read_bytes() == data:
            return False
    atomic_write(path, data)
    return True


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    """`obj` as indented JSON (paths and other objects as strings), atomically."""
    return atomic_write(path, json.dumps(obj, indent=1, default=str))


def read_json(path: str | os.PathLike) -> Any | None:
    """The JSON document at `path`, or None when it is missing or unreadable (then it is recomputed)."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError):
        return None


def remove_temporaries(*folders: Path) -> int:
    """Delete what killed writers left under temporary names in `folders` (call it holding the store's lock,
    so that no writer of the catalog is running). Returns how many were removed."""
    found = [p for folder in folders if Path(folder).is_dir() for p in Path(folder).rglob(f"{TMP_PREFIX}*")]
    for path in sorted(found, reverse=True):  # deepest first
        remove_path(path)
    return len(found)


def remove_path(path: Path) -> None:
    """Remove a folder with what it holds, or a file (or a link) in its place."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def replace_dir(new: Path, final: Path) -> None:
    """Put folder `new` in the place of `final` (the old one is renamed aside first, then removed)."""
    trash = None
    if final.exists():
        trash = temporary_name(final, "old-")
        os.rename(final, trash)
    os.rename(new, final)
    if trash is not None:
        remove_path(trash)


def file_sha256(path: str | os.PathLike) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def content_key(*parts: Any) -> str:
    """sha256 of the JSON form of `parts` (dicts sorted): the cache key of anything derived from them."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()
