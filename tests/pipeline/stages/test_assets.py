"""The assets stage: templates deformed into targets, annotated; keys that make top_k incremental; one
corrupt shape fails its own assets alone."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline import store
from pipeline.assets import read_asset_ply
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
    assert read_asset_ply(row["file_ply"])["vertices"].shape[0] == row["n_vertices"] and not row["file_glb"]
    cfg = dataclasses.replace(catalog.config("assets"), top_k=3)
    wider = dataclasses.replace(catalog, settings={**catalog.settings, "assets": cfg})
    more, _ = assets.plan(wider, model)
    todo = todo_items(assets.PAIRS, catalog.store_path, more)
    assert len(more) == 4 * 3 and len(todo) == 4 and not {item.id for item in todo} & set(run.ready)


def test_one_corrupt_shape_fails_its_assets_alone(copy_space):
    catalog = copy_space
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
