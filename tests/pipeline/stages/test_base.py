"""The per-item guard: an I/O error that may pass is tried again, a bad input never is; and the Prefect
retry condition of the stage runner makes the same distinction."""

from __future__ import annotations

import pytest

from pipeline.errors import InvalidMeshError
from pipeline.stages.base import Item, is_transient, run_retrying_io


def flaky(failures: list[BaseException]):
    calls = []

    def run(item, state):
        calls.append(item.id)
        if len(calls) <= len(failures):
            raise failures[len(calls) - 1]
        return {"ok": True}

    return run, calls


def test_a_transient_io_error_is_retried_once_a_bad_input_is_not():
    run, calls = flaky([OSError(5, "Input/output error")])
    assert run_retrying_io(run, Item("a", "k"), None, delay_s=0) == {"ok": True} and calls == ["a", "a"]
    run, calls = flaky([OSError(5, "busy"), OSError(5, "still busy")])
    with pytest.raises(OSError, match="still busy"):
        run_retrying_io(run, Item("a", "k"), None, delay_s=0)
    for permanent in (InvalidMeshError("a.obj", "empty mesh"), FileNotFoundError("a.obj"), ValueError("nan")):
        run, calls = flaky([permanent])
        with pytest.raises(type(permanent)):
            run_retrying_io(run, Item("a", "k"), None, delay_s=0)
        assert calls == ["a"] and not is_transient(permanent)
    assert is_transient(TimeoutError()) and is_transient(ConnectionResetError())


def test_the_stage_runner_retries_a_chunk_only_for_transient_errors():
    from prefect.states import Completed, Failed

    from flows.runner import IO_RETRIES, stage_chunk, transient

    assert stage_chunk.retries == IO_RETRIES["retries"] and stage_chunk.retry_condition_fn is transient
    assert transient(None, None, Failed(data=OSError(5, "busy")))
    assert not transient(None, None, Failed(data=InvalidMeshError("a.obj", "empty")))
    assert not transient(None, None, Completed(data=1))


def test_a_damaged_record_whose_recompute_fails_is_a_failure_everywhere(copy_space):
    """Issue 20, finding 2: a damaged record whose recompute failed was reported "recomputed", its failure
    dropped (its damaged record still carried the current key) and it stayed ready."""
    from pipeline import store
    from pipeline.records import CanonicalManifest, ModelManifest
    from pipeline.stages import canonicalize
    from pipeline.stages.base import run_items
    from pipeline.verify import verify_catalog

    catalog = copy_space
    for group, array in (("shapes", "surface_points"), ("canonical", "surface_canonical")):
        (chunk,) = [p for p in (catalog.store_path / group / "chair_0001" / array / "c").rglob("*") if p.is_file()]
        data = chunk.read_bytes()
        chunk.write_bytes(data[:20] + bytes([data[20] ^ 0x10]) + data[21:])
    model = ModelManifest.current(catalog.store_path, "tiny")
    ctx = canonicalize.Context(catalog.store_path, model.checkpoint, model.latent_table, 4096)
    run = run_items(canonicalize.SHAPES, catalog.store_path, canonicalize.plan(model), ctx)

    assert [(o.id, o.ok) for o in run.outcomes] == [("chair_0001", False)]
    assert [f.shape_id for f in run.failures] == ["chair_0001"]  # the run's summary counts it failed
    assert "chair_0001" not in run.ready and "chair_0001" not in run.keys
    counts = run.counts()
    assert counts["processed"] == 0 and [f["shape_id"] for f in counts["failed"]] == ["chair_0001"]
    (damage,) = counts["damaged"]
    assert "chair_0001" in damage and "recompute failed" in damage and "recomputed" not in damage
    canonicalize.finish("tiny", catalog.store_path, model, run, 0.0)
    assert "chair_0001" not in CanonicalManifest.read(catalog.store_path).ready
    assert [f.shape_id for f in store.list_failures(catalog.store_path, "canonicalize")] == ["chair_0001"]  # status
    assert {"shapes/chair_0001", "canonical/chair_0001"} <= set(verify_catalog(catalog).damaged)  # verify

    again = run_items(canonicalize.SHAPES, catalog.store_path, canonicalize.plan(model), ctx)
    assert [o.id for o in again.outcomes] == ["chair_0001"] and [f.shape_id for f in again.failures] == ["chair_0001"]
