"""Dense correspondence against ground truth, end to end: `shapeflow run demo_figures` on a fresh data root.

    .venv/bin/python bench/bench_figures.py [--steps N] [--keep DIR]
    .venv/bin/python bench/bench_figures.py --recipe '{"train": {"lr_net": 0.01}, "flow": {"input_scale": 4}}' \
        --results /tmp/figures_recipe.md      # a training recipe tried on the catalog (its train: overrides)

Copies the `demo_figures` entry of data_catalog.yaml into a temporary catalog file whose data root is a
fresh temporary folder, runs the whole pipeline through the CLI (its own Prefect server on loopback, a
2-worker LocalCluster), then reads the store: how the alignment did against the generator's own turns,
the correspondence error of the canonical-space map and of the original-space nearest neighbour
(correspondence.json), the SMS. Writes bench/results/figures.md and the cumulative error curves
bench/results/figures_curves.png.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
from benchlib import RESULTS as RESULT_FOLDER
from benchlib import ROOT, catalog_entry, catalog_file, run_catalog, write_table
from scipy.spatial.transform import Rotation

from pipeline import store
from pipeline.alignment import rotation_angle_deg
from pipeline.shapes.procedural import generate_shape

RESULTS = RESULT_FOLDER / "figures.md"


def alignment_check(store_path: Path, source: dict) -> dict:
    """Each figure's recovered rotation against the turn the generator gave it (about the vertical)."""
    errors, found, spurious = {}, 0, 0
    records = store.list_records(store_path, "shapes")
    for index in range(source["count"]):
        sid = f"figure_{index:04d}"
        turn = generate_shape("figure", index, source["seed"]).metadata["params"]["turn_deg"]
        rotation = np.asarray(records[sid]["rotation"])
        true = Rotation.from_euler("y", turn, degrees=True).as_matrix()
        if turn:
            errors[sid] = rotation_angle_deg(rotation @ true)
            found += errors[sid] < 15.0
        else:
            spurious += rotation_angle_deg(rotation) > 0.5
    median = float(np.median(list(errors.values()))) if errors else 0.0
    return {
        "turned": len(errors),
        "found": int(found),
        "spurious": int(spurious),
        "max_error": max(errors.values(), default=0.0),
        "median_error": median,
    }


def plot_curves(record: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.6), dpi=110)
    names = {"canonical": "ShapeFlow, canonical space", "original": "nearest neighbour, original space"}
    for key, style in (("canonical", "-"), ("original", "--")):
        curve = record[key]["curve"]
        ax.plot(curve["threshold"], curve["share"], style, label=f"{names[key]} (mean {record[key]['mean_error']:.3f})")
    ax.set_xlabel("error (share of the target's bounding-box diagonal)")
    ax.set_ylabel("share of vertices within")
    ax.set_xlim(0, max(record["canonical"]["curve"]["threshold"]))
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title("demo_figures: cumulative correspondence error", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=None, help="training steps (default: the catalog's)")
    parser.add_argument("--keep", default=None, help="copy the run's catalog file and data root here (a new folder)")
    parser.add_argument(
        "--recipe",
        default=None,
        type=json.loads,
        help='JSON {"train": {...}, "flow": {...}}: merged into the catalog\'s train: section',
    )
    parser.add_argument("--results", default=str(RESULTS), help=f"the Markdown file written (default {RESULTS})")
    args = parser.parse_args()
    results = Path(args.results).absolute()
    entry = catalog_entry("demo_figures")
    for part, overrides in (args.recipe or {}).items():
        entry["train"][part] = {**entry["train"].get(part, {}), **overrides}
    with tempfile.TemporaryDirectory() as tmp:
        catalog = catalog_file(Path(tmp), "demo_figures", entry)
        steps = ("--steps", str(args.steps)) if args.steps else ()
        run, wall = run_catalog(catalog, "demo_figures", Path(tmp) / "run.json", *steps)
        store_path = Path(tmp) / "data" / "02_store" / "demo_figures.zarr"
        aligned = alignment_check(store_path, entry["source"])
        errors = json.loads((Path(tmp) / "data" / "05_reports" / "demo_figures" / "correspondence.json").read_text())
        if args.keep:
            shutil.copytree(tmp, args.keep, symlinks=True)
    s = run["summaries"]
    best, sms = s["train"].get("best") or {}, s["correspond"]["sms"]
    canonical, original = errors["canonical"], errors["original"]
    ratio = canonical["mean_error"] / original["mean_error"]
    gain = sms["canonical"]["mean"] - sms["baseline"]["mean"]
    curves = results.with_name(results.stem + "_curves.png")
    plot_curves(errors, curves)
    lines = [
        f"`python bench/bench_figures.py{f' --steps {args.steps}' if args.steps else ''}"
        f"{f' --recipe {json.dumps(args.recipe)!r}' if args.recipe else ''}` ({platform.machine()}, "
        f"{os.cpu_count()} cores, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}, "
        f"{time.strftime('%Y-%m-%d')}): `shapeflow run demo_figures` on a fresh data root, "
        f"**{wall:.0f} s** end to end (server start and cluster included; train {s['train']['stage_seconds']:.0f} s, "
        f"{s['train'].get('steps')} steps of the `{entry['train']['preset']}` preset"
        f"{', with the recipe above' if args.recipe else ''}).",
        "",
        f"- {entry['source']['count']} figures of one connectivity ({s['preprocess']['listed']} listed, "
        f"{len(s['preprocess']['failed'])} failed); "
        f"trained on {s['train'].get('trained_on')}, {s['train'].get('held_out')} held out (and then canonicalised "
        "and mapped like the others); held-out Chamfer through the hub "
        f"{best.get('ratio', float('nan')):.3f} x the identity map's.",
        f"- alignment: {aligned['found']} of the {aligned['turned']} figures the generator turned about the vertical "
        f"were turned back (median error {aligned['median_error']:.1f} deg, largest {aligned['max_error']:.1f} deg, "
        f"against another pose of another body); {aligned['spurious']} of the others turned.",
        "- the true map scores 0 (tests/pipeline/stages/test_correspond.py: one mesh under rigid motions and a warp).",
        "",
        "| map | mean error | within 2% | within 5% | within 10% | SMS (200 pairs) |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, e, score in (
        ("nearest neighbour, original space", original, sms["baseline"]["mean"]),
        ("ShapeFlow, canonical space", canonical, sms["canonical"]["mean"]),
    ):
        within = " | ".join(f"{e['within'][t]:.3f}" for t in ("0.02", "0.05", "0.1"))
        lines.append(f"| {name} | {e['mean_error']:.4f} | {within} | {score:.3f} |")
    lines += [
        "",
        f"Error: distance from the matched vertex to the true one, as a share of the target's bounding-box diagonal, "
        f"over every vertex of {canonical['pairs']} random pairs both ways ({canonical['n']:,} maps of a vertex). "
        f"Canonical / original mean error **{ratio:.2f}** (the goal: at most 0.5); SMS canonical - original "
        f"**{gain:+.3f}** (the goal: +0.10 or more).",
        "",
        f"![cumulative correspondence error]({curves.relative_to(ROOT) if curves.is_relative_to(ROOT) else curves})",
    ]
    write_table(results, lines)


if __name__ == "__main__":
    main()
