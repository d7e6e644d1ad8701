"""Queries on a latent table {shape_id: (c,) code}: the shapes nearest the hub, or nearest a given code.

Plain numpy, so that the pipeline's stages (templates, asset retrieval) and reconstruction share one
definition. Every tie-break is deterministic: ids are sorted by their string first, and sorts are stable.
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping, Sequence
from typing import Any

import numpy as np

from .errors import ShapeFlowError


def _latent_matrix(latents: Mapping[Hashable, Any]) -> tuple[list[Hashable], np.ndarray]:
    if len(latents) == 0:
        raise ShapeFlowError("the latent table is empty: no shapes to choose from")
    # Sorting ids first makes every tie-break below deterministic (stable sorts keep this order).
    ids = sorted(latents, key=str)
    rows = []
    for sid in ids:
        z = np.asarray(latents[sid], dtype=np.float64).reshape(-1)
        if not np.isfinite(z).all():
            raise ShapeFlowError(f"shape {sid!r}: non-finite latent code")
        rows.append(z)
    dims = {len(z) for z in rows}
    if len(dims) != 1:
        raise ShapeFlowError(f"latent codes have different sizes: {sorted(dims)}")
    return ids, np.stack(rows)


def choose_templates(latents: Mapping[Hashable, Any], k: int) -> list[Hashable]:
    """The ``k`` shapes nearest the hub (the zero latent, smallest ||z||), nearest first; all shapes if
    fewer than k. Ties (equal norms) go by the ids' string order, so the choice is reproducible."""
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    ids, z = _latent_matrix(latents)
    order = np.argsort(np.linalg.norm(z, axis=1), kind="stable")
    return [ids[o] for o in order[:k]]


def nearest_to_latent(
    latents: Mapping[Hashable, Any], z: np.ndarray, k: int, exclude: Sequence[Hashable] = ()
) -> list[Hashable]:
    """The ``k`` shapes whose latent codes are nearest ``z`` (Euclidean), nearest first, skipping the ids
    in ``exclude``; ties by the ids' string order. For a new shape embedded by latent optimisation."""
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    ids, zs = _latent_matrix(latents)
    z = np.asarray(z, dtype=np.float64).reshape(-1)
    if len(z) != zs.shape[1]:
        raise ShapeFlowError(f"query latent has size {len(z)}, the table {zs.shape[1]}")
    order = np.argsort(np.linalg.norm(zs - z, axis=1), kind="stable")
    skip = set(exclude)
    return [ids[o] for o in order if ids[o] not in skip][:k]


def nearest_in_latent(
    latents: Mapping[Hashable, Any], target_id: Hashable, k: int, exclude_self: bool = True
) -> list[Hashable]:
    """Top-k templates for a target: the shapes nearest it in latent space (Euclidean), nearest first,
    the target itself left out when ``exclude_self``; ties by the ids' string order."""
    if target_id not in latents:
        raise ShapeFlowError(f"shape {target_id!r} has no latent code in the table")
    return nearest_to_latent(latents, latents[target_id], k, exclude=(target_id,) if exclude_self else ())
