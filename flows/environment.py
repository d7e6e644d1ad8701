"""The environment of every process the command starts (the flow, the Prefect server, Dask workers):
quiet, offline-friendly defaults, and one thread per Dask worker. Standard library only; no Prefect."""

from __future__ import annotations

import os

# Quiet, offline-friendly defaults for every process we start (the flow, the server, Dask workers).
QUIET_ENV = {
    "DO_NOT_TRACK": "1",
    "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
    "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "90",
    "DASK_LOGGING__DISTRIBUTED": "warning",
    "PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL": "WARNING",
    "PREFECT_UI_ENABLED": "false",
    # torch's OpenMP threads sleep instead of spinning when they wait: with spinning, a busy machine (other
    # processes on the same cores) made training and embedding 6-10x slower (measured, see bench/).
    "OMP_WAIT_POLICY": "PASSIVE",
}
# Work inside a Dask worker uses one thread: parallelism comes from the workers, not from BLAS/torch.
WORKER_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


def apply_quiet_env() -> None:
    """Set QUIET_ENV defaults (the user's own settings win). Call before Prefect is imported."""
    for key, value in QUIET_ENV.items():
        os.environ.setdefault(key, value)
