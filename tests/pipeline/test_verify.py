"""`shapeflow verify`'s report says what it found: no model is not a model that is ok (issue 20, finding 5)."""

from __future__ import annotations

from flows.registry import load_catalog
from pipeline import store
from pipeline.verify import describe, repair_catalog, verify_catalog
from tests.conftest import write_tiny_catalog


def test_verify_says_there_is_no_model_when_none_was_trained(tmp_path):
    catalog = load_catalog(write_tiny_catalog(tmp_path), "tiny")
    store.init_store(catalog.store_path)
    found = verify_catalog(catalog)
    assert found.ok and found.model is None and not found.trained
    line = describe(found).splitlines()[0]
    assert "no model (not trained yet)" in line and "model ok" not in line


def test_verify_says_model_ok_for_a_whole_trained_model(copy_space):
    found = verify_catalog(copy_space)
    assert found.trained and "; model ok" in describe(found).splitlines()[0]


def test_an_edited_stage_group_is_named_and_repaired(copy_space):
    group = copy_space.store_path / "canonical" / "zarr.json"
    group.write_text(group.read_text().replace('"group"', '"array"'))
    found = verify_catalog(copy_space)
    assert found.damaged == {"canonical": f"{group}: not the empty group's metadata it was written as (edited)"}
    assert repair_catalog(copy_space, found) == ["canonical: its metadata rewritten (an empty group)"]
    assert verify_catalog(copy_space).ok


def test_an_edited_manifest_is_named_removed_by_repair_and_written_anew_by_its_stage(copy_space):
    import json

    from pipeline.records import CanonicalManifest, ModelManifest
    from pipeline.stages import canonicalize
    from pipeline.stages.base import run_items

    root = copy_space.store_path / "zarr.json"
    document = json.loads(root.read_text())
    document["attributes"]["canonicalize"]["ready"].remove("chair_0002")
    root.write_text(json.dumps(document))
    assert CanonicalManifest.read(copy_space.store_path) is None  # not trusted
    found = verify_catalog(copy_space)
    assert found.damaged == {
        "(root) canonicalize manifest": f"{root}: the canonicalize manifest differs from what was written (edited)"
    }
    repair_catalog(copy_space, found)
    assert verify_catalog(copy_space).ok and not store.list_failures(copy_space.store_path)
    model = ModelManifest.current(copy_space.store_path, "tiny")
    ctx = canonicalize.Context(copy_space.store_path, model.checkpoint, model.latent_table, 4096)
    run = run_items(canonicalize.SHAPES, copy_space.store_path, canonicalize.plan(model), ctx)
    assert not run.outcomes  # every record is current: the manifest is written anew from them
    canonicalize.finish("tiny", copy_space.store_path, model, run, 0.0)
    assert "chair_0002" in CanonicalManifest.read(copy_space.store_path).ready and verify_catalog(copy_space).ok
