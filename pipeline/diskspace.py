"""Disk space: a stage's estimated need checked before it starts, and a full disk named in one line.

`require(stage, path, needed)` refuses a stage (DiskFullError: the stage, the folder, the free space and the
need) when the filesystem under `path` has less free than the estimate (`estimate`: the stage's records to
write, sized like the ones it wrote before); `disk_full` finds the "no space left" in an exception (or in an
item's failure reason, which comes back from its process as text), so that a full disk stops the stage with
that one line instead of being filed as the items' failures.
"""

from __future__ import annotations

import errno
import os
import re
import shutil
from pathlib import Path

from pipeline.errors import DiskFullError

MB = 1 << 20
FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT)
# A fresh Prefect server's database after its migrations, with its write-ahead log during a tiny run:
# 1.9 + 4.2 MB measured.
PREFECT_SERVER_BYTES = 8 * MB
ITEM_BYTES = MB  # an item of a stage that has written no record yet (a tiny catalog's are 50-300 KB)
_REASON = re.compile(r"\[Errno (?:28|122)\][^:']*(?::\s*'([^']*)')?")  # ENOSPC, EDQUOT


def free_bytes(path: str | os.PathLike) -> int:
    """Free bytes on the filesystem of `path` (its nearest existing folder)."""
    path = Path(os.path.abspath(path))
    while not path.exists() and path != path.parent:
        path = path.parent
    return shutil.disk_usage(path).free


def require(stage: str, path: str | os.PathLike, needed: int) -> str:
    """Refuse (DiskFullError) when less than `needed` bytes are free under `path`; else what was checked."""
    free = free_bytes(path)
    if free < needed:
        raise DiskFullError(stage, path, free, needed)
    return f"{stage}: {free / MB:.0f} MB free in {path}, about {needed / MB:.1f} MB needed"


def _tree_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def estimate(group_dir: str | os.PathLike, count: int, extra: int = 0, sample: int = 8) -> int:
    """Bytes `count` new records of a store group need: twice the mean size of a few it holds (ITEM_BYTES
    each when it holds none), and `extra` bytes per record (files written beside the store)."""
    group_dir = Path(group_dir)
    records = sorted(p for p in group_dir.iterdir() if p.is_dir())[:sample] if group_dir.is_dir() else []
    each = 2 * sum(_tree_bytes(r) for r in records) // len(records) if records else ITEM_BYTES
    return count * (each + extra)


def disk_full(exc: BaseException | None) -> OSError | None:
    """The "no space left" OSError in `exc` or its causes, if any."""
    while exc is not None:
        if isinstance(exc, OSError) and exc.errno in FULL_ERRNOS:
            return exc
        exc = exc.__cause__ or exc.__context__
    return None


def full_in_reason(reason: str) -> str | None:
    """The path a failure reason says had no space left ("" when it names none); None when it says no such
    thing."""
    found = _REASON.search(reason)
    return None if found is None else found.group(1) or ""
