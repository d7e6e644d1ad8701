"""The writer lock of a catalog's store: every command that writes the store holds it, one at a time.

The lock is the kernel's (`flock` on `STORE.lock`, beside the store): the kernel releases it when the
holder dies, kill -9 included, so a lock is never stale and never taken over by mistake (the PID in the
file may be reused; the kernel lock cannot be). The file also says who holds it (host, PID, command,
since, and the stage it is at) for the refusal message and `shapeflow status`, which only read it: readers
never wait. A second writer is refused, naming the holder, or with `wait=True` queues until it is free.
Within one process the lock is re-entrant (a stage flow inside a pipeline run that holds it).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.errors import StoreError


@dataclass
class _Held:
    fd: int  # the open lock file: closing it releases the kernel lock
    depth: int  # how many `with` blocks of this process hold it
    info: dict[str, Any]  # what the file says about the holder


_HELD: dict[Path, _Held] = {}  # the locks this process holds, by lock file


def lock_path(store_path: Path) -> Path:
    store_path = Path(store_path)
    return store_path.with_name(store_path.name + ".lock")


def read_holder(store_path: Path) -> dict[str, Any] | None:
    """Who holds the store's lock now, as its file says; None when nobody does (or the holder died)."""
    try:
        holder = json.loads(lock_path(store_path).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(holder, dict):
        return None
    if holder.get("host") == socket.gethostname() and not _pid_alive(holder.get("pid")):
        return None  # the file of a holder killed before it could remove it: the kernel lock is gone
    return holder


def _pid_alive(pid: Any) -> bool:
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _describe(holder: dict[str, Any] | None) -> str:
    if not holder:
        return "another run"
    stage = f", at stage {holder['stage']}" if holder.get("stage") else ""
    return f"{holder.get('owner')} (pid {holder.get('pid')} on {holder.get('host')} since {holder.get('since')}{stage})"


class StoreLock:
    """`with StoreLock(store, owner="shapeflow preprocess demo"):` writes the store alone (module doc).

    wait: queue behind the holder instead of refusing; on_wait(message) is called once when it waits.
    """

    def __init__(
        self,
        store_path: Path,
        owner: str = "pipeline run",
        wait: bool = False,
        on_wait: Callable[[str], None] | None = None,
        poll_s: float = 0.5,
    ):
        self.store_path = Path(store_path)
        self.path = lock_path(self.store_path).resolve()
        self.owner, self.wait, self.on_wait, self.poll_s = owner, wait, on_wait, poll_s

    def __enter__(self) -> StoreLock:
        if self.path in _HELD:
            _HELD[self.path].depth += 1
            return self
        if self.store_path.exists() and not self.store_path.is_dir():
            raise StoreError(f"{self.store_path} is a file, not a Zarr store folder: move it away or change the layout")
        told = False
        while True:
            fd = self._open()
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                message = f"{self.store_path}: held by {_describe(read_holder(self.store_path))}"
                if not self.wait:
                    raise StoreError(f"{message}; wait for it to finish, or pass --wait to queue behind it") from None
                if not told and self.on_wait is not None:
                    self.on_wait(f"{message}; waiting for it to finish ...")
                told = True
                time.sleep(self.poll_s)
                continue
            if self._same_file(fd):
                break
            os.close(fd)  # the holder removed the file as we opened it: take the new one
        info = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "owner": self.owner,
            "since": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        _HELD[self.path] = _Held(fd, 1, info)
        _write_info(fd, info)
        return self

    def _open(self) -> int:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            return os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise StoreError(f"cannot write in {self.path.parent}: {exc.strerror or exc}") from None

    def _same_file(self, fd: int) -> bool:
        try:
            return os.fstat(fd).st_ino == os.stat(self.path).st_ino
        except FileNotFoundError:
            return False

    def note(self, **fields: Any) -> None:
        """Add to what the lock file says about its holder (e.g. stage="train"), for `status`."""
        held = _HELD.get(self.path)
        if held is not None:
            held.info.update(fields)
            _write_info(held.fd, held.info)

    def __exit__(self, *exc_info) -> None:
        held = _HELD.get(self.path)
        if held is None:
            return
        held.depth -= 1
        if held.depth > 0:
            return
        del _HELD[self.path]
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()  # before the kernel lock goes, so that a waiter never takes a removed file
        os.close(held.fd)


def _write_info(fd: int, info: dict[str, Any]) -> None:
    data = json.dumps(info).encode()
    os.ftruncate(fd, 0)
    os.pwrite(fd, data, 0)
