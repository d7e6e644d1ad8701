"""SIGTERM during a Dask stage (issue 20, finding 5): one clean line, no traceback (there were two Dask
CommClosedError tracebacks before "interrupted; ..."), exit 130, every process it started gone."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from pipeline.lock import read_holder
from tests.flows.catalogs import write_folder_catalog
from tests.flows.test_disk_full import ROOT
from tests.flows.test_faults import TRAIN, descendants, still_alive

pytestmark = [pytest.mark.server, pytest.mark.slow]


def test_sigterm_in_a_dask_stage_is_one_clean_line(tmp_path):
    catalog_file, _ = write_folder_catalog(tmp_path, 3, train=TRAIN)
    env = {k: v for k, v in os.environ.items() if k not in ("PREFECT_API_URL", "PREFECT_HOME")}
    command = [sys.executable, "-m", "flows.cli", "run", "chairs", "--catalog-file", str(catalog_file)]
    command += ["--workers", "1", "--no-progress"]
    err = tmp_path / "stderr.txt"
    with open(err, "wb") as out:
        process = subprocess.Popen(command, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=out)
    store_path = tmp_path / "data" / "02_store" / "chairs.zarr"
    seen: set = set()
    try:
        deadline = time.monotonic() + 300
        # until the preprocess stage has its Dask cluster (its dashboard line) and a worker busy
        while process.poll() is None and time.monotonic() < deadline:
            seen |= descendants(process.pid)
            holder = read_holder(store_path) or {}
            if holder.get("stage") == "preprocess" and "Dask dashboard" in err.read_text() and len(seen) >= 3:
                break
            time.sleep(0.1)
        assert process.poll() is None, err.read_text()[-3000:]
        os.kill(process.pid, signal.SIGTERM)
        code = process.wait(timeout=120)
    finally:
        process.kill()
        process.wait()
    text = err.read_text()
    assert code == 130, text[-3000:]
    assert text.rstrip().endswith("shapeflow run: interrupted; rerun the same command to resume"), text[-3000:]
    assert "Traceback" not in text and "CommClosedError" not in text, text[:4000]
    assert not still_alive(seen)
