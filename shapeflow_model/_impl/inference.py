"""Batched inference for the pipeline's stages: many shapes, each with its own latent, in one solve.

Point sets of different sizes are padded to a common length (repeating each set's first point) and
processed in slices along the point axis, so a batch of B shapes costs ceil(N_max / chunk) solves of
B rows each, instead of B separate solves per slice.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from .deformer import Deformer

DIRECTIONS = ("to_hub", "from_hub")


@torch.no_grad()
def deform_many(
    model: Deformer,
    point_sets: Sequence[np.ndarray],
    latents: Sequence[np.ndarray],
    direction: str = "to_hub",
    chunk: int = 8192,
) -> list[np.ndarray]:
    """Deform each point set (N_k, 3) along its own latent's leg: to the hub or from it.

    Returns float32 arrays with the shapes of the inputs. With a fixed-step solver each row's result
    does not depend on the other rows or on `chunk`.
    """
    if direction not in DIRECTIONS:
        raise ValueError(f"direction {direction!r} is not one of {list(DIRECTIONS)}")
    if len(point_sets) != len(latents):
        raise ValueError(f"{len(point_sets)} point sets but {len(latents)} latents")
    if not point_sets:
        return []
    dev = model.device
    dtype = next(model.parameters()).dtype
    sizes = [len(p) for p in point_sets]
    n_max = max(sizes)
    padded = np.empty((len(point_sets), n_max, 3), dtype=np.float32)
    for row, points in enumerate(point_sets):
        points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        padded[row, : len(points)] = points
        padded[row, len(points) :] = points[0] if len(points) else 0.0
    z = torch.as_tensor(np.stack([np.asarray(v, np.float32).reshape(-1) for v in latents])).to(dev, dtype)
    leg = model.to_hub if direction == "to_hub" else model.from_hub
    out = np.empty_like(padded)
    for lo in range(0, n_max, max(1, int(chunk))):
        x = torch.as_tensor(padded[:, lo : lo + chunk]).to(dev, dtype)
        out[:, lo : lo + chunk] = leg(x, z).cpu().numpy()
    return [out[row, :size] for row, size in enumerate(sizes)]
