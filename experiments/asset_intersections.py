"""Why deformed assets self-intersect (issue 9's leftover): face size, solver steps or the flow itself?

    python -m experiments.asset_intersections [--checkpoint CKPT ...] [--pairs 24] [--work DIR]

For random template -> target pairs of the demo chairs (the experiments' cached collection), the
template's simplified mesh is moved by the space and its self-intersecting face pairs counted as the assets
stage counts them (pipeline.assets.quality.self_intersecting_pairs, adjacency from welded rest positions):
with the template as it is, subdivided 1 and 2 times (midpoint, conforming) and remeshed to well-shaped faces
(pymeshlab, edges 2% of the diagonal); with 4, 16 and 32 rk4 steps per leg at inference, and in float64 at
64 steps. A discretisation or rounding artefact would vanish with finer faces, more steps or float64.
The largest and smallest singular values of the map's Jacobian over each template's samples (central
differences, h = 1e-4; the median over the pairs) say how much the space stretches and squeezes.
Default checkpoint: experiments/sms_ceiling.py's preset (trained when missing).
Writes experiments/results/asset_intersections.md.
"""

from __future__ import annotations

import copy
import dataclasses
import sys
from pathlib import Path

import numpy as np

from experiments.ablate_train import preset_checkpoint
from experiments.common import experiment_parser, load_collection, machine, parse, today


def moved_vertices(model, latents, vertices, src, dst) -> np.ndarray:
    """The template's vertices in the target: deform_points (float32), or for a float64 model the same two
    legs in float64 (deform_points returns float32)."""
    import torch

    from shapeflow_model import deform_points

    if next(model.parameters()).dtype != torch.float64:
        return deform_points(model, latents, vertices.astype(np.float32), src, dst).astype(np.float64)
    with torch.no_grad():
        x = torch.as_tensor(vertices, dtype=torch.float64)[None]
        hub = model.to_hub(x, latents[src].double()[None])
        return model.from_hub(hub, latents[dst].double()[None])[0].numpy()


def prepared(vertices, faces, template: str) -> tuple[np.ndarray, np.ndarray]:
    """The template mesh "as is", "subdivided K" times (midpoint, conforming) or "remeshed P" (pymeshlab's
    isotropic remeshing to edges of P % of the diagonal)."""
    import pymeshlab
    import trimesh

    kind, _, arg = template.partition(" ")
    if kind == "subdivided":
        for _ in range(int(arg)):
            vertices, faces = trimesh.remesh.subdivide(vertices, faces)
    elif kind == "remeshed":
        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(vertices, faces))
        ms.meshing_isotropic_explicit_remeshing(targetlen=pymeshlab.PercentageValue(float(arg)), iterations=6)
        vertices, faces = ms.current_mesh().vertex_matrix(), ms.current_mesh().face_matrix()
    return vertices, faces


#: (template, rk4 steps at inference, float64)
SETTINGS = [
    ("as is", 4, False),
    ("as is", 16, False),
    ("as is", 32, False),
    ("subdivided 1", 16, False),
    ("subdivided 2", 16, False),
    ("remeshed 2", 16, False),
    ("as is", 64, True),
]


def stretch_range(model, latents, points, src, dst, h=1e-4) -> tuple[float, float]:
    """(largest, smallest) singular value of the map's Jacobian over `points` (central differences)."""
    from shapeflow_model import deform_points

    jac = np.zeros((len(points), 3, 3))
    for k in range(3):
        e = np.zeros(3, np.float32)
        e[k] = h
        plus = deform_points(model, latents, points + e, src, dst)
        minus = deform_points(model, latents, points - e, src, dst)
        jac[:, :, k] = (plus - minus) / (2 * h)
    sv = np.linalg.svd(jac, compute_uv=False)
    return float(sv[:, 0].max()), float(sv[:, -1].min())


def main(argv=None) -> None:
    import torch

    from pipeline.assets.quality import self_intersecting_pairs, weld_ids
    from shapeflow_model import load_model

    ap = experiment_parser(__doc__, "asset_intersections.md")
    ap.add_argument("--checkpoint", type=Path, nargs="+")
    ap.add_argument("--pairs", type=int, default=24)
    args = parse(ap, argv)
    torch.set_num_threads(2)
    shapes = load_collection("chairs")
    ids = sorted(shapes)
    checkpoints = args.checkpoint or [preset_checkpoint(1500)]
    rng = np.random.default_rng(3)
    pairs = [tuple(str(s) for s in rng.choice(ids, 2, replace=False)) for _ in range(args.pairs)]
    lines = [
        "# Why deformed assets self-intersect",
        "",
        f"Written by `{' '.join(['python -m experiments.asset_intersections', *sys.argv[1:]])}` on "
        f"{machine()}, {today()}: {len(pairs)} random template -> target pairs of the demo chairs (seed 3), "
        "the template's simplified mesh (about 500 to 1,000 faces) moved by the space; per setting, the assets "
        "with any self-intersecting face pair and the face pairs in all. A space is named by its checkpoint's "
        "folder: sms_ceiling_preset_1500 is the `light` preset after 1,500 steps (experiments/sms_ceiling.py), "
        "base600 the preset before issue 9 after 600 steps (`python -m experiments.ablate_train run --variant "
        "baseline --steps 600 --keep base600`), a field that hardly bends; any other name is the "
        "experiments/ablate_train.py variant of that name after 1,500 steps (`run --variant NAME --keep NAME`; "
        "kept under the work folder).",
        "",
        "| space | setting | faces (mean) | assets self-intersecting | intersecting face pairs | "
        "largest local stretch | smallest local squeeze |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    meshes: dict[tuple[str, str], tuple] = {}  # (shape, template) -> (vertices, faces, welded ids), for every space
    for ckpt in checkpoints:
        model, lat, info = load_model(ckpt, "cpu")
        base = model.cfg
        models = {False: model, True: copy.deepcopy(model).double()}  # by float64
        name = Path(ckpt).parent.name
        ranges = [stretch_range(model, lat, shapes[a]["points"][::16].astype(np.float32), a, b) for a, b in pairs]
        stretch, squeeze = np.median(ranges, axis=0)
        for template, steps, float64 in SETTINGS:
            models[float64].cfg = dataclasses.replace(base, inference_steps=steps)
            counts, faces = [], []
            for a, b in pairs:
                if (a, template) not in meshes:
                    v, f = prepared(shapes[a]["vertices"].astype(np.float64), shapes[a]["faces"], template)
                    meshes[a, template] = v, f, weld_ids(v)
                v, f, welded = meshes[a, template]
                moved = moved_vertices(models[float64], lat, v, a, b)
                counts.append(len(self_intersecting_pairs(moved, f, vertex_ids=welded)))
                faces.append(len(f))
            label = f"{template}, rk4 x {steps}" + (", float64" if float64 else "")
            lines.append(
                f"| {name} | {label} | {np.mean(faces):.0f} | {sum(c > 0 for c in counts)} of {len(pairs)} | "
                f"{sum(counts)} | {stretch:.1f} | {squeeze:.3f} |"
            )
            print(lines[-1], flush=True)
    args.out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
