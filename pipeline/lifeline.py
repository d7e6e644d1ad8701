"""Processes that die with the process that started them, also when it is killed with kill -9.

Linux delivers a chosen signal to a process when its parent dies (`prctl(PR_SET_PDEATHSIG)`); a process
asks for it itself, right after it starts, then checks that its parent did not already go in between.
`python -m pipeline.lifeline PARENT_PID PROGRAM ARGS...` does that and then becomes PROGRAM (exec, same
PID): how the command's own Prefect server (flows/server.py), torchrun's agent and each of its ranks
(pipeline/data_parallel.py) are started; PARENT_PID `parent` is whichever process started this one (a
rank's agent). Item children call `die_with_parent` themselves (pipeline/stages/limits.py). Standard library
only. Elsewhere than Linux it does nothing.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys

PR_SET_PDEATHSIG = 1


def die_with_parent(parent_pid: int, sig: int = signal.SIGKILL) -> None:
    """Have the kernel send `sig` to this process when its parent (`parent_pid`) dies."""
    prctl = getattr(ctypes.CDLL(None, use_errno=True), "prctl", None)
    if prctl is None:
        return
    prctl(PR_SET_PDEATHSIG, int(sig))
    if os.getppid() != parent_pid:  # the parent died before prctl: nobody will send the signal
        os._exit(1)


def main(argv: list[str]) -> None:
    parent, program = (os.getppid() if argv[0] == "parent" else int(argv[0])), argv[1:]
    die_with_parent(parent)
    os.execv(program[0], program)


if __name__ == "__main__":
    main(sys.argv[1:])
