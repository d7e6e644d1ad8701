"""The paper's reconstruction experiment on held-out built-in chairs (Table 1 metrics, OccNet conventions).

    python -m experiments.reconstruction [--train 32] [--test 8] [--minutes 3] [--work DIR] [--out FILE] [--append]

Through the command line, on a catalog file of its own in WORK/reconstruction: `shapeflow run` preprocesses
`--train` procedural chairs (seed 0) and trains the light preset on them for a few minutes (nothing held
out); `shapeflow preprocess` prepares `--test` other chairs (seed 1, never seen); `shapeflow reconstruct
--heldout`, once with latent retrieval (the paper) and once with fit retrieval (every template deformed),
reconstructs each of them from 300 surface points + Gaussian noise (sigma 0.005 on the unit cube, as the
reference code; the paper text says 0.05) as a complete mesh, with and without fine-tuning, and scores it
beside two undeformed baselines (the nearest training shape in latent space; the one nearest the input points
by Chamfer) with OccNet's metrics. This module only reads the two runs' metrics.json and writes the table.
A rerun with the same settings reuses the preprocessed shapes and the trained model.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
import yaml

from experiments.common import experiment_parser, machine, parse, shapeflow, today, work, write_result

LABELS = {
    "fit_ft": "ShapeFlow, fit retrieval, fine-tuned",
    "fit": "ShapeFlow, fit retrieval, no fine-tuning",
    "latent_ft": "ShapeFlow, latent retrieval (the paper), fine-tuned",
    "latent": "ShapeFlow, latent retrieval (the paper), no fine-tuning",
    "retrieval": "Retrieval only (nearest training shape in latent space, undeformed)",
    "nearest_chamfer": "Nearest training shape to the input points by Chamfer (undeformed)",
}
SHORT = {
    "fit_ft": "fit + ft",
    "fit": "fit",
    "latent_ft": "latent + ft",
    "latent": "latent",
    "retrieval": "retrieval only",
    "nearest_chamfer": "nearest by Chamfer",
}
#: (our method, the retrieval run, the stage's method name in that run's metrics.json)
FROM_RUNS = (
    ("fit_ft", "fit", "shapeflow_finetuned"),
    ("fit", "fit", "shapeflow"),
    ("latent_ft", "latent", "shapeflow_finetuned"),
    ("latent", "latent", "shapeflow"),
    ("retrieval", "latent", "retrieval"),
    ("nearest_chamfer", "latent", "nearest_chamfer"),
)
PREPROCESS = {"simplify_ratio": 0.1, "n_surface": 16384, "n_occupancy": 100_000}


def write_catalog(folder: Path, n_train: int, n_test: int, minutes: float, embed_iterations: int) -> Path:
    """The experiment's catalog file: `train` (seed 0, the light preset for `minutes`) and `heldout` (seed 1)."""
    train = {"steps": 100_000, "max_seconds": minutes * 60, "val_fraction": 0.0, "checkpoint_every": 100_000}
    catalogs = {
        "train": {
            "source": {"kind": "procedural", "family": "chair", "count": n_train, "seed": 0},
            "preprocess": PREPROCESS,
            "train": {"preset": "light", "train": train},
            "reconstruct": {"embed_iterations": embed_iterations},
        },
        "heldout": {
            "source": {"kind": "procedural", "family": "chair", "count": n_test, "seed": 1},
            "preprocess": PREPROCESS,
        },
    }
    path = folder / "data_catalog.yaml"
    folder.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump({"data_root": "data", "catalogs": catalogs}, sort_keys=False))
    return path


def best_template(observation: dict) -> str:
    """The template of the reconstruction kept for an observation (its best fit to the input points)."""
    return min(observation["ranking"], key=lambda c: c["fit_chamfer_l1"])["template"]


def main(argv: list[str] | None = None) -> None:
    from pipeline.stages.reconstruct import summary_table

    parser = experiment_parser(__doc__, "reconstruction.md")
    parser.add_argument("--train", type=int, default=32, help="training chairs (seed 0)")
    parser.add_argument("--test", type=int, default=8, help="held-out chairs (seed 1)")
    parser.add_argument("--minutes", type=float, default=3.0, help="training wall-clock budget")
    parser.add_argument("--embed-iterations", type=int, default=30, help="embedding Adam steps (paper: 30)")
    parser.add_argument("--workers", type=int, default=2, help="preprocessing workers")
    parser.add_argument("--append", action="store_true", help="append this run's section to --out")
    args = parse(parser, argv)
    started = time.perf_counter()
    folder = work("reconstruction")
    catalog = str(write_catalog(folder, args.train, args.test, args.minutes, args.embed_iterations))
    given = ("--catalog-file", catalog)
    summary = folder / "train.json"
    workers = ("--workers", str(args.workers))
    shapeflow(
        "run", "train", *given, "--stages", "preprocess,train", *workers, "--summary-json", str(summary), cwd=folder
    )
    shapeflow("preprocess", "heldout", *given, *workers, cwd=folder)
    records = {}
    for retrieval in ("latent", "fit"):
        out = folder / f"reconstruct-{retrieval}"
        shutil.rmtree(out, ignore_errors=True)  # the stage would keep an earlier run beside it
        shapeflow(
            "reconstruct",
            "train",
            *given,
            "--heldout",
            "heldout",
            "--retrieval",
            retrieval,
            "--out",
            str(out),
            cwd=folder,
        )
        records[retrieval] = json.loads((out / "metrics.json").read_text())
    trained = json.loads(summary.read_text())["summaries"]["train"]

    observations = {r: rec["observations"] for r, rec in records.items()}
    ids = list(observations["latent"])
    per_method = {m: [observations[run][o]["scores"][name] for o in ids] for m, run, name in FROM_RUNS}
    seconds = {
        m: float(np.mean([observations[run][o]["seconds"][name] for o in ids]))
        for m, run, name in FROM_RUNS
        if name.startswith("shapeflow")
    }
    table = summary_table(per_method, seconds, LABELS)
    steps = f"{trained['steps']} steps in {trained['train_seconds']:.0f} s" if trained.get("trained") else "reused"
    lines = [
        "# Reconstruction from sparse noisy points (the paper's Table 1 task, our data)",
        "",
        f"`python -m experiments.reconstruction --train {args.train} --test {args.test} --minutes {args.minutes:g} "
        f"--embed-iterations {args.embed_iterations}` (`shapeflow run`, `shapeflow reconstruct --heldout`) on "
        f"{machine()}, {today()}; whole run {time.perf_counter() - started:.0f} s.",
        "",
        f"- Data: {args.train} built-in procedural chairs (seed 0) to train on, {args.test} others (seed 1) held "
        "out (never trained on), preprocessed by `shapeflow preprocess`.",
        f"- Model: the `light` preset (3 x 64 ELU, latent 32, rk4 x 4), trained {steps} (time budget "
        f"{args.minutes:g} min, nothing held out).",
        f"- Input: {records['latent']['observation']['n_points']} surface points + Gaussian noise sigma "
        f"{records['latent']['observation']['noise']} on the unit cube (the reference code's sigma; the paper "
        "text says 0.05). Output: a complete mesh.",
        f"- ShapeFlow: embed ({args.embed_iterations} Adam steps), retrieve 5 training shapes, either nearest in "
        "latent space (the paper) or by fit (every template deformed to the embedded latent, the 5 nearest the "
        "input points by Chamfer-L1 kept); optionally fine-tune on them; deform the 5 templates; the one nearest "
        "the input points (Chamfer-L1) wins.",
        "- Metrics: OccNet's (`pipeline.metrics.evaluate_mesh`): 100,000 points on each surface, IoU on the "
        "uniform occupancy points of the padded cube; means over the held-out shapes. s / shape: wall time per "
        "shape, the embedding's batch time shared out. The reference code took about 9.4 minutes per shape on a "
        "GPU (one process per shape).",
        "",
        table,
        "Per shape (Chamfer-L1 x10 / IoU; templates chosen by fit + ft, latent + ft, nearest latent, nearest by "
        "Chamfer, and whether the last is among the 5 latent neighbours):",
        "",
        "| shape | fit + ft | latent + ft | nearest latent | nearest Chamfer (in top 5) | "
        + " | ".join(SHORT[m] for m in per_method)
        + " |",
        "|---|---|---|---|---|" + "---:|" * len(per_method),
    ]
    found = 0
    for k, oid in enumerate(ids):
        latent, fit = observations["latent"][oid], observations["fit"][oid]
        near = latent["nearest_chamfer_template"]
        inside = near in latent["retrieved"]
        found += inside
        cells = [f"{per_method[m][k]['chamfer_l1_x10']:.3f} / {per_method[m][k]['iou']:.3f}" for m in per_method]
        lines.append(
            f"| {oid} | {best_template(fit)} | {best_template(latent)} | {latent['nearest_latent_template']} | "
            f"{near} ({'yes' if inside else 'no'}) | " + " | ".join(cells) + " |"
        )
    lines += [
        "",
        f"Latent retrieval: the Chamfer-nearest training shape is among the top-5 latent neighbours for {found} of "
        f"{len(ids)} shapes.",
    ]
    text = "\n".join(lines) + "\n"
    if args.append and args.out.is_file():
        text = args.out.read_text() + "\n" + text.replace("# Reconstruction", "## Another run: reconstruction", 1)
    write_result(args.out, text)


if __name__ == "__main__":
    main()
