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
