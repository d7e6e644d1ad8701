"""The paper's pose-interpolation experiment on the built-in articulated figure: volume along the way.

    python bench/experiment_pose.py [--steps 1000] [--vertices 128] [--edges 32] [--max-seconds 160] [--out FILE.md]

Trains the three flow variants of the paper (unconstrained, divergence-free, divergence-free + edge loss
2.0) on the two built-in poses with the paper's settings (n_f 16, ELU, Adam 2e-3, RK4, 5 supervised frames,
vertex-to-vertex L2), with a random subset of vertices and edges per step so that a CPU run stays short,
then measures the enclosed volume ratio of 21 in-between frames against the first pose for linear
interpolation and each variant. Writes the table (paper figures beside ours) to bench/results/pose.md and
the frames, plot and JSON to --frames-dir (default: a temporary folder).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # spinning OpenMP threads stall on a busy machine

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.shapes.figure import built_in_pose_pair  # noqa: E402
from pipeline.stages.interpolate import plot_volume_curves, write_frames  # noqa: E402
from shapeflow_model.pose import (  # noqa: E402
    VARIANTS,
    PoseConfig,
    interpolate,
    linear_interpolation,
    summarise_sequence,
    train_pose_flow,
    volume_table,
)

RESULTS = Path(__file__).resolve().parent / "results" / "pose.md"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000, help="training steps per variant (paper: 1000)")
    parser.add_argument("--vertices", type=int, default=128, help="vertices drawn per step")
    parser.add_argument("--edges", type=int, default=32, help="edges drawn per step (edge-loss variant)")
    parser.add_argument("--max-seconds", type=float, default=160.0, help="wall-clock budget per variant")
    parser.add_argument("--faces", type=int, default=4000, help="face count of the built-in figure")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--frames-dir", type=Path, default=None)
    args = parser.parse_args()
    t_all = time.perf_counter()
    a, b, faces = built_in_pose_pair(args.faces)
    frames = np.stack([a, b])
    frames_dir = args.frames_dir or Path(tempfile.mkdtemp(prefix="sf-pose-"))

    lin = linear_interpolation(frames, 21)
    rows = {"linear": summarise_sequence(None, frames, faces, lin)}
    write_frames(frames_dir / "linear", lin[1], faces)
    curves = {}
    for variant in VARIANTS:
        cfg = PoseConfig.preset(
            variant,
            steps=args.steps,
            vertices_per_step=args.vertices,
            edges_per_step=args.edges,
            max_seconds=args.max_seconds,
            device="cpu",
        )
        result = train_pose_flow(frames, faces, cfg)
        seq = interpolate(result, frames, 21, cfg.steps_per_frame)
        row = summarise_sequence(seq, frames, faces)
        row.update(seconds=result.seconds, steps=result.steps_done, fit=float(np.mean(result.fit_losses[-20:])))
        rows[variant] = row
        curves[variant] = {"losses": result.losses[::10]}
        write_frames(frames_dir / variant, seq.blended, faces)
        print(
            f"{variant}: {result.steps_done} steps in {result.seconds:.0f} s, fit {row['fit']:.4f}, "
            f"ratio {row['min']:.4f}..{row['max']:.4f}, "
            f"one-sided {row['one_sided_min']:.5f}..{row['one_sided_max']:.5f}",
            flush=True,
        )
    plot_volume_curves(rows, frames_dir / "volume_ratio.png", "Volume along the interpolation (built-in figure)")
    (frames_dir / "volume.json").write_text(json.dumps({"methods": rows, "training": curves}, indent=1))

    vol_b = float(np.asarray(rows["linear"]["ratios"])[-1])
    machine = f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}"
    steps = ", ".join(f"{v} {rows[v]['steps']} steps / {rows[v]['seconds']:.0f} s" for v in VARIANTS)
    lines = [
        "# Pose interpolation: enclosed volume along the interpolation (the paper's human experiment, our figure)",
        "",
        f"`python bench/experiment_pose.py --steps {args.steps} --vertices {args.vertices} --edges {args.edges} "
        f"--max-seconds {args.max_seconds:g}` on {machine}, {time.strftime('%Y-%m-%d')}; whole run "
        f"{time.perf_counter() - t_all:.0f} s.",
        "",
        f"- Key frames: the built-in articulated figure (`built_in_pose_pair({args.faces})`: {len(a)} vertices, "
        f"{len(faces)} faces), arms down / arms raised with a step forward (about 115 degrees of arm swing). "
        f"Pose B's own volume is {vol_b:.4f} x pose A's (skinning), so no volume-conserving map can end exactly "
        "on B.",
        "- Paper settings: n_f 16 (widths 256-128-64-32-16), ELU, Adam 2e-3, RK4 (one step between the 5 "
        "supervised frames), vertex-to-vertex L2 to the linear interpolation, edge-loss weight 2.0 for the last "
        f"variant; per step {args.vertices} random vertices and {args.edges} random edges (the paper used "
        "every SMPL vertex); coordinates scaled to a frame of extent 8 (the reference code scaled SMPL by 5); "
        f"at most {args.steps} steps or {args.max_seconds:g} s per variant: {steps}.",
        "- ratio: enclosed volume of the paper's averaged frame (Phi_0a(X_0) + Phi_1a(X_1)) / 2 over pose A's, "
        "at 21 values of a (one RK4 step between evaluated frames). one-sided: each single flow map (X_0 "
        "deformed to z_a, X_1 deformed to z_a) against its own source: what a divergence-free flow conserves "
        "by construction. key-frame error: mean vertex distance of the averaged frames at a = 0, 1 to the key "
        "frames (figure height ~0.9). edge change: mean relative edge-length change against pose A.",
        "",
        volume_table(rows),
        "Volume ratio of the averaged frames at a = 0, 0.25, 0.5, 0.75, 1:",
        "",
        "| method | " + " | ".join(f"a={x:g}" for x in (0, 0.25, 0.5, 0.75, 1)) + " |",
        "|---|" + "---:|" * 5,
    ]
    for name, row in rows.items():
        r = np.asarray(row["ratios"])
        lines.append(f"| {name} | " + " | ".join(f"{r[i]:.4f}" for i in (0, 5, 10, 15, 20)) + " |")
    lines += ["", f"Frames, plot (volume_ratio.png) and JSON: {frames_dir}"]
    text = "\n".join(lines) + "\n"
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
