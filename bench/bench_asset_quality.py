"""What an asset's QA row costs (issue 22), part by part, on a preprocessed catalog and a trained space.

    .venv/bin/python bench/bench_asset_quality.py STORE CHECKPOINT [--pairs 24]

STORE: a catalog's Zarr store after preprocess (its `shapes` records: the simplified mesh and the input
mesh), CHECKPOINT: a space trained on it (`03_models/<catalog>/run-*/best.pt`). For random template ->
target pairs (seed 3), the seconds per asset (one thread, as a Dask worker runs it) of: the deformation of
the template's vertices, the smallest local squeeze (one more solve of 6 V points), the template's own
state (once per template), the simplified asset's `asset_quality` given it, and the full-resolution asset's
`surface_quality` and its template's state; and over every shape, how many templates are closed and
self-intersect before any deformation, at both resolutions. Writes bench/results/asset_quality.md.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).parent / "results" / "asset_quality.md"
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


def main(argv=None) -> None:
    import torch

    from pipeline import store
    from pipeline.assets import template_state
    from shapeflow_model import load_model

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("store", type=Path)
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--pairs", type=int, default=24)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    model, latents, _ = load_model(str(args.checkpoint))
    ids = sorted(p.name for p in (args.store / "shapes").iterdir() if p.is_dir() and p.name in latents)
    keys = ["vertices", "faces", "surface_points", "original_vertices", "original_faces"]
    shapes = {sid: store.read_record(args.store, "shapes", sid, keys)[0] for sid in ids}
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
