"""What an asset's QA row costs (issue 22), part by part, on a preprocessed catalog and a trained space.

    .venv/bin/python bench/bench_asset_quality.py STORE CHECKPOINT [--pairs 24]

STORE: a catalog's Zarr store after preprocess (its `shapes` records: the simplified mesh and the input
mesh), CHECKPOINT: a space trained on it (`03_models/<catalog>/run-*/best.pt`). For random template ->
target pairs (seed 3), the seconds per asset (one thread, as a Dask worker runs it) of: the deformation of
the template's vertices, the smallest local squeeze (one more solve of 6 V points), the template's own
state (once per template), the simplified asset's `asset_quality` given it, and the full-resolution asset's
`surface_quality` and its template's state; and over every shape, how many templates are closed and
self-intersect before any deformation, at both resolutions. Writes bench/results/asset_quality.md.

    .venv/bin/python bench/bench_asset_quality.py STORE CHECKPOINT --template-meshes [--pairs 24]

The assets stage's `template_mesh` options on the same pairs (pipeline.assets.template.prepare_template):
the simplified mesh, the input mesh as it is, and the input mesh remeshed (pymeshlab) at 3, 2 and 1.5% of
the diagonal: assets self-intersecting, closed and clean, faces, the seconds of the remesh per template
and of the asset (deformation, squeeze, asset_quality) per pair. Writes bench/results/template_mesh.md.

    .venv/bin/python bench/bench_asset_quality.py STORE CHECKPOINT --repair [--pairs 48] [--edge 0.02]

A repair probe (not in the pipeline): each asset of the default template mesh (remeshed, `--edge`) that
self-intersects, smoothed where it does (`smooth_where_intersecting`: the faces' vertices and two rings
around them, three uniform Laplacian steps of 0.5, repeated while pairs remain, at most 20 rounds). The
topology is untouched, so a closed asset stays closed; the table says how many are fixed, how far the
vertices moved, the Chamfer-L1 and the flipped faces before and after. Writes bench/results/asset_repair.md.
"""

from __future__ import annotations

import argparse
import functools
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).parent / "results" / "asset_quality.md"
TEMPLATE_RESULTS = Path(__file__).parent / "results" / "template_mesh.md"
REPAIR_RESULTS = Path(__file__).parent / "results" / "asset_repair.md"
# (label, template_mesh, remesh_edge) measured by --template-meshes
TEMPLATE_SETTINGS = (
    ("simplified (before issue 22)", "simplified", 0.02),
    ("input mesh as it is", "full", 0.02),
    ("remeshed, edges 3%", "remeshed", 0.03),
    ("remeshed, edges 2%", "remeshed", 0.02),
    ("remeshed, edges 1.5%", "remeshed", 0.015),
)
PARTS = (
    ("deform", "deformation of the vertices"),
    ("squeeze", "smallest local squeeze"),
    ("template", "template's own state"),
    ("quality", "asset_quality (simplified)"),
    ("full_template", "template's own state (full)"),
    ("full_quality", "surface_quality (full)"),
)


def cpu() -> str:
    names = [ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines() if "model name" in ln]
    return f"{names[0] if names else platform.machine()}, {len(names)} logical cores"


def timed(fn):
    started = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - started


def measure_pair(model, latents, a: str, t: dict, b: str, g: dict) -> tuple[dict[str, float], tuple[bool, bool]]:
    """The seconds of each part for template `a` (its record `t`) deformed into `b` (`g`), and whether the
    simplified and the full-resolution asset are clean."""
    from pipeline.assets import asset_quality, smallest_local_squeeze, surface_quality, template_state
    from shapeflow_model import deform_points

    def move(x):
        return deform_points(model, latents, x, a, b)

    spent = {}
    moved, spent["deform"] = timed(lambda: move(t["vertices"]))
    _, spent["squeeze"] = timed(lambda: smallest_local_squeeze(move, t["vertices"]))
    own, spent["template"] = timed(lambda: template_state(t["vertices"], t["faces"]))
    q, spent["quality"] = timed(
        lambda: asset_quality(moved, t["faces"], t["vertices"], g["surface_points"], template=own)
    )
    full_own, spent["full_template"] = timed(lambda: template_state(t["original_vertices"], t["original_faces"]))
    full_moved = move(t["original_vertices"])
    fq, spent["full_quality"] = timed(
        lambda: surface_quality(full_moved, t["original_faces"], t["original_vertices"], template=full_own)
    )
    return spent, (q["clean"], fq["clean"])


TEMPLATE_NOTE = (
    "The full-resolution assets (`*.full.ply`) are the input mesh moved as it is (the second row). A template's "
    "own state is the prepared mesh's at rest, where faces that only touch count as self-intersecting (one or two "
    "pairs per template, a vertex on another face, about 1e-17 of the diagonal deep): finer remeshes touch more "
    "often, and the deformation parts most of those contacts again (an asset whose template self-intersects is "
    "flagged all the same)."
)


def smooth_where_intersecting(vertices, faces, vertex_ids, rounds: int = 20) -> tuple[np.ndarray, int, int]:
    """(vertices smoothed where faces intersect, rounds used, pairs left): see the module docstring."""
    import scipy.sparse as sp

    from pipeline.assets import self_intersecting_pairs

    v, f = np.asarray(vertices, np.float64).copy(), np.asarray(faces, np.int64)
    ring = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    ring = np.concatenate([ring, ring[:, ::-1]])
    adj = sp.coo_matrix((np.ones(len(ring)), (ring[:, 0], ring[:, 1])), shape=(len(v), len(v))).tocsr()
    adj.data[:] = 1.0
    degree = np.asarray(adj.sum(axis=1)).ravel()
    pairs = self_intersecting_pairs(v, f, vertex_ids=vertex_ids)
    done = 0
    while len(pairs) and done < rounds:
        near = np.zeros(len(v), bool)
        near[np.unique(f[np.unique(pairs)])] = True
        for _ in range(2):
            near |= adj @ near.astype(float) > 0
        for _ in range(3):
            v[near] += 0.5 * ((adj @ v)[near] / degree[near, None] - v[near])
        pairs = self_intersecting_pairs(v, f, vertex_ids=vertex_ids)
        done += 1
    return v, done, len(pairs)


def repair_probe(model, latents, shapes: dict, pairs: list, args) -> list[str]:
    """The table of the repair probe on `pairs` (see the module docstring)."""
    from pipeline.assets import surface_quality, template_state, weld_ids
    from pipeline.assets.template import SourceMesh, prepare_template
    from pipeline.geometry import sample_surface
    from pipeline.metrics import chamfer_l1
    from shapeflow_model import deform_points

    prepared, rows, moved_all, fixed_n, flipped = {}, [], [], 0, [0, 0]
    for a, b in pairs:
        if a not in prepared:
            s = shapes[a]
            simplified = SourceMesh(s["vertices"], s["faces"], s["face_labels"])
            full = SourceMesh(s["original_vertices"], s["original_faces"], s["original_face_labels"])
            p = prepare_template("remeshed", simplified, full, args.edge, name=a)
            prepared[a] = p, template_state(p.vertices, p.faces), weld_ids(p.vertices)
        p, own, welded = prepared[a]
        v = deform_points(model, latents, p.vertices.astype(np.float32), a, b).astype(np.float64)
        before = surface_quality(v, p.faces, p.vertices, template=own)
        if not before["self_intersects"]:
            continue
        (fixed, rounds, left), dt = timed(lambda v=v, p=p, welded=welded: smooth_where_intersecting(v, p.faces, welded))
        after = surface_quality(fixed, p.faces, p.vertices, template=own)
        target = shapes[b]["surface_points"]
        chamfer = [chamfer_l1(sample_surface(x, p.faces, 30_000, 0).points, target)["chamfer_l1"] for x in (v, fixed)]
        move = np.linalg.norm(fixed - v, axis=1)
        moved_all.append(move[move > 0])
        fixed_n += left == 0
        flipped = [flipped[0] + before["flipped_faces"], flipped[1] + after["flipped_faces"]]
        rows.append(
            f"| {a} -> {b} | {'yes' if own['template_self_intersects'] else 'no'} | "
            f"{before['self_intersecting_pairs']} | {rounds} | {left} | {after['closed']} | "
            f"{int((move > 0).sum())} | {move.max():.3f} | "
            f"{chamfer[0]:.4f} -> {chamfer[1]:.4f} | {before['flipped_faces']} -> {after['flipped_faces']} | {dt:.2f} |"
        )
        print(rows[-1], flush=True)
    moved = np.concatenate(moved_all) if moved_all else np.zeros(1)
    return [
        "# A repair probe: smoothing a deformed asset where it self-intersects",
        "",
        f"Written by `{' '.join(['python bench/bench_asset_quality.py', *sys.argv[1:]])}` on {cpu()}, "
        f"{time.strftime('%Y-%m-%d')}, one torch thread: of {len(pairs)} random template -> target pairs (seed 3, "
        f"checkpoint {args.checkpoint.name} of {args.checkpoint.parent.name}), the {len(rows)} assets of the "
        f"template remeshed at {args.edge:.1%} of its diagonal that self-intersect, smoothed where they do "
        "(bench/bench_asset_quality.py `smooth_where_intersecting`; not in the pipeline). Topology untouched: "
        f"closed stays closed. Fixed (no pair left): {fixed_n} of {len(rows)}; the vertices moved: median "
        f"{np.median(moved):.4f}, 95th percentile {np.percentile(moved, 95):.4f}, max {moved.max():.3f} "
        f"(unit-cube lengths); flipped faces (folds, counted in degenerate_faces) {flipped[0]} -> {flipped[1]} in "
        "all: smoothing trades the intersections for folds, so it is no repair to ship as clean.",
        "",
        "| asset | template self-intersects | pairs | rounds | pairs left | closed after | vertices moved "
        "| largest move | Chamfer-L1 | flipped faces | seconds |",
        "|---|---|---:|---:|---:|---|---:|---:|---:|---:|---:|",
        *rows,
    ]


def template_meshes(model, latents, shapes: dict, pairs: list, args) -> list[str]:
    """The table of `template_mesh` options on `pairs` (see the module docstring)."""
    from pipeline.assets import asset_quality, smallest_local_squeeze, template_state
    from pipeline.assets.template import SourceMesh, prepare_template
    from shapeflow_model import deform_points

    rows = []
    for label, how, edge in TEMPLATE_SETTINGS:
        prepared, remesh_s, notes = {}, [], 0
        counts = {"self": 0, "closed": 0, "clean": 0, "template_closed": 0, "template_self": 0}
        faces, asset_s = [], []
        for a, b in pairs:
            if a not in prepared:
                s = shapes[a]
                simplified = SourceMesh(s["vertices"], s["faces"], s["face_labels"])
                full = SourceMesh(s["original_vertices"], s["original_faces"], s["original_face_labels"])
                p, dt = timed(functools.partial(prepare_template, how, simplified, full, edge, name=a))
                remesh_s.append(dt)
                notes += bool(p.note)
                prepared[a] = p, template_state(p.vertices, p.faces, name=a)
            p, own = prepared[a]
            g = shapes[b]

            def move(x, a=a, b=b):
                return deform_points(model, latents, x, a, b)

            def asset(p=p, own=own, g=g, move=move):
                moved = move(p.vertices.astype(np.float32))
                q = asset_quality(moved, p.faces, p.vertices, g["surface_points"], template=own)
                smallest_local_squeeze(move, p.vertices)
                return q

            q, dt = timed(asset)
            asset_s.append(dt)
            faces.append(len(p.faces))
            counts["self"] += bool(q["self_intersects"])
            counts["closed"] += bool(q["closed"])
            counts["clean"] += bool(q["clean"])
            counts["template_closed"] += bool(own["template_closed"])
            counts["template_self"] += bool(own["template_self_intersects"])
            print(label, a, b, q["self_intersects"], q["closed"], f"{dt:.2f}s", flush=True)
        n = len(pairs)
        rows.append(
            f"| {label} | {statistics.mean(faces):.0f} | {counts['self']} of {n} | {counts['closed']} of {n} | "
            f"{counts['clean']} of {n} | {counts['template_closed']} / {counts['template_self']} | {notes} | "
            f"{statistics.mean(remesh_s):.3f} | {statistics.mean(asset_s):.2f} ({max(asset_s):.2f}) |"
        )
        print(rows[-1], flush=True)
    return [
        "# The template's mesh before deformation (`assets: template_mesh`)",
        "",
        f"Written by `{' '.join(['python bench/bench_asset_quality.py', *sys.argv[1:]])}` on {cpu()}, "
        f"{time.strftime('%Y-%m-%d')}, one torch thread: {len(pairs)} random template -> target pairs (seed 3) "
        f"of {len(shapes)} shapes, checkpoint {args.checkpoint.name} of {args.checkpoint.parent.name}. Per "
        "setting (pipeline.assets.template.prepare_template): the template mesh's faces (mean over the pairs), "
        "the deformed assets that self-intersect, are closed and are clean (the QA row's verdict), the "
        "templates' own state over the pairs (closed / self-intersecting before deformation), the templates "
        "whose preparation fell back (a note), the seconds of the preparation per template and the seconds "
        "per asset (deformation, asset_quality with the Chamfer, smallest local squeeze), mean (max).",
        "",
        "| template mesh | faces | self-intersecting | closed | clean | template closed / self-intersecting "
        "| fell back | preparation s | asset s |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
        *rows,
        "",
        TEMPLATE_NOTE,
    ]


def main(argv=None) -> None:
    import torch

    from pipeline import store
    from pipeline.assets import template_state
    from shapeflow_model import load_model

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("store", type=Path)
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--pairs", type=int, default=24)
    ap.add_argument("--template-meshes", action="store_true", help="measure the template_mesh options instead")
    ap.add_argument("--repair", action="store_true", help="the repair probe instead")
    ap.add_argument("--edge", type=float, default=0.02, help="the repair probe's remesh edge (of the diagonal)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    model, latents, _ = load_model(str(args.checkpoint))
    ids = sorted(p.name for p in (args.store / "shapes").iterdir() if p.is_dir() and p.name in latents)
    keys = ["vertices", "faces", "surface_points", "original_vertices", "original_faces"]
    if args.template_meshes or args.repair:
        keys += ["face_labels", "original_face_labels"]
    shapes = {sid: store.read_record(args.store, "shapes", sid, keys)[0] for sid in ids}
    if args.template_meshes or args.repair:
        rng = np.random.default_rng(3)
        pairs = [tuple(str(s) for s in rng.choice(ids, 2, replace=False)) for _ in range(args.pairs)]
        probe, out = (repair_probe, REPAIR_RESULTS) if args.repair else (template_meshes, TEMPLATE_RESULTS)
        lines = probe(model, latents, shapes, pairs, args)
        out.write_text("\n".join(lines) + "\n")
        print("\n".join(lines))
        return
    states = {
        sid: (template_state(s["vertices"], s["faces"]), template_state(s["original_vertices"], s["original_faces"]))
        for sid, s in shapes.items()
    }
    rng = np.random.default_rng(3)
    pairs = [tuple(str(s) for s in rng.choice(ids, 2, replace=False)) for _ in range(args.pairs)]
    seconds = {part: [] for part, _ in PARTS}
    flagged = {"simplified": 0, "full": 0}
    for a, b in pairs:
        spent, clean = measure_pair(model, latents, a, shapes[a], b, shapes[b])
        for part, dt in spent.items():
            seconds[part].append(dt)
        flagged["simplified"] += not clean[0]
        flagged["full"] += not clean[1]
    faces = statistics.mean(len(s["faces"]) for s in shapes.values())
    full_faces = statistics.mean(len(s["original_faces"]) for s in shapes.values())
    lines = [
        "# What an asset's QA row costs",
        "",
        f"Written by `{' '.join(['python bench/bench_asset_quality.py', *sys.argv[1:]])}` on {cpu()}, "
        f"{time.strftime('%Y-%m-%d')}, one torch thread: {len(pairs)} random template -> target pairs (seed 3) of "
        f"{len(ids)} shapes (simplified meshes {faces:.0f} faces, input meshes {full_faces:.0f} faces on average). "
        "Seconds per asset, mean (max); the template's state is computed once per template and chunk in the "
        "stage, once per pair here.",
        "",
        "| part | seconds per asset |",
        "|---|---:|",
        *(f"| {label} | {statistics.mean(seconds[p]):.3f} ({max(seconds[p]):.3f}) |" for p, label in PARTS),
        "",
        f"Templates before any deformation, of {len(ids)}: simplified meshes closed "
        f"{sum(s[0]['template_closed'] for s in states.values())}, self-intersecting "
        f"{sum(s[0]['template_self_intersects'] for s in states.values())}; input meshes closed "
        f"{sum(s[1]['template_closed'] for s in states.values())}, self-intersecting "
        f"{sum(s[1]['template_self_intersects'] for s in states.values())}. Assets not clean in these pairs: "
        f"{flagged['simplified']} of {len(pairs)} simplified, {flagged['full']} of {len(pairs)} at full resolution "
        f"(checkpoint {args.checkpoint.name} of {args.checkpoint.parent.name}).",
    ]
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
