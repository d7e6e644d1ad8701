"""What the model library's tests share: a family of ellipsoids a flow can learn, and small training
configs on the CPU (a few cheap steps, validation included)."""

from __future__ import annotations

import numpy as np

from shapeflow_model import TrainConfig


def ellipsoid(axes, n: int, seed: int) -> np.ndarray:
    v = np.random.default_rng(seed).normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return (v * np.asarray(axes)).astype(np.float32)


def family(n_shapes: int = 10, n_points: int = 256) -> dict[str, np.ndarray]:
    """Ellipsoids trading the x axis for the z axis: a one-parameter family a flow can learn."""
    return {f"e{k}": ellipsoid((a, 0.25, 0.5 - a), n_points, k) for k, a in enumerate(np.linspace(0.1, 0.4, n_shapes))}


def small_train(**kw) -> TrainConfig:
    """A TrainConfig of 32 points per shape and a validation of 2 pairs every 2 steps, on the CPU; `kw`
    (the steps, the batch, ...) on top."""
    base = dict.fromkeys(("points_per_shape", "val_points", "val_fit_points"), 32)
    base |= {"val_every": 2, "val_pairs": 2, "val_fit_steps": 3, "device": "cpu"}
    return TrainConfig(**{**base, **kw})
