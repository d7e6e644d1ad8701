"""The error family of the whole project, rooted here so that the model library stands alone.

`pipeline.errors` re-exports these and adds the pipeline's own (catalog, mesh, store); every error names
what it is about (a shape id, a file, a config key) so that a message tells the user where to look.
"""

from __future__ import annotations


class ShapeFlowError(Exception):
    """Base class of every error this project raises on purpose."""


class ConfigError(ShapeFlowError, ValueError):
    """A configuration value or key that is not valid (the message lists the valid choices)."""


class CheckpointError(ShapeFlowError):
    """A checkpoint that is corrupt, incomplete or does not match the requested configuration."""


class TrainingError(ShapeFlowError):
    """Training or fitting cannot go on (bad input points, a non-finite loss)."""
