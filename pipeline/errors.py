"""One exception family for the whole project.

Every error names what it is about (a shape id, a file, a catalog entry) so that a failures
record or a terminal message tells the user where to look without a traceback.
"""

from __future__ import annotations

# The root of the family and the model library's errors live in shapeflow_model (which imports nothing from
# pipeline/); they are re-exported here so that pipeline code and callers have one place to import from.
from shapeflow_model import CheckpointError, ConfigError, ShapeFlowError, TrainingError

__all__ = [
    "CatalogError",
    "CheckpointError",
    "ConfigError",
    "DamagedRecordError",
    "DiskFullError",
    "InvalidMeshError",
    "ShapeFlowError",
    "StoreError",
    "TrainingError",
]


class CatalogError(ConfigError):
    """A malformed data_catalog.yaml, or an entry that points at something missing or unsafe."""


class InvalidMeshError(ShapeFlowError):
    """A mesh file that cannot be read, is empty, non-finite, or cannot be made watertight."""

    def __init__(self, source: str, reason: str):
        self.source = str(source)
        self.reason = reason
        super().__init__(f"{self.source}: {reason}")


class StoreError(ShapeFlowError):
    """A Zarr store that is missing, locked by another run, or holds inconsistent data."""


class DamagedRecordError(StoreError):
    """A store record whose files fail their check (a chunk missing, truncated or failing its checksum).

    A failure caused by one is retried on the next run: the stage that owns the record recomputes it first.
    """

    def __init__(self, record: str, problem: str):
        self.record = record
        self.problem = problem
        super().__init__(f"damaged record {record}: {problem}")


class DiskFullError(ShapeFlowError):
    """No space left where a stage writes (or too little for its estimated need, checked before it starts)."""

    def __init__(self, stage: str, path: str, free: int, needed: int | None = None):
        self.stage, self.path, self.free, self.needed = stage, str(path), free, needed
        need = f"about {needed / 2**20:.1f} MB needed" if needed else "more needed"
        where = f"disk full: {stage} cannot write {path}: {free / 2**20:.1f} MB free there, {need}"
        super().__init__(f"{where}; free some space and rerun the same command")
