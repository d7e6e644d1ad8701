"""Mesh geometry the model library needs itself (numpy only): the enclosed volume of closed meshes."""

from __future__ import annotations

import numpy as np


def enclosed_volume(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray | float:
    """Signed enclosed volume by the divergence theorem (positive for outward-wound closed meshes).

    vertices (..., V, 3) (a batch of frames sharing ``faces`` is fine), faces (F, 3) -> volume (...)
    in cubed length units; a float for a single mesh.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    a, b, c = v[..., f[:, 0], :], v[..., f[:, 1], :], v[..., f[:, 2], :]
    vol = np.einsum("...i,...i->...", a, np.cross(b, c)).sum(axis=-1) / 6.0
    return float(vol) if np.ndim(vol) == 0 else vol
