"""An interrupt is never swallowed by best-effort code (the CI failure of test_sigterm: a SIGTERM landing in
the run log call after the Dask dashboard line, turned into an ordinary exception on the way and
suppressed there, let the run go on to its end and exit 0)."""

from __future__ import annotations

import pytest
from prefect.exceptions import TerminationSignal

from flows import interrupts


@pytest.fixture(autouse=True)
def no_signal_yet():
    interrupts.INTERRUPTED.clear()
    yield
    interrupts.INTERRUPTED.clear()


def wrapped_termination() -> RuntimeError:
    """What a library that catches everything makes of Prefect's TerminationSignal."""
    try:
        try:
            raise TerminationSignal(signal=15)
        except BaseException as exc:
            raise RuntimeError("serialisation failed") from exc
    except RuntimeError as exc:
        return exc


def test_an_ordinary_failure_is_suppressed_and_is_no_interrupt():
    with interrupts.suppressed():
        raise ValueError("the API refused a log line")
    assert interrupts.INTERRUPTED == []


def test_a_wrapped_termination_signal_goes_on_up_as_keyboard_interrupt():
    error = wrapped_termination()
    assert interrupts.interrupted(error)
    with pytest.raises(KeyboardInterrupt) as raised, interrupts.suppressed():
        raise error
    assert raised.value.__cause__ is error
    assert interrupts.INTERRUPTED == [0]  # the command ends as interrupted even if this is caught again


def test_a_message_naming_the_signal_counts_as_an_interrupt():
    assert interrupts.interrupted(ValueError("TerminationSignal(signal=15) in field 'message'"))
    assert not interrupts.interrupted(ValueError("value out of range"))


def test_after_a_signal_every_failure_is_part_of_the_interrupt():
    with pytest.raises(KeyboardInterrupt):
        interrupts.terminate(15, None)
    assert interrupts.INTERRUPTED == [15]
    assert interrupts.interrupted(ConnectionError("the scheduler closed the connection"))
