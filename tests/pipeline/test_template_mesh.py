"""Templates prepared for deformation (issue 22): the isotropic remesh keeps a closed mesh closed with edges
near the target and its volume; the prepared template is recorded once, reused while its key holds and
remade when an option changes; a remesh that fails keeps the template's own mesh and the row says why."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh

from flows.assets import describe
from pipeline import geometry as geo
from pipeline import store
from pipeline.assets import SourceMesh, prepare_template, template_key
from pipeline.geometry import remesh
from pipeline.records import ModelManifest
from pipeline.stages import assets
from pipeline.stages.base import run_items


def _edges(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    return np.linalg.norm(v[f[:, [1, 2, 0]]] - v[f], axis=2).reshape(-1)


@pytest.mark.parametrize(
    "mesh",
    [trimesh.creation.icosphere(subdivisions=4, radius=1.0), trimesh.creation.box(extents=(1.0, 2.0, 3.0))],
    ids=["sphere", "box"],
)
def test_a_remeshed_closed_mesh_stays_closed_with_edges_near_the_target_and_its_volume(mesh):
    v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
    labels = (geo.face_normals(v, f)[:, 2] > 0.5).astype(np.int32)  # two parts: facing up, and the rest
    done = remesh.remesh_isotropic(v, f, labels, edge=0.03)
    assert done.remeshed and done.reason == ""
    assert geo.is_watertight_manifold(done.faces) and geo.mesh_volume(done.vertices, done.faces) > 0
    target = 0.03 * np.linalg.norm(np.ptp(v, axis=0))
    assert abs(np.median(_edges(done.vertices, done.faces)) / target - 1) < 0.15
    assert abs(geo.mesh_volume(done.vertices, done.faces) / geo.mesh_volume(v, f) - 1) < 0.01
    assert len(done.faces) != len(f)  # remeshed, not handed back
    up = (geo.face_normals(done.vertices, done.faces)[:, 2] > 0.5).astype(np.int32)
    assert set(np.unique(done.face_labels)) == {0, 1} and (done.face_labels == up).mean() > 0.97


def test_a_remesh_that_fails_or_opens_the_mesh_keeps_it_with_the_reason(monkeypatch):
    m = trimesh.creation.icosphere(subdivisions=2)
    v, f = np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)

    def boom(*_):
        raise RuntimeError("no remesh today")

    monkeypatch.setattr(remesh, "_pymeshlab_remesh", boom)
    kept = remesh.remesh_isotropic(v, f)
    assert not kept.remeshed and "no remesh today" in kept.reason and kept.faces is f
    monkeypatch.setattr(remesh, "_pymeshlab_remesh", lambda v, f, *_: (v, f[1:]))  # a face short: open
    opened = remesh.remesh_isotropic(v, f)
    assert not opened.remeshed and "open or non-manifold" in opened.reason and len(opened.faces) == len(f)
    src = SourceMesh(v, f, np.zeros(len(f), np.int32))
    prepared = prepare_template("remeshed", src, src, 0.02, name="ball")
    assert prepared.mesh == "full" and "open or non-manifold" in prepared.note and "input mesh kept" in prepared.note


def test_the_template_key_follows_the_source_mesh_and_the_options():
    m = trimesh.creation.icosphere(subdivisions=1)
    src = SourceMesh(np.asarray(m.vertices), np.asarray(m.faces), np.zeros(len(m.faces), np.int32))
    moved = dataclasses.replace(src, vertices=src.vertices + 1e-6)
    key = template_key("remeshed", 0.02, src, src)
    assert key == template_key("remeshed", 0.02, src, dataclasses.replace(src))
    others = [
        template_key("remeshed", 0.03, src, src),
        template_key("full", 0.02, src, src),
        template_key("remeshed", 0.02, src, moved),
        template_key("remeshed", 0.02, src, None),  # no input mesh: the simplified one is remeshed
    ]
    assert len({key, *others}) == 5


def test_the_prepared_template_is_recorded_once_reused_and_remade_when_an_option_changes(copy_space, monkeypatch):
    catalog = copy_space
    model = ModelManifest.current(catalog.store_path, "tiny")
    items, context = assets.plan(catalog, model)
    template = items[0].data[0]
    mine = [item for item in items if item.data[0] == template]
    assert len(mine) == 2 and catalog.config("assets").template_mesh == "remeshed"
    record = catalog.store_path / assets.TEMPLATES / template / "zarr.json"

    run = run_items(assets.PAIRS, catalog.store_path, mine[:1], context)
    row = run.records[mine[0].id]["row"]
    prepared, attrs = store.read_record(catalog.store_path, assets.TEMPLATES, template)
    assert row["template_mesh"] == "remeshed" and row["template_note"] == ""
    assert row["n_vertices"] == len(prepared["vertices"]) and geo.is_watertight_manifold(prepared["faces"])
    written = record.stat().st_mtime_ns

    run = run_items(assets.PAIRS, catalog.store_path, mine[1:], context)  # the same template, another target
    assert run.ready == [mine[1].id] and record.stat().st_mtime_ns == written
    faces, _ = store.read_record(catalog.store_path, "assets", mine[1].id, ["faces"])
    assert np.array_equal(faces["faces"], prepared["faces"])

    coarser = dataclasses.replace(catalog.config("assets"), remesh_edge=0.08)
    catalog = dataclasses.replace(catalog, settings={**catalog.settings, "assets": coarser})
    items, context = assets.plan(catalog, model)
    again = next(item for item in items if item.id == mine[0].id)
    assert again.key != mine[0].key
    run_items(assets.PAIRS, catalog.store_path, [again], context)
    remade, remade_attrs = store.read_record(catalog.store_path, assets.TEMPLATES, template)
    assert remade_attrs["key"] != attrs["key"] and len(remade["faces"]) < len(prepared["faces"])

    def boom(*_):
        raise RuntimeError("pymeshlab is out")

    monkeypatch.setattr(remesh, "_pymeshlab_remesh", boom)
    failing = dataclasses.replace(coarser, remesh_edge=0.1)
    catalog = dataclasses.replace(catalog, settings={**catalog.settings, "assets": failing})
    items, context = assets.plan(catalog, model)
    item = next(item for item in items if item.id == mine[0].id)
    row = run_items(assets.PAIRS, catalog.store_path, [item], context).records[item.id]["row"]
    shape, _ = store.read_record(catalog.store_path, "shapes", template, ["original_faces"])
    assert row["template_mesh"] == "full" and "pymeshlab is out" in row["template_note"]
    assert "input mesh kept" in row["template_note"]
    kept, _ = store.read_record(catalog.store_path, "assets", item.id, ["faces"])
    assert np.array_equal(kept["faces"], shape["original_faces"])
    other = next(it for it in items if it.data[0] != template)
    run_items(assets.PAIRS, catalog.store_path, [other], context)
    assert set(store.list_records(catalog.store_path, assets.TEMPLATES)) == {template, other.data[0]}
    run = run_items(assets.PAIRS, catalog.store_path, [item], context)  # current: nothing redone
    summary = assets.finish(catalog, run, 0.0)  # a library of that one asset: the other template's record goes
    assert summary["template_notes"] == [f"{template}: {row['template_note']}"]
    assert "pymeshlab is out" in describe(summary)
    assert set(store.list_records(catalog.store_path, assets.TEMPLATES)) == {template}


def test_two_workers_preparing_one_template_at_once_both_go_on(copy_space, monkeypatch):
    from pipeline.stages.correspond import load_canonical_shape

    catalog, sid = copy_space, "chair_0000"
    shape = load_canonical_shape(catalog.store_path, sid)
    cfg = catalog.config("assets")
    write = store.write_record

    def raced(store_path, group, name, arrays, attrs):
        write(store_path, group, name, arrays, attrs)  # the other worker's rename landed first
        raise OSError(39, "Directory not empty")

    monkeypatch.setattr(store, "write_record", raced)
    mesh, own = assets.prepared_template(catalog.store_path, sid, shape, cfg)
    assert mesh.mesh == "remeshed" and set(own) == {"template_closed", "template_self_intersects"}

    def full(*_):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(store, "write_record", full)
    with pytest.raises(OSError, match="No space"):  # no record of that key: a failure of its own
        assets.prepared_template(catalog.store_path, sid, shape, dataclasses.replace(cfg, remesh_edge=0.06))
