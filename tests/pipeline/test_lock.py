"""The store's writer lock: a second writer is refused naming the holder, or queues with wait; a holder
killed with kill -9 leaves no stale lock; re-entrant in one process; readers only read the file."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from pipeline.errors import StoreError
from pipeline.lock import StoreLock, read_holder

HOLD = (
    "import sys, time\n"
    "from pipeline.lock import StoreLock\n"
    "with StoreLock(sys.argv[1], owner='shapeflow preprocess other') as lock:\n"
    "    lock.note(stage='preprocess')\n"
    "    print('held', flush=True)\n"
    "    time.sleep(120)\n"
)


@pytest.fixture
def holder(tmp_path):
    """A process that holds the lock of tmp_path/s.zarr; killed (by PID) at the end."""
    store_path = tmp_path / "s.zarr"
    process = subprocess.Popen([sys.executable, "-c", HOLD, str(store_path)], stdout=subprocess.PIPE, text=True)
    assert process.stdout.readline().strip() == "held"
    yield store_path, process
    process.kill()
    process.wait()


def test_a_second_writer_is_refused_naming_the_holder(holder):
    store_path, process = holder
    with pytest.raises(StoreError, match=f"shapeflow preprocess other \\(pid {process.pid} .*at stage preprocess"):
        with StoreLock(store_path):
            pass
    assert read_holder(store_path)["pid"] == process.pid  # what `status` shows; reading takes nothing


def test_kill_9_of_the_holder_frees_the_lock_and_a_waiter_takes_it(holder):
    store_path, process = holder
    waited: list[str] = []
    got = threading.Event()

    def wait_for_it():
        with StoreLock(store_path, owner="waiter", wait=True, on_wait=waited.append, poll_s=0.05):
            got.set()

    thread = threading.Thread(target=wait_for_it)
    thread.start()
    time.sleep(0.5)
    assert not got.is_set() and waited and "waiting" in waited[0]
    os.kill(process.pid, signal.SIGKILL)  # no cleanup at all: the kernel releases the lock
    process.wait()
    thread.join(timeout=10)
    assert got.is_set()
    assert read_holder(store_path) is None  # released and its file removed


def test_re_entrant_in_one_process_and_removed_at_the_end(tmp_path):
    store_path = tmp_path / "s.zarr"
    with StoreLock(store_path, owner="run") as outer:
        with StoreLock(store_path, owner="stage"):
            assert read_holder(store_path)["owner"] == "run"
        assert outer.path.exists() and read_holder(store_path)["pid"] == os.getpid()
    assert not outer.path.exists()


def test_a_store_path_that_is_a_file_or_a_read_only_folder_is_one_clear_error(tmp_path, monkeypatch):
    (tmp_path / "s.zarr").write_text("not a store")
    with pytest.raises(StoreError, match="is a file, not a Zarr store folder"):
        with StoreLock(tmp_path / "s.zarr"):
            pass
    read_only = tmp_path / "ro"
    read_only.mkdir()
    read_only.chmod(0o555)
    if os.access(read_only, os.W_OK):  # root writes anywhere: the file system says no in its stead

        def refuse(path, *args, **kwargs):
            raise PermissionError(13, "Permission denied", str(path))

        monkeypatch.setattr("pipeline.lock.os.open", refuse)
    try:
        with pytest.raises(StoreError, match="cannot write in .*ro: Permission denied"):
            with StoreLock(read_only / "s.zarr"):
                pass
    finally:
        read_only.chmod(0o755)
