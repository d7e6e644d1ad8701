"""Per-item bounds: one item of any stage gets so much time and memory, and past them it fails alone.

`run_bounded(fn, limits)` runs `fn()` in a forked child process (it shares what the chunk prepared, the
loaded model for instance, copy-on-write): the child's address space is capped (`RLIMIT_AS`, on top of
what the worker already uses) and it is killed when its time is up; either way the item's failure says
which bound it passed, and the worker (and the run) go on. A crash in native code kills the child only.
The child dies with its parent (`pipeline.lifeline`), so a killed worker leaves no item running.
Bounds are the catalog's `limits:` section (`ItemLimits`); `isolate: false` runs items in-process, and so
does a worker that holds a CUDA context (CUDA does not survive a fork), unbounded.
"""

from __future__ import annotations

import os
import pickle
import resource
import select
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

from pipeline.errors import ConfigError, ShapeFlowError, StoreError
from pipeline.lifeline import die_with_parent

T = TypeVar("T")
GB = 1 << 30


@dataclass(frozen=True)
class ItemLimits:
    """The catalog's `limits:` section: what one item of a stage (a shape, an asset) may use."""

    max_seconds: float | None = 600.0
    """Wall-clock seconds one item may take (a batch of n items: n times this); null: no time bound."""
    max_memory_gb: float | None = None
    """Memory (address space) one item may add to its worker's, in GB; null: half of this machine's memory."""
    isolate: bool = True
    """Run each item in a child process, under the bounds; false: in the worker itself, unbounded."""

    def __post_init__(self) -> None:
        for name in ("max_seconds", "max_memory_gb"):
            value = getattr(self, name)
            if value is not None and value <= 0:
                raise ConfigError(f"{name} must be positive or null, got {value}")

    def memory_bytes(self) -> int:
        if self.max_memory_gb is not None:
            return int(self.max_memory_gb * GB)
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") // 2


DEFAULT_LIMITS = ItemLimits()


class ItemFailed(ShapeFlowError):
    """An item that failed in its child process (the reason as one line), or passed a bound."""

    def __init__(self, reason: str, retry: bool = False):
        self.retry = retry
        super().__init__(reason)


def failure_reason(exc: BaseException) -> str:
    """One line for a failure record: our errors speak for themselves, others get their type."""
    return str(exc) if isinstance(exc, ShapeFlowError) else f"{type(exc).__name__}: {exc}"


def retried(exc: BaseException) -> bool:
    """Whether a failure should be retried by the next run: its cause was an input record (damaged or
    missing), which the stage that owns it recomputes first."""
    return isinstance(exc, StoreError) or getattr(exc, "retry", False)


def _address_space() -> int:
    try:
        with open("/proc/self/statm") as handle:
            return int(handle.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def _child(fn: Callable[[], Any], write_fd: int, parent: int, memory: int) -> None:
    """In the forked child: bounds on, run, send back ("ok", result) or ("error", reason, retry); exit."""
    status = 1
    try:
        die_with_parent(parent)
        if "torch" in sys.modules:  # torch's thread pool does not survive a fork: one thread in the child
            sys.modules["torch"].set_num_threads(1)
        base = _address_space()
        if base:
            _, hard = resource.getrlimit(resource.RLIMIT_AS)
            cap = base + memory if hard == resource.RLIM_INFINITY else min(base + memory, hard)
            resource.setrlimit(resource.RLIMIT_AS, (cap, hard))
        try:
            data = pickle.dumps(("ok", fn()))
        except MemoryError as exc:
            reason = f"passed the memory bound of {memory / GB:.1f} GB per item ({exc or 'MemoryError'})"
            data = pickle.dumps(("error", reason, False))
        except BaseException as exc:  # noqa: BLE001 - everything goes back to the parent as a reason
            data = pickle.dumps(("error", failure_reason(exc), retried(exc)))
        with os.fdopen(write_fd, "wb") as pipe:
            pipe.write(data)
        status = 0
    finally:
        os._exit(status)


def _read_all(fd: int, deadline: float | None) -> tuple[bytes, bool]:
    """Everything the child writes until it closes the pipe; (data, True) when time ran out first."""
    parts, poller = [], select.poll()  # poll, not select: a worker may hold more than 1024 descriptors
    poller.register(fd, select.POLLIN | select.POLLHUP)
    while True:
        timeout = None if deadline is None else max(0, int((deadline - time.monotonic()) * 1000))
        if not poller.poll(timeout):
            return b"".join(parts), True
        block = os.read(fd, 1 << 20)
        if not block:
            return b"".join(parts), False
        parts.append(block)


def _cuda_in_use() -> bool:
    torch = sys.modules.get("torch")
    return torch is not None and torch.cuda.is_initialized()


def run_bounded(fn: Callable[[], T], limits: ItemLimits, scale: int = 1) -> T:
    """`fn()` under the bounds (the time of `scale` items); its result (picklable), or ItemFailed with why."""
    if not limits.isolate or _cuda_in_use():
        return fn()
    seconds = limits.max_seconds * scale if limits.max_seconds is not None else None
    memory = limits.memory_bytes()  # a batch over it is redone item by item, each under it
    read_fd, write_fd = os.pipe()
    parent = os.getpid()
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    pid = os.fork()
    if pid == 0:
        os.close(read_fd)
        _child(fn, write_fd, parent, memory)
    os.close(write_fd)
    try:
        data, late = _read_all(read_fd, None if seconds is None else time.monotonic() + seconds)
    finally:
        os.close(read_fd)
    if late:
        os.kill(pid, signal.SIGKILL)
    _, status = os.waitpid(pid, 0)
    if late:
        raise ItemFailed(f"passed the time bound of {seconds:.0f} s per item (stopped)")
    if os.WIFSIGNALED(status):
        name = signal.Signals(os.WTERMSIG(status)).name
        raise ItemFailed(
            f"its process died with {name} (a crash in native code, or the memory bound of "
            f"{memory / GB:.1f} GB per item)"
        )
    try:
        payload = pickle.loads(data)
    except Exception:  # noqa: BLE001 - a child that died before it could answer
        raise ItemFailed(f"its process exited with code {os.waitstatus_to_exitcode(status)} and no result") from None
    if payload[0] == "ok":
        return payload[1]
    raise ItemFailed(payload[1], payload[2])
