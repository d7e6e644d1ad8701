"""The paper's pose-interpolation experiment on the built-in articulated figure: volume along the way.

    python -m experiments.pose [--steps 1000] [--vertices 128] [--edges 32] [--max-seconds 160] [--work DIR]

Runs `shapeflow interpolate` (the three flow variants of the paper: unconstrained, divergence-free,
divergence-free + edge loss 2.0, with the paper's settings: n_f 16, ELU, Adam 2e-3, RK4, 5 supervised frames,
vertex-to-vertex L2; a random subset of vertices and edges per step so that a CPU run stays short) on the two
built-in poses, into WORK/pose, then writes its volume ratios (paper figures beside ours) and the averaged
frames at five points of the way to experiments/results/pose.md.
"""

from __future__ import annotations

import json
import time

import numpy as np

from experiments.common import ROOT, experiment_parser, machine, parse, shapeflow, shown, today, work, write_result

HEADER = """\
- Paper settings: n_f 16 (widths 256-128-64-32-16), ELU, Adam 2e-3, RK4 (one step between the 5 \
supervised frames), vertex-to-vertex L2 to the linear interpolation, edge-loss weight 2.0 for the last \
variant; per step {vertices} random vertices and {edges} random edges (the paper used every SMPL vertex); \
coordinates scaled to a frame of extent 8 (the reference code scaled SMPL by 5); at most {steps} steps or \
{seconds:g} s per variant: {done}.
- ratio: enclosed volume of the paper's averaged frame (Phi_0a(X_0) + Phi_1a(X_1)) / 2 over pose A's, at 21 \
values of a (one RK4 step between evaluated frames). one-sided: each single flow map (X_0 deformed to z_a, X_1 \
deformed to z_a) against its own source: what a divergence-free flow conserves by construction. key-frame \
error: mean vertex distance of the averaged frames at a = 0, 1 to the key frames (figure height ~0.9). edge \
change: mean relative edge-length change against pose A."""


def main(argv: list[str] | None = None) -> None:
    from shapeflow_model import volume_table

    parser = experiment_parser(__doc__, "pose.md")
    parser.add_argument("--steps", type=int, default=1000, help="training steps per variant (paper: 1000)")
    parser.add_argument("--vertices", type=int, default=128, help="vertices drawn per step")
    parser.add_argument("--edges", type=int, default=32, help="edges drawn per step (edge-loss variant)")
    parser.add_argument("--max-seconds", type=float, default=160.0, help="wall-clock budget per variant")
    args = parse(parser, argv)
    started = time.perf_counter()
    folder = work("pose")
    shapeflow(
        "interpolate",
        *("--out", str(folder), "--steps", str(args.steps), "--frames", "21"),
        *("--vertices-per-step", str(args.vertices), "--edges-per-step", str(args.edges)),
        *("--max-seconds", f"{args.max_seconds:g}"),
        cwd=ROOT,
    )
    record = json.loads((folder / "volume.json").read_text())
    rows = record["methods"]
    variants = [m for m in rows if m != "linear"]
    done = ", ".join(f"{v} {rows[v]['steps']} steps / {rows[v]['seconds']:.0f} s" for v in variants)
    vol_b = float(rows["linear"]["ratios"][-1])
    lines = [
        "# Pose interpolation: enclosed volume along the interpolation (the paper's human experiment, our figure)",
        "",
        f"`python -m experiments.pose --steps {args.steps} --vertices {args.vertices} --edges {args.edges} "
        f"--max-seconds {args.max_seconds:g}` (`shapeflow interpolate`) on {machine()}, {today()}; whole run "
        f"{time.perf_counter() - started:.0f} s.",
        "",
        f"- Key frames: {record['key_frames']}: arms down / arms raised with a step forward (about 115 degrees of "
        f"arm swing). Pose B's own volume is {vol_b:.4f} x pose A's (skinning), so no volume-conserving map can "
        "end exactly on B.",
        HEADER.format(vertices=args.vertices, edges=args.edges, steps=args.steps, seconds=args.max_seconds, done=done),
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
    lines += ["", f"Frames, plot (volume_ratio.png) and JSON: {shown(folder)}"]
    write_result(args.out, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
