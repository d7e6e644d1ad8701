"""A Prefect server of our own on loopback: started in its own process group, health-checked, stopped by PID.

It dies with the command that started it, also when that is killed with kill -9 (the kernel's parent-death
signal, set by `pipeline.lifeline` before it becomes the server), and keeps its database in the PREFECT_HOME
it is given (the catalog's, under the data root), never in the user's ~/.prefect.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

from flows.environment import apply_quiet_env
from pipeline.errors import ShapeFlowError


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _prefect_executable() -> str:
    beside = Path(sys.executable).with_name("prefect")
    found = str(beside) if beside.exists() else shutil.which("prefect")
    if not found:
        raise ShapeFlowError("the `prefect` command is not installed in this environment")
    return found


def wait_healthy(api_url: str, timeout_s: float, process: subprocess.Popen | None = None) -> None:
    """Poll GET {api_url}/health until it answers 200; raise if the process dies or time runs out."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process is not None and process.poll() is not None:
            raise ShapeFlowError(f"the Prefect server exited with code {process.returncode} while starting")
        try:
            with urllib.request.urlopen(f"{api_url}/health", timeout=2) as response:
                if response.status == 200:
                    return
        except OSError:
            pass
        time.sleep(0.5)
    raise ShapeFlowError(f"the Prefect server at {api_url} did not become healthy within {timeout_s:.0f} s")


def stop_process(process: subprocess.Popen, timeout_s: float = 20.0) -> None:
    """SIGTERM the process group we started (by its PID), then SIGKILL if it does not go."""
    if process.poll() is not None:
        return
    with contextlib.suppress(ProcessLookupError):
        os.killpg(process.pid, signal.SIGTERM)
    try:
        process.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
        process.wait(timeout=10)


def start_prefect_server(
    port: int | None = None, log_path: Path | None = None, timeout_s: float = 120.0, home: Path | None = None
) -> tuple[subprocess.Popen, str]:
    """Start `prefect server start` on 127.0.0.1 in its own process group, with its database in `home`
    (PREFECT_HOME; default: the inherited one); returns (process, api_url)."""
    apply_quiet_env()
    port = port or _free_port()
    api_url = f"http://127.0.0.1:{port}/api"
    env = {**os.environ, "PREFECT_API_URL": api_url}
    if home is not None:
        Path(home).mkdir(parents=True, exist_ok=True)
        env["PREFECT_HOME"] = str(home)
    default_log = Path(home) / "server.log" if home else Path(tempfile.gettempdir()) / f"shapeflow-prefect-{port}.log"
    log = open(log_path or default_log, "ab")  # noqa: SIM115 - handed to the child, closed with it
    process = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "pipeline.lifeline",
            str(os.getpid()),  # dies with this process
            _prefect_executable(),
            "server",
            "start",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--analytics-off",
            "--no-ui",
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        env=env,
        start_new_session=True,
    )
    log.close()
    try:
        wait_healthy(api_url, timeout_s, process)
    except BaseException:
        stop_process(process)
        raise
    return process, api_url
