"""Per-item bounds (issue 12, case 4): an item past its time or memory bound, or one whose native code
crashes, fails alone with the reason; the other items of the chunk and the worker go on."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

from flows.registry import load_catalog
from pipeline import store
from pipeline.errors import ConfigError, StoreError
from pipeline.stages import preprocess
from pipeline.stages.base import Item, ItemStage, process_items
from pipeline.stages.limits import ItemFailed, ItemLimits, run_bounded

TIGHT = ItemLimits(max_seconds=2.0, max_memory_gb=0.5)


def _work(item: Item, state) -> dict:
    if item.id == "slow":
        time.sleep(60)
    elif item.id == "greedy":
        np.ones(2 << 30, dtype=np.uint8)  # 2 GB, over the bound of 0.5 GB
    elif item.id == "killed":
        os.kill(os.getpid(), signal.SIGKILL)  # what the kernel's OOM killer, or a native crash, does
    elif item.id == "input":
        raise StoreError("damaged record shapes/x: gone")
    return {"pid": os.getpid()}


STAGE = ItemStage(name="toy", group=None, prepare=lambda ctx: ctx, run=_work)


def test_each_bound_fails_its_item_alone_and_the_chunk_goes_on():
    items = [Item(name, "k") for name in ("ok1", "slow", "greedy", "killed", "input", "ok2")]
    started = time.monotonic()
    outcomes = {o.id: o for o in process_items(STAGE, items, None, TIGHT)}
    assert time.monotonic() - started < 30  # the sleeper was stopped at its bound, not waited for
    assert outcomes["ok1"].ok and outcomes["ok2"].ok and outcomes["ok1"].info["pid"] != os.getpid()
    assert "time bound of 2 s" in outcomes["slow"].reason
    assert "memory bound of 0.5 GB" in outcomes["greedy"].reason
    assert "died with SIGKILL" in outcomes["killed"].reason
    assert outcomes["input"].retry and not outcomes["slow"].retry  # an input's fault is retried next run


def test_results_come_back_and_isolate_false_runs_in_process(monkeypatch):
    assert run_bounded(lambda: {"x": [1, 2]}, TIGHT) == {"x": [1, 2]}
    assert run_bounded(os.getpid, ItemLimits(isolate=False)) == os.getpid()
    monkeypatch.setattr("pipeline.stages.limits._cuda_in_use", lambda: True)  # a CUDA context: no fork
    assert run_bounded(os.getpid, TIGHT) == os.getpid()
    monkeypatch.undo()
    with pytest.raises(ItemFailed, match="ValueError: no"):
        run_bounded(lambda: (_ for _ in ()).throw(ValueError("no")), TIGHT)
    with pytest.raises(ConfigError, match="max_seconds must be positive"):
        ItemLimits(max_seconds=0)


def test_a_single_polygon_of_100000_vertices_fails_as_it_is_read(tmp_path):
    """Case 4: such a polygon kept the winding-number repair busy for over 10 minutes; bounded, it failed on
    the time bound (issue 12); refused as it is read, it fails at once, naming the line (issue 20)."""
    folder = tmp_path / "data" / "01_raw" / "hostile"
    folder.mkdir(parents=True)
    angle = np.linspace(0, 2 * np.pi, 100_000, endpoint=False)
    ring = np.stack([np.cos(angle), np.sin(angle), 0.1 * np.sin(7 * angle)], axis=1)
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in ring] + ["f " + " ".join(map(str, range(1, 100_001)))]
    (folder / "polygon.obj").write_text("\n".join(lines) + "\n")
    (folder / "tetra.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n")
    (tmp_path / "data_catalog.yaml").write_text(
        "data_root: data\ncatalogs:\n  hostile:\n    source: {kind: directory, path: 01_raw/hostile}\n"
        "    preprocess: {n_surface: 256, n_occupancy: 512, min_faces: 4}\n    limits: {max_seconds: 5}\n"
    )
    catalog = load_catalog(tmp_path / "data_catalog.yaml", "hostile")
    store.init_store(catalog.store_path)
    started = time.monotonic()
    run, _ = preprocess.run_in_memory(catalog, limits=catalog.config("limits"))
    assert time.monotonic() - started < 60
    assert run.ready == ["tetra"]
    (failure,) = run.failures
    assert failure.shape_id == "polygon" and "line 100001: a polygon of 100000 vertices" in failure.reason
