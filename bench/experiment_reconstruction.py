"""The paper's reconstruction experiment on held-out built-in chairs (Table 1 metrics, OccNet conventions).

    python bench/experiment_reconstruction.py [--train 32] [--test 8] [--minutes 3] [--out FILE.md] [--append]

Train the light preset for a few minutes on `--train` procedural chairs (seed 0), then reconstruct `--test`
other chairs (seed 1, never seen) from 300 surface points + Gaussian noise (sigma 0.005 on the unit cube, as
the reference code; the paper text says 0.05) as complete meshes. Methods: ShapeFlow (embedding -> top-5
retrieval -> deformation, ranked by Chamfer to the input) with and without fine-tuning, retrieving by latent
distance (the paper) or by fit (every template deformed); retrieval only (the nearest training shape in latent
space, undeformed); the training shape nearest the input points by Chamfer (undeformed). Scores: Chamfer-L1
(and x10, the paper's scale), IoU, normal consistency
(`pipeline.metrics.evaluate_mesh`, 100,000 points on each surface, IoU on the uniform occupancy points).
Everything runs in this process; no Prefect.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # spinning OpenMP threads stall on a busy machine

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.geometry import sample_surface  # noqa: E402
from pipeline.shapes.procedural import generate_shape  # noqa: E402
from pipeline.stages.preprocess import PreprocessConfig, preprocess_shape  # noqa: E402
from pipeline.stages.reconstruct import score_meshes, summary_table  # noqa: E402
from shapeflow_model import (  # noqa: E402
    FlowConfig,
    TrainConfig,
    load_model,  # noqa: E402
    nearest_to_latent,  # noqa: E402
    train_deformation_space,  # noqa: E402
)
from shapeflow_model.reconstruction import (  # noqa: E402
    ReconstructConfig,
    Template,
    embed_observations,
    nearest_by_chamfer,
    noisy_observation,
    reconstruct,
)

RESULTS = Path(__file__).resolve().parent / "results" / "reconstruction.md"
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


def build_shapes(n: int, seed: int, cfg: PreprocessConfig) -> dict:
    out = {}
    for index in range(n):
        out[f"chair_s{seed}_{index:04d}"] = preprocess_shape(generate_shape("chair", index, seed), cfg)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train", type=int, default=32, help="training chairs (seed 0)")
    parser.add_argument("--test", type=int, default=8, help="held-out chairs (seed 1)")
    parser.add_argument("--minutes", type=float, default=3.0, help="training wall-clock budget")
    parser.add_argument("--embed-iterations", type=int, default=30, help="embedding Adam steps (paper: 30)")
    parser.add_argument("--points", type=int, default=300)
    parser.add_argument("--noise", type=float, default=0.005)
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--append", action="store_true", help="append this run's section to --out")
    parser.add_argument("--work", type=Path, default=None, help="keep the checkpoint here (default: temp)")
    args = parser.parse_args()
    t_all = time.perf_counter()

    pre = PreprocessConfig(n_surface=16384, n_occupancy=100_000)
    t0 = time.perf_counter()
    train = build_shapes(args.train, 0, pre)
    test = build_shapes(args.test, 1, pre)
    t_pre = time.perf_counter() - t0
    print(f"preprocessed {len(train)} + {len(test)} chairs in {t_pre:.0f} s", flush=True)

    import tempfile

    work = args.work or Path(tempfile.mkdtemp(prefix="sf-recon-"))
    train_cfg = TrainConfig.preset(
        "light", steps=100_000, max_seconds=args.minutes * 60, val_fraction=0.0, checkpoint_every=100_000, device="cpu"
    )
    flow_cfg = FlowConfig.preset("light")
    t0 = time.perf_counter()
    result = train_deformation_space(
        {s: p.surface_points for s, p in train.items()}, train_cfg, flow_cfg, work, resume=False
    )
    t_train = time.perf_counter() - t0
    loss = result.loss_history
    print(
        f"trained {result.steps_done} steps in {t_train:.0f} s; loss {np.mean(loss[:20]):.5f} -> "
        f"{np.mean(loss[-20:]):.5f}",
        flush=True,
    )

    model, latents, _ = load_model(result.best_checkpoint, "cpu")
    train_points = {s: p.surface_points for s, p in train.items()}
    templates = {s: Template(p.vertices, p.faces, p.surface_points) for s, p in train.items()}
    observations = {
        s: noisy_observation(p.surface_points, args.points, args.noise, seed=k) for k, (s, p) in enumerate(test.items())
    }
    cfg = ReconstructConfig(embed_iterations=args.embed_iterations)
    emb = embed_observations(model, latents, train_points, observations, cfg)
    print(f"embedded {len(observations)} observations in {emb.seconds:.0f} s", flush=True)
    runs = {}
    for name, retrieval, iterations in (
        ("fit_ft", "fit", cfg.finetune_iterations),
        ("fit", "fit", 0),
        ("latent_ft", "latent", cfg.finetune_iterations),
        ("latent", "latent", 0),
    ):
        t0 = time.perf_counter()
        run_cfg = cfg.replace(retrieval=retrieval, finetune_iterations=iterations)
        runs[name] = reconstruct(model, latents, train_points, templates, observations, run_cfg, embedding=emb)
        print(f"{name}: {time.perf_counter() - t0:.0f} s", flush=True)
    t0 = time.perf_counter()
    nearest = nearest_by_chamfer(observations, train_points)
    t_nearest = (time.perf_counter() - t0) / len(observations)

    per_method = {m: [] for m in (*runs, "retrieval", "nearest_chamfer")}
    lat_np = {s: v.cpu().numpy() for s, v in latents.items()}
    shape_rows = []
    t0 = time.perf_counter()
    for k, (sid, p) in enumerate(test.items()):
        n_uniform = int(p.stats["n_occupancy_uniform"])
        surface = sample_surface(p.vertices, p.faces, 100_000, k, source=sid)
        pts, nrm = surface.points, surface.normals
        gt = {
            "points": pts,
            "normals": nrm,
            "occ_points": p.occupancy_points[:n_uniform],
            "occ": p.occupancy[:n_uniform],
        }
        meshes = {m: (runs[m][sid].best.vertices, runs[m][sid].best.faces) for m in runs}
        first = templates[runs["latent"][sid].retrieved[0]]
        meshes["retrieval"] = (first.vertices, first.faces)
        near = templates[nearest[sid][0]]
        meshes["nearest_chamfer"] = (near.vertices, near.faces)
        scores = score_meshes(gt, meshes)
        for m in per_method:
            per_method[m].append(scores[m])
        # Where the Chamfer-nearest training shape ranks among the latent neighbours (0: nearest).
        rank = nearest_to_latent(lat_np, emb.latents[sid], len(lat_np)).index(nearest[sid][0])
        shape_rows.append(
            (
                sid,
                runs["fit_ft"][sid].best.template_id,
                runs["latent_ft"][sid].best.template_id,
                runs["latent"][sid].retrieved[0],
                nearest[sid][0],
                rank,
                scores,
            )
        )
    t_eval = time.perf_counter() - t0

    seconds = {m: float(np.mean([runs[m][s].seconds for s in observations])) for m in runs}
    seconds["retrieval"] = emb.seconds / len(observations)
    seconds["nearest_chamfer"] = t_nearest
    table = summary_table(per_method, seconds, LABELS)
    machine = (
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__} "
        f"({torch.get_num_threads()} threads)"
    )
    lines = [
        "# Reconstruction from sparse noisy points (the paper's Table 1 task, our data)",
        "",
        f"`python bench/experiment_reconstruction.py --train {args.train} --test {args.test} "
        f"--minutes {args.minutes:g} --embed-iterations {args.embed_iterations}` on {machine}, "
        f"{time.strftime('%Y-%m-%d')}; whole run "
        f"{time.perf_counter() - t_all:.0f} s.",
        "",
        f"- Data: {args.train} built-in procedural chairs (seed 0) to train on, {args.test} others (seed 1) "
        f"held out (never trained on), preprocessed as the pipeline does ({t_pre:.0f} s).",
        f"- Model: the `light` preset (3 x 64 ELU, latent 32, rk4 x 4), trained {result.steps_done} steps in "
        f"{t_train:.0f} s (time budget {args.minutes:g} min); training loss (squared Chamfer through the hub) "
        f"{np.mean(loss[:20]):.5f} -> {np.mean(loss[-20:]):.5f}.",
        f"- Input: {args.points} surface points + Gaussian noise sigma {args.noise} on the unit cube (the "
        "reference code's sigma; the paper text says 0.05). Output: a complete mesh.",
        f"- ShapeFlow: embed ({args.embed_iterations} Adam steps, lr 1e-2, from N(0, 1e-4), 4 references per step, "
        "all observations "
        f"in one batch: {emb.seconds:.0f} s for {len(observations)}); retrieve 5 training shapes, either nearest "
        "in latent space (the paper) or by fit (every template deformed to the embedded latent, the 5 nearest the "
        "input points by Chamfer-L1 kept); optionally fine-tune (30 steps, Adam 1e-3, a copy of the network + the "
        "latents) on them; deform the 5 templates; the one nearest the input points (Chamfer-L1) wins. The same "
        "embedding serves all four ShapeFlow rows.",
        "- Metrics: OccNet's (`pipeline.metrics.evaluate_mesh`): 100,000 points on each surface, IoU on the "
        "50,000 uniform occupancy points of the padded cube; means over the held-out shapes.",
        f"- s / shape: wall time per shape (the embedding's batch time shared out); scoring took "
        f"{t_eval / len(observations):.1f} s per shape (6 meshes). The reference code took about 9.4 minutes "
        "per shape on a GPU (one process per shape).",
        "",
        table,
        "Per shape (Chamfer-L1 x10 / IoU; templates chosen by fit + ft, latent + ft, nearest latent, nearest by "
        "Chamfer with its rank among the latent neighbours, 0 = nearest):",
        "",
        "| shape | fit + ft | latent + ft | nearest latent | nearest Chamfer (rank) | "
        + " | ".join(SHORT[m] for m in per_method)
        + " |",
        "|---|---|---|---|---|" + "---:|" * len(per_method),
    ]
    for sid, fit_t, lat_t, nl, nc, rank, scores in shape_rows:
        cells = [f"{scores[m]['chamfer_l1_x10']:.3f} / {scores[m]['iou']:.3f}" for m in per_method]
        lines.append(f"| {sid} | {fit_t} | {lat_t} | {nl} | {nc} ({rank}) | " + " | ".join(cells) + " |")
    ranks = [r[5] for r in shape_rows]
    lines += [
        "",
        f"Latent retrieval: the Chamfer-nearest training shape is among the top-5 latent neighbours for "
        f"{sum(r < 5 for r in ranks)} of {len(ranks)} shapes (median latent rank {int(np.median(ranks))} of "
        f"{len(train)}).",
    ]
    text = "\n".join(lines) + "\n"
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if args.append and args.out.is_file():
        text = args.out.read_text() + "\n" + text.replace("# Reconstruction", "## Another run: reconstruction", 1)
    args.out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
