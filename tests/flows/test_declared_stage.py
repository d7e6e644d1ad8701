"""A new per-shape stage is its module, one declaration line and its test (issue 21): this file is all three.

`smooth` (its pure function, its config and its record group, here) is declared after `preprocess` for the
test's duration; nothing else in the project names it. It is then a step of `shapeflow run` (killed with
kill -9 midway in a process of its own, then run to the end), a row of `status`, a catalog section validated
on load, a command of its own, and a store group that `verify` checks and `verify --repair` hands back to it.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from flows.registry import load_catalog
from pipeline import store
from pipeline.errors import ConfigError
from pipeline.lock import read_holder
from pipeline.stages.per_shape import per_shape
from pipeline.stages.registry import declared
from pipeline.verify import verify_catalog
from tests.conftest import write_tiny_catalog
from tests.flows.test_cli_integrity import main

pytestmark = [pytest.mark.server]
ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class SmoothConfig:
    """The catalog's `smooth:` section."""

    iterations: int = 1
    pause_s: float = 0.0  # a slow stage, so that a kill lands in it

    def __post_init__(self) -> None:
        if self.iterations < 1:
            raise ConfigError(f"iterations must be >= 1, got {self.iterations}")


def smooth_vertices(arrays, cfg: SmoothConfig) -> dict[str, np.ndarray]:
    """The pure function: each vertex moved halfway to the mean of its neighbours, `iterations` times."""
    vertices, faces = np.asarray(arrays["vertices"], np.float64), np.asarray(arrays["faces"])
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    edges = np.concatenate([edges, edges[:, ::-1]])
    degree = np.bincount(edges[:, 0], minlength=len(vertices))[:, None].clip(min=1)
    for _ in range(cfg.iterations):
        neighbours = np.zeros_like(vertices)
        np.add.at(neighbours, edges[:, 0], vertices[edges[:, 1]])
        vertices = 0.5 * vertices + 0.5 * neighbours / degree
    time.sleep(cfg.pause_s)
    return {"vertices": vertices.astype(np.float32)}


SMOOTH = per_shape("smooth", smooth_vertices, SmoothConfig, "smoothed", ("vertices", "faces"), chunk_size=1)
AFTER = "preprocess"  # its place in `shapeflow run`

# A `shapeflow` process with the stage declared (the test's module imported, as the Dask workers do).
COMMAND = (
    "import sys\n"
    "from pipeline.stages.registry import declare\n"
    "from tests.flows.test_declared_stage import AFTER, SMOOTH\n"
    "declare(SMOOTH, AFTER)\n"
    "from flows.cli import main\n"
    "sys.exit(main(sys.argv[1:]))\n"
)


@pytest.fixture
def smooth_declared():
    with declared(SMOOTH, AFTER):
        yield SMOOTH


def _records(store_path: Path) -> list[str]:
    return sorted(store.list_records(store_path, "smoothed")) if (store_path / "smoothed").is_dir() else []


def _run_killed_in_smooth(argv: list[str], store_path: Path, log: Path) -> int:
    """`shapeflow ARGV` in a process of its own, killed with -9 once `smooth` has written a record. It runs on
    a Prefect server of its own (the one a command starts when none is set), which dies with it: the catalog's
    concurrency slot it held there is no one else's."""
    env = {k: v for k, v in os.environ.items() if k not in ("PREFECT_API_URL", "PREFECT_HOME")}
    with open(log, "wb") as out:
        process = subprocess.Popen(
            [sys.executable, "-c", COMMAND, *argv], cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT
        )
    deadline = time.monotonic() + 300
    while process.poll() is None and time.monotonic() < deadline:
        at = (read_holder(store_path) or {}).get("stage")
        if at == "smooth" and _records(store_path):
            os.kill(process.pid, signal.SIGKILL)
            break
        time.sleep(0.05)
    return process.wait(timeout=60)


def test_a_declared_stage_runs_resumes_shows_and_is_repaired(
    smooth_declared, tmp_path, prefect_server, capsys, monkeypatch
):
    monkeypatch.setenv("SHAPEFLOW_PROGRESS_EVERY_S", "0")  # a progress line at every chunk
    catalog_file = write_tiny_catalog(tmp_path, count=3, smooth={"iterations": 2, "pause_s": 1.0})
    catalog = load_catalog(catalog_file, "tiny")
    assert catalog.config("smooth") == SmoothConfig(2, 1.0)  # its section, validated on load
    args = ["--catalog-file", str(catalog_file), "--workers", "1", "--no-progress"]
    run = ["run", "tiny", "--stages", "preprocess,smooth", *args]

    # `run`, killed with -9 in the stage once it has written a record; the rerun does the rest only
    code = _run_killed_in_smooth(run, catalog.store_path, tmp_path / "killed.log")
    assert code == -signal.SIGKILL, (tmp_path / "killed.log").read_text()[-3000:]
    done_before = _records(catalog.store_path)
    assert 1 <= len(done_before) < 3
    out = tmp_path / "run.json"
    code, printed, err = main([*run, "--summary-json", str(out)], capsys)
    assert code == 0, err
    summary = json.loads(out.read_text())["summaries"]["smooth"]
    assert summary["skipped"] == len(done_before) and summary["processed"] == 3 - len(done_before)
    assert "smooth tiny: 3 items" in printed  # its report line (the generic one)
    # stderr not a terminal (--no-progress): each stage's start, progress and end as lines, in order
    lines = [line for line in err.splitlines() if line.startswith("shapeflow run tiny: ")]
    todo = 3 - len(done_before)
    expected = [
        "preprocess started",
        "preprocess (survey): 0 of 3 shapes to do",
        "preprocess (shapes): 0 of 3 shapes to do",
        "preprocess finished in ",
        "smooth started",
        f"smooth (smoothed): {todo} of 3 shapes to do",
        *(f"smooth (smoothed): {k}/{todo} done, 0 failed, " for k in range(1, todo)),
        f"smooth (smoothed): {todo}/{todo} done, 0 failed in ",
        "smooth finished in ",
    ]
    found = [line.removeprefix("shapeflow run tiny: ") for line in lines]
    assert len(found) == len(expected) and all(map(str.startswith, found, expected)), err
    assert " s: preprocess tiny: 3 shapes listed, 0 processed, 3 unchanged, 0 failed" in found[3]  # its summary
    assert f"s: smooth tiny: 3 items, {todo} computed, {3 - todo} up to date, 0 failed" in found[-1]
    assert all(" shapes/s, about " in line and line.endswith(" left") for line in found[6:-2])  # rate, time left
    assert _records(catalog.store_path) == sorted(store.list_records(catalog.store_path, "shapes"))
    sid = done_before[0]
    shape, _ = store.read_record(catalog.store_path, "shapes", sid, ["vertices", "faces"])
    smoothed, attrs = store.read_record(catalog.store_path, "smoothed", sid, ["vertices"])
    np.testing.assert_allclose(smoothed["vertices"], smooth_vertices(shape, SmoothConfig(2))["vertices"])
    assert verify_catalog(catalog).ok and verify_catalog(catalog).checked["smoothed"] == 3

    # `status`: a row of its own
    code, printed, _ = main(["status", "tiny", "--catalog-file", str(catalog_file), "--json"], capsys)
    rows = {row["stage"]: row for row in json.loads(printed)[0]["stages"]}
    assert list(rows) == ["preprocess", "smooth", "train", "canonicalize", "correspond", "assets", "report"]
    assert rows["smooth"]["state"] == "done" and rows["smooth"]["ready"] == 3
    assert rows["preprocess"]["state"] == "done" and rows["preprocess"]["ready"] == 3
    for stage in ("train", "canonicalize", "correspond", "assets", "report"):  # the run skipped them
        assert rows[stage]["state"] == "not run" and rows[stage]["ready"] == 0, rows[stage]

    # `verify --repair`: a damaged record is removed and handed back to its stage, which recomputes it
    chunk = next(p for p in (catalog.store_path / "smoothed" / sid / "vertices").rglob("*") if p.is_file())
    data = chunk.read_bytes()
    chunk.write_bytes(bytes([data[0] ^ 0xFF]) + data[1:])
    found = verify_catalog(catalog)
    assert list(found.damaged) == [f"smoothed/{sid}"]
    code, printed, _ = main(["verify", "tiny", "--catalog-file", str(catalog_file), "--repair"], capsys)
    assert code == 0 and "the next `shapeflow smooth tiny` recomputes it" in printed
    (failure,) = store.list_failures(catalog.store_path, "smooth")
    assert failure.shape_id == sid and failure.retry
    code, printed, err = main(["smooth", "tiny", *args], capsys)  # its own command
    assert code == 0 and "1 computed, 2 up to date, 0 failed" in printed, err
    assert verify_catalog(catalog).ok and not store.list_failures(catalog.store_path)


def test_a_declared_stage_is_known_only_while_declared(tmp_path):
    catalog_file = write_tiny_catalog(tmp_path, smooth={"iterations": 1})
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['smooth'\]"):
        load_catalog(catalog_file, "tiny")
    with declared(SMOOTH, AFTER):
        assert "smoothed" in store.stage_groups()
        with pytest.raises(ConfigError, match="iterations must be >= 1"):
            load_catalog(write_tiny_catalog(tmp_path, smooth={"iterations": 0}), "tiny")
    assert "smoothed" not in store.stage_groups()
