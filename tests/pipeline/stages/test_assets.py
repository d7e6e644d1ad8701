"""The assets stage: templates deformed into targets, annotated; keys that make top_k incremental; one
corrupt shape fails its own assets alone."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pytest

from pipeline import store
from pipeline.assets import read_asset_glb, read_asset_ply, read_library_index
from pipeline.errors import ConfigError
from pipeline.records import ModelManifest
from pipeline.stages import assets
from pipeline.stages.base import run_items, todo_items
from pipeline.stages.correspond import load_canonical_shape

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def test_config_refuses_unknown_formats():
    with pytest.raises(ConfigError, match="obj"):
        assets.AssetsConfig(formats=("ply", "obj"))


def test_build_asset_in_memory(tiny_space):
    from flows.registry import load_catalog
    from shapeflow_model import load_model

    catalog = load_catalog(tiny_space / "data_catalog.yaml", "tiny")
    model = ModelManifest.current(catalog.store_path, "tiny")
    net, _, _ = load_model(model.checkpoint)
    template, target = (load_canonical_shape(catalog.store_path, s) for s in ("chair_0000", "chair_0001"))
    asset = assets.build_asset(net, model.latents(), "chair_0000", template, "chair_0001", target, 500)
    assert asset.mesh.vertices.shape == template.vertices.shape and (asset.mesh.faces == template.faces).all()
    assert asset.mesh.target_vertex.max() < len(target.vertices) and np.isfinite(asset.quality["chamfer_l1"])
    assert set(np.unique(asset.mesh.labels)) <= set(np.unique(target.vertex_labels))


def test_raising_top_k_builds_only_the_new_assets(copy_space):
    catalog = copy_space
    model = ModelManifest.current(catalog.store_path, "tiny")
    items, context = assets.plan(catalog, model)
    run = run_items(assets.PAIRS, catalog.store_path, items, context)
    assert len(run.ready) == 4 * 2 and not run.failures
    row = run.records[run.ready[0]]["row"]
    ply = read_asset_ply(catalog.layout.assets / row["file_ply"])  # relative to the library folder
    assert ply["vertices"].shape[0] == row["n_vertices"] and not row["file_glb"]
    cfg = dataclasses.replace(catalog.config("assets"), top_k=3)
    wider = dataclasses.replace(catalog, settings={**catalog.settings, "assets": cfg})
    more, _ = assets.plan(wider, model)
    todo = todo_items(assets.PAIRS, catalog.store_path, more)
    assert len(more) == 4 * 3 and len(todo) == 4 and not {item.id for item in todo} & set(run.ready)


def test_one_corrupt_shape_fails_its_assets_alone(copy_space):
    # the simplified template mesh, whose canonical coordinates are the record's (a remeshed one's are solved)
    cfg = dataclasses.replace(copy_space.config("assets"), template_mesh="simplified")
    catalog = dataclasses.replace(copy_space, settings={**copy_space.settings, "assets": cfg})
    model = ModelManifest.current(catalog.store_path, "tiny")
    items, context = assets.plan(catalog, model)
    bad = "chair_0003"
    arrays, attrs = store.read_record(catalog.store_path, "canonical", bad)
    arrays["vertices_canonical"][:] = np.inf
    store.write_record(catalog.store_path, "canonical", bad, arrays, attrs)
    run = run_items(assets.PAIRS, catalog.store_path, items, context)
    involved = {item.id for item in items if bad in item.data}
    assert involved and set(run.ready) == {item.id for item in items} - involved
    assert {f.shape_id for f in run.failures} == involved
    assert all("non-finite" in f.reason for f in run.failures)
    summary = assets.finish(catalog, run, 0.0)
    assert summary["processed"] == len(items) - len(involved) and len(summary["failed"]) == len(involved)


def test_files_name_their_frame_and_labels_and_the_library_moves_whole(copy_space, tmp_path):
    catalog = copy_space
    model = ModelManifest.current(catalog.store_path, "tiny")
    cfg = dataclasses.replace(catalog.config("assets"), top_k=1, formats=("ply", "glb"), frame="original")
    catalog = dataclasses.replace(catalog, settings={**catalog.settings, "assets": cfg})
    items, context = assets.plan(catalog, model)
    assets.finish(catalog, run_items(assets.PAIRS, catalog.store_path, items, context), 0.0)
    moved = shutil.move(catalog.layout.assets, tmp_path / "elsewhere")
    rows = read_library_index(f"{moved}/library.parquet", resolve=True)
    assert len(rows) == 4 and all(not r["file_ply"].startswith(str(catalog.layout.assets)) for r in rows)
    row = rows[0]
    ply, glb = read_asset_ply(row["file_ply"]), read_asset_glb(row["file_glb"])
    stored, attrs = store.read_record(catalog.store_path, "assets", row["asset_id"])
    meta = ply["metadata"]
    assert meta == glb["metadata"] and meta["frame"] == "target original" and meta["target"] == row["target"]
    assert meta["label_names"] == list(catalog.label_names) and attrs["label_names"] == meta["label_names"]
    # the file is in the target's original frame; its to_normalised matrix takes it back to the store's frame
    to_original = np.asarray(attrs["frame"]["to_original"])
    np.testing.assert_allclose(
        ply["vertices"], stored["vertices"] @ to_original[:3, :3].T + to_original[:3, 3], atol=1e-5
    )
    back = np.asarray(meta["to_normalised"])
    np.testing.assert_allclose(ply["vertices"] @ back[:3, :3].T + back[:3, 3], stored["vertices"], atol=1e-5)
    np.testing.assert_array_equal(ply["label"], stored["labels"])


def test_full_resolution_assets_move_the_template_input_mesh(copy_space):
    catalog = copy_space
    model = ModelManifest.current(catalog.store_path, "tiny")
    items, context = assets.plan(catalog, model)
    run = run_items(assets.PAIRS, catalog.store_path, items[:1], context)
    row = run.records[run.ready[0]]["row"]
    template, target = (
        store.read_record(catalog.store_path, "shapes", sid, ["original_vertices", "original_faces"])[0]
        for sid in (row["template"], row["target"])
    )
    ply = read_asset_ply(catalog.layout.assets / row["file_full_ply"])
    assert ply["vertices"].shape == template["original_vertices"].shape  # one entry per input vertex
    np.testing.assert_array_equal(ply["faces"], template["original_faces"])
    assert ply["metadata"]["resolution"] == "full" and ply["target_vertex"].max() < len(target["original_vertices"])
    maps, _ = store.read_record(catalog.store_path, "assets", run.ready[0], ["original_target_vertex"])
    np.testing.assert_array_equal(maps["original_target_vertex"], ply["target_vertex"])


def _library(catalog, **changes):
    """(catalog with its `assets:` section changed, its plan, the stage run over it, the summary of finish)."""
    model = ModelManifest.current(catalog.store_path, "tiny")
    cfg = dataclasses.replace(catalog.config("assets"), **changes)
    catalog = dataclasses.replace(catalog, settings={**catalog.settings, "assets": cfg})
    items, context = assets.plan(catalog, model)
    run = run_items(assets.PAIRS, catalog.store_path, items, context)
    return catalog, items, run, assets.finish(catalog, run, 0.0)


def _asset_files(catalog) -> dict[str, bytes]:
    folder = catalog.layout.assets
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_deleted_or_altered_asset_file_is_damage_named_by_verify_and_rebuilt_by_the_next_run(copy_space):
    """Issue 20, finding 3: a deleted A__to__T.ply was "up to date" on every rerun and verify said nothing."""
    from pipeline.verify import verify_catalog

    catalog, items, _, _ = _library(copy_space, formats=("ply", "glb"))
    reference = _asset_files(catalog)
    first, second = items[0], items[1]
    deleted = catalog.layout.asset_file(first.data[1], first.id, "ply")
    altered = catalog.layout.asset_file(second.data[1], second.id, "glb")
    deleted.unlink()
    data = bytearray(altered.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size, other bytes
    altered.write_bytes(bytes(data))

    found = verify_catalog(catalog)
    assert found.damaged == {
        f"assets/{first.id}": f"{deleted}: file missing",
        f"assets/{second.id}": f"{altered}: checksum mismatch (the file's bytes changed)",
    }
    _, _, run, summary = _library(catalog)
    assert sorted(o.id for o in run.outcomes) == sorted([first.id, second.id]) and summary["processed"] == 2
    named = [
        f"assets {first.id}: {deleted}: file missing",
        f"assets {second.id}: {altered}: checksum mismatch (the file's bytes changed)",
    ]
    assert len(summary["damaged"]) == 2
    assert all(any(line.startswith(n) for line in summary["damaged"]) for n in named)
    assert _asset_files(catalog) == reference  # rebuilt byte for byte
    assert verify_catalog(catalog).ok


def test_the_index_never_lists_a_file_that_is_not_there(copy_space):
    catalog, items, run, _ = _library(copy_space)
    assert len(read_library_index(catalog.layout.library_index)) == len(items)
    # The asset's file goes, and its rebuild fails (its target's canonical record now holds inf, same key).
    bad = items[0]
    catalog.layout.asset_file(bad.data[1], bad.id, "ply").unlink()
    arrays, attrs = store.read_record(catalog.store_path, "canonical", bad.data[1])
    arrays["vertices_canonical"][:] = np.inf
    store.write_record(catalog.store_path, "canonical", bad.data[1], arrays, attrs)
    _, _, run, summary = _library(catalog)
    assert [(o.id, o.ok) for o in run.outcomes] == [(bad.id, False)]
    rows = read_library_index(catalog.layout.library_index, resolve=True)
    assert bad.id not in {r["asset_id"] for r in rows} and rows
    assert all(Path(r["file_ply"]).is_file() for r in rows)
    assert bad.id not in store.read_manifest(catalog.store_path, "assets")["ready"]


def test_assets_no_longer_wanted_leave_with_their_files(copy_space):
    """Finding 3: after a source was edited, the assets built from its old version stayed beside the new ones
    (the nearest templates changed). Here top_k drops from 2 to 1 and GLB is no longer written."""
    catalog, items, _, _ = _library(copy_space, top_k=2, formats=("ply", "glb"), full_resolution=False)
    assert len(_asset_files(catalog)) == 2 * len(items) + 2  # PLY + GLB each, and the index (CSV, Parquet)
    catalog, kept, _, summary = _library(catalog, top_k=1, formats=("ply",), full_resolution=False)
    gone = sorted({item.id for item in items} - {item.id for item in kept})
    assert summary["removed"] == gone and len(gone) == len(items) // 2
    files = _asset_files(catalog)
    expected = {"library.csv", "library.parquet"} | {f"{item.data[1]}/{item.id}.ply" for item in kept}
    assert set(files) == expected
    assert set(store.list_records(catalog.store_path, "assets")) == {item.id for item in kept}
    assert {r["asset_id"] for r in read_library_index(catalog.layout.library_index)} == {i.id for i in kept}


def test_the_index_is_written_only_when_its_content_changes(copy_space):
    """Finding 5: library.csv and .parquet were rewritten on every run with the same content."""
    catalog, _, _, _ = _library(copy_space)
    index = catalog.layout.library_index
    before = {p: p.stat().st_ino for p in (index, index.with_suffix(".parquet"))}
    _library(catalog)
    assert {p: p.stat().st_ino for p in before} == before  # not replaced
    index.with_suffix(".parquet").unlink()
    _library(catalog)
    assert index.with_suffix(".parquet").is_file() and index.stat().st_ino == before[index]
