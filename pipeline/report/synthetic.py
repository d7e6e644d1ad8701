"""A synthetic asset library for the report's tests and benchmarks: what `ReportData` holds after the
asset stage, made in milliseconds per shape without a store or a model (icospheres stretched per shape,
each shape's assets deformed into its next `top_k` shapes, a latent code per shape, metrics made up but
deterministic)."""

from __future__ import annotations

import numpy as np
import trimesh

from pipeline.assets import canonical_colors
from pipeline.report.data import ReportData

LABEL_NAMES = ("back", "seat", "leg")


def synthetic_library(n_shapes: int, top_k: int = 3, subdivisions: int = 1, seed: int = 0) -> ReportData:
    """A report of `n_shapes` shapes and `n_shapes * top_k` assets (their table rows and viewer views, and
    every shape beside the first as a correspondence view); `subdivisions` sets the meshes' size (an
    icosphere: 42 vertices at 1, 642 at 3)."""
    if n_shapes < 2 or not 1 <= top_k < n_shapes:
        raise ValueError(f"synthetic_library: need n_shapes >= 2 and 1 <= top_k < n_shapes, got {n_shapes}, {top_k}")
    rng = np.random.default_rng(seed)
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    base, faces = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    labels = np.digitize(base[:, 1], [-0.3, 0.3]).astype(np.int32)  # three bands: 0, 1, 2
    ids = [f"shape_{i:05d}" for i in range(n_shapes)]
    shapes = {}
    for sid, stretch in zip(ids, rng.uniform(0.3, 0.6, size=(n_shapes, 3)), strict=True):
        v = base * stretch
        shapes[sid] = {"vertices": v, "faces": faces, "colors": canonical_colors(base), "labels": labels}
    views, table = [], []
    for i, template in enumerate(ids):
        for k in range(1, top_k + 1):
            target = ids[(i + k) % n_shapes]
            name = f"{template}__to__{target}"
            views.append(
                {
                    "kind": "asset",
                    "name": name,
                    "template": template,
                    "target": target,
                    "vertices": shapes[target]["vertices"] * 1.02,
                    "labels": labels,
                }
            )
            table.append(
                {
                    "asset_id": name,
                    "template": template,
                    "target": target,
                    "chamfer_l1": round(float(rng.uniform(0.005, 0.05)), 5),
                    "volume_ratio": round(float(rng.uniform(0.8, 1.2)), 4),
                    "self_intersects": bool(rng.random() < 0.1),
                    "n_vertices": len(base),
                    "files": {"ply": f"../../04_assets/{name}.ply"},
                }
            )
    views += [{"kind": "shape", "name": sid, "template": ids[0], "labels": labels} for sid in ids[1:]]
    return ReportData(
        title=f"synthetic library of {n_shapes} shapes",
        catalog="synthetic",
        latents_2d=rng.normal(size=(n_shapes, 8)),  # projected by the page (the scatter: at most max_scatter_points)
        latent_ids=ids,
        library={"shapes": shapes, "views": views, "label_names": list(LABEL_NAMES)},
        asset_table=table,
        loss_curves={"training loss": [(s, 1.0 / s) for s in range(1, 200)]},
    )
