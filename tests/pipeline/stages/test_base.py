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
