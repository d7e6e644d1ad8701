"""What a signal did to this command (SIGTERM from a scheduler or `kill`, Ctrl-C), wherever it lands.

The command's handler (`terminate`) records the signal and raises KeyboardInterrupt. While a flow runs,
Prefect puts its own SIGTERM handler in place, which raises TerminationSignal instead, and a library
between the signal and our code may turn either into an ordinary exception (pydantic's serializer, a
future's result). So any code of ours that catches broad exceptions to keep going (a chunk's failure, a
log line that must not stop the work) lets an interrupt through: `interrupted(exc)` tells them apart and
`suppressed()` is `contextlib.suppress(Exception)` that does. Standard library only.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator

INTERRUPTED: list[int] = []  # the signals that interrupted this command (0: one seen only in an exception)


def terminate(signum, frame) -> None:
    """SIGTERM and Ctrl-C: unwind, with the console quiet from now on (what is shut down logs nothing there:
    Prefect's "Crash detected!", Dask's closed connections); the command says it was interrupted."""
    INTERRUPTED.append(signum)
    quiet()
    raise KeyboardInterrupt(f"signal {signum}")


def quiet() -> None:
    """Dask's connection errors while what a signal stopped shuts down are noise on the console."""
    logging.getLogger("distributed").setLevel(logging.CRITICAL)


def interrupted(exc: BaseException | None) -> bool:
    """Whether an exception came of an interrupt: a signal came (INTERRUPTED), or something in its chain is
    not an ordinary Exception (KeyboardInterrupt, Prefect's TerminationSignal) or names TerminationSignal
    (raised inside a library that wraps what it catches)."""
    while exc is not None:
        if INTERRUPTED or not isinstance(exc, Exception) or "TerminationSignal" in str(exc):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


def reraise_if_interrupted(exc: BaseException) -> None:
    """Raise KeyboardInterrupt (from `exc`) when `exc` came of an interrupt; else return."""
    if interrupted(exc):
        if not INTERRUPTED:
            INTERRUPTED.append(0)
        quiet()
        raise KeyboardInterrupt("interrupted") from exc


@contextlib.contextmanager
def suppressed() -> Iterator[None]:
    """`contextlib.suppress(Exception)`, except for an exception that came of an interrupt: that one goes on
    up as KeyboardInterrupt, so that a signal landing in a best-effort call (a log line, a progress bar) is
    never swallowed there and the run carried on to its end."""
    try:
        yield
    except Exception as exc:  # noqa: BLE001 - best effort by design; interrupts go on
        reraise_if_interrupted(exc)
