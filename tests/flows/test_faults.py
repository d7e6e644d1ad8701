"""The fault test (issues 12, 20): `shapeflow run` killed with kill -9 at a seeded random point in each
stage (assets and report included), then run to the end, then run again.

After every kill: no process the command started is left (its own Prefect server, its Dask workers, the
items' child processes), no record is damaged (`verify`), no record finished before the run was redone.
At the end: every shape is processed or recorded failed, and a rerun does no work at all. The Prefect
server keeps its database under the data root, never in ~/.prefect. Tiny on purpose (4 files, one of
them corrupt; a training budget of a few seconds): about 3 minutes on 2 busy cores. The last kill comes in
the report stage; after each kill every file of the model, assets and report folders is read by its reader.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import time
from pathlib import Path

import pytest

from flows.registry import load_catalog, pipeline_stages
from pipeline import store
from pipeline.files import TMP_PREFIX
from pipeline.lock import read_holder
from pipeline.verify import verify_catalog
from tests.flows.catalogs import write_folder_catalog
from tests.flows.test_deployment import BIN

pytestmark = [pytest.mark.server, pytest.mark.slow]
SEED = 12
# The longest a kill waits after its stage starts (s): about the stage's length on this tiny catalog.
# The report stage is short (a second or two here): its kill comes early in it.
KILL_WITHIN = {"preprocess": 4.0, "train": 6.0, "canonicalize": 3.0, "correspond": 3.0, "assets": 4.0, "report": 0.8}
TRAIN = {
    "train": {
        "steps": 60,
        "val_every": 0,
        "val_fraction": 0.0,
        "checkpoint_every": 10,
        "batch_pairs": 2,
        "points_per_shape": 128,
    }
}
GROUPS = ("shapes", "canonical", "correspondence", "assets")


def _stat(pid: int) -> tuple[int, str, str] | None:
    """(parent pid, state, start time) of a process, from /proc; None when it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2 :].split()
    return int(fields[1]), fields[0], fields[19]


def descendants(root: int) -> set[tuple[int, str]]:
    """Every live process under `root` as (pid, start time), so that a reused PID is not mistaken."""
    children: dict[int, list[int]] = {}
    starts = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and (info := _stat(int(entry.name))) is not None and info[1] not in "ZX":
            children.setdefault(info[0], []).append(int(entry.name))
            starts[int(entry.name)] = info[2]
    found, todo = set(), [root]
    while todo:
        for child in children.get(todo.pop(), []):
            found.add((child, starts[child]))
            todo.append(child)
    return found


def still_alive(processes: set[tuple[int, str]], within_s: float = 20.0) -> set[tuple[int, str]]:
    deadline = time.monotonic() + within_s
    while True:
        alive = {(pid, start) for pid, start in processes if (s := _stat(pid)) and s[2] == start and s[1] not in "ZX"}
        if not alive or time.monotonic() > deadline:
            return alive
        time.sleep(0.2)


def finished_records(store_path: Path) -> dict[str, int]:
    """{group/record: inode} of every complete record (a recomputed record gets a new folder)."""
    return {
        f"{g}/{name}": (store_path / g / name).stat().st_ino
        for g in GROUPS
        for name in store.list_records(store_path, g)
    }


def unloadable(*folders: Path) -> list[str]:
    """Every file under `folders` (the model, assets and report folders) that its reader refuses, and why; a
    temporary (a write the kill cut short) is left for the next command to remove, so it is not read."""
    import matplotlib.image
    import numpy as np
    import pandas
    import torch
    import trimesh

    readers = {
        ".ply": lambda p: trimesh.load(p, force="mesh", process=False),
        ".glb": lambda p: trimesh.load(p, force="mesh", process=False),
        ".json": lambda p: json.loads(p.read_text()),
        ".png": matplotlib.image.imread,
        ".parquet": pandas.read_parquet,
        ".csv": pandas.read_csv,
        ".npz": lambda p: dict(np.load(p)),
        ".pt": lambda p: torch.load(p, map_location="cpu", weights_only=False),
        ".md": Path.read_text,
        ".html": lambda p: p.read_text().rstrip().endswith("</html>") or 1 / 0,
    }
    bad = []
    for path in sorted(p for folder in folders if folder.is_dir() for p in folder.rglob("*") if p.is_file()):
        if path.name.startswith(TMP_PREFIX):
            continue
        try:
            readers.get(path.suffix, Path.read_bytes)(path)
        except Exception as exc:  # noqa: BLE001 - whatever the reader raises: the file is not whole
            bad.append(f"{path}: {type(exc).__name__}: {exc}")
    return bad


def run_until(command, env, log: Path, store_path: Path, stage: str | None, delay: float):
    """Start the command; kill -9 it `delay` s into `stage` (or when that stage ends, if sooner); None: let it
    finish. Returns (return code, the stage it was killed in, every process it had started)."""
    with open(log, "ab") as out:
        process = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env)
    seen: set[tuple[int, str]] = set()
    started_at, killed_in = None, None
    deadline = time.monotonic() + 400
    while process.poll() is None and time.monotonic() < deadline:
        seen |= descendants(process.pid)
        at = (read_holder(store_path) or {}).get("stage")
        if at is None:  # not started yet, or its lock file caught being rewritten: look again
            time.sleep(0.05)
            continue
        order = pipeline_stages()
        if stage is not None and at in order and order.index(at) >= order.index(stage) and not started_at:
            started_at = time.monotonic()  # (a stage too short to be seen is killed at the next one's start)
        if started_at is not None and (at != stage or time.monotonic() - started_at >= delay):
            killed_in = at
            os.kill(process.pid, signal.SIGKILL)
            break
        time.sleep(0.05)
    code = process.wait(timeout=60)
    return code, killed_in, seen


def test_kill_9_at_random_points_in_each_stage_then_rerun(tmp_path):
    catalog_file, folder = write_folder_catalog(
        tmp_path,
        3,
        train=TRAIN,
        correspond={"n_templates": 1, "sms_pairs": 4, "sms_points": 256},
        assets={"top_k": 1, "formats": ["ply"], "quality_samples": 500, "remesh_edge": 0.05},
    )
    (folder / "corrupt.obj").write_bytes(b"\x00\xff not a mesh \x13" * 40)
    catalog = load_catalog(catalog_file, "chairs")
    home = tmp_path / "home"
    env = {k: v for k, v in os.environ.items() if k not in ("PREFECT_API_URL", "PREFECT_HOME")} | {"HOME": str(home)}
    command = [str(BIN / "shapeflow"), "run", "chairs", "--catalog-file", str(catalog_file), "--workers", "1"]
    command += ["--no-progress", "--summary-json", str(tmp_path / "summary.json")]
    rng = random.Random(SEED)
    log = tmp_path / "runs.log"
    figures, most = [], 0
    for stage, within in KILL_WITHIN.items():
        before = finished_records(catalog.store_path) if catalog.store_path.is_dir() else {}
        started = time.monotonic()
        code, killed_in, seen = run_until(command, env, log, catalog.store_path, stage, rng.uniform(0.2, within))
        assert code == -signal.SIGKILL, f"the run ended ({code}) before its kill in {stage}: {log.read_text()[-3000:]}"
        left = still_alive(seen)
        assert not left, f"left behind by the run killed in {killed_in}: {left}"
        assert seen  # its own Prefect server at least (Dask starts with a stage's first chunk)
        found = verify_catalog(catalog)
        assert found.ok, found.damaged
        layout = catalog.layout
        assert not unloadable(layout.models, layout.assets, layout.reports), f"after the kill in {killed_in}"
        after = finished_records(catalog.store_path)
        assert {r: after.get(r) for r in before} == before, "a record finished before the run was redone"
        figures.append(
            f"{stage}: killed in {killed_in} after {time.monotonic() - started:.0f} s, "
            f"{len(after)} records, {len(seen)} processes gone"
        )
        most = max(most, len(seen))

    assert most >= 3  # some kill hit a run with its server, its Dask workers and their items' processes
    before = finished_records(catalog.store_path)
    code, _, seen = run_until(command, env, log, catalog.store_path, None, 0)
    assert code == 0, log.read_text()[-3000:]
    assert not still_alive(seen)
    after = finished_records(catalog.store_path)
    assert {r: after.get(r) for r in before} == before
    summaries = json.loads((tmp_path / "summary.json").read_text())["summaries"]
    chairs = {"chair0", "chair1", "chair2"}
    preprocess = store.read_manifest(catalog.store_path, "preprocess")
    assert set(preprocess["ready"]) == chairs and preprocess["failed"] == ["corrupt"]  # processed or failed
    for stage in ("canonicalize", "correspond"):
        assert set(store.read_manifest(catalog.store_path, stage)["ready"]) == chairs, stage
    assert len(store.read_manifest(catalog.store_path, "assets")["ready"]) == len(chairs)
    assert summaries["report"]["report"] and verify_catalog(catalog).ok

    code, _, _ = run_until(command, env, log, catalog.store_path, None, 0)
    rerun = json.loads((tmp_path / "summary.json").read_text())
    assert code == 0 and not any(rerun["did_work"].values()), rerun["did_work"]  # no finished work redone
    assert finished_records(catalog.store_path) == after
    assert not list((tmp_path / "data").rglob(f"{TMP_PREFIX}*"))  # nothing half-written left anywhere
    assert (catalog.layout.prefect_home / "prefect.db").is_file()  # the server's database: under the data root
    assert not (home / ".prefect" / "prefect.db").exists()
    print("\n".join(figures))
