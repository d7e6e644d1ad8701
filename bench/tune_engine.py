"""Tune the fused engine's register blocks per target, by measurement on this CPU.

    python bench/tune_engine.py [--target avx2] [--rounds 5] [--threads 1] [--out FILE]

Builds the engine for the target with each candidate block shape (TILE points per tile, PB points by NB
vectors of outputs per register block of the dense products, RB rows per weight-gradient block) and tape
(kept by the forward for the backward, or solved again by the backward per tile) and times
the training step's solves on each, interleaved round by round in one process, at one thread by default
and in CPU seconds of that thread (so that other work on the machine barely moves the figures): the light preset's pair
solve (8 pairs both ways = 16 trajectories x 512 points, rk4 x 4 per leg, two legs) with the squared
Chamfer and its backward, as `bench/bench_train.py compare` runs it (without Adam). Medians; the fastest
shape is what `shapeflow_model.fused.TARGETS` should carry for the target on CPUs like this one. The table
goes to bench/results/engine_tuning_TARGET.md (one per target: a figure measured on one CPU is about that
CPU).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np
import torch

from shapeflow_model import Deformer, FlowConfig, chamfer, fused

# (TILE, PB, NB, RB, keep tape): TILE a multiple of PB; the dense blocks hold PB x NB accumulators
CANDIDATES = [
    (16, 4, 4, 4, False),
    (16, 4, 4, 4, True),
    (16, 4, 2, 4, False),
    (16, 4, 2, 4, True),
    (16, 2, 4, 4, True),
    (16, 8, 1, 4, True),
    (24, 6, 2, 4, True),
    (24, 3, 4, 4, True),
    (32, 4, 2, 4, True),
    (16, 4, 2, 8, True),
]


def step(model: Deformer, cfg: FlowConfig, g: torch.Generator) -> float:
    xs = torch.rand(16, 512, 3, generator=g) - 0.5
    zs = torch.randn(16, cfg.latent_size, generator=g) * 0.3
    zd = torch.cat((zs[8:], zs[:8]))
    tg = torch.cat((xs[8:], xs[:8]))
    clock = time.thread_time if torch.get_num_threads() == 1 else time.perf_counter  # CPU time of one thread
    start = clock()
    loss = chamfer(model.pair(xs, zs, zd), tg, "squared").mean()
    loss.backward()
    return clock() - start


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--target", default=None, help="default: the best this CPU runs")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument(
        "--threads", type=int, default=1, help="1: CPU time of this thread, robust to other load; more: wall time"
    )
    ap.add_argument("--out", help="default: bench/results/engine_tuning_TARGET.md")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    base = fused.target_named(args.target) if args.target else fused.active_target()
    cc = fused._compiler()
    cfg = FlowConfig.preset("light")
    model = Deformer(cfg, generator=torch.Generator().manual_seed(1))
    variants = {}
    for tile, pb, nb, rb, keep in CANDIDATES:
        if base.vl * nb > 64 or tile % pb:
            continue
        v = dataclasses.replace(base, tile=tile, pb=pb, nb=nb, rb=rb, keep_tape=keep)
        variants[(tile, pb, nb, rb, keep)] = fused._load(fused._build(cc, v), v)
    times: dict = {k: [] for k in variants}
    g = torch.Generator().manual_seed(0)
    with fused.using_target(base.name):
        for r in range(args.rounds):
            for k, lib in variants.items():
                fused._libs[base.name] = lib
                with fused.forced(True):
                    times[k] += [step(model, cfg, g) for _ in range(3)]
            best = min(times, key=lambda k: np.median(times[k]))
            print(f"round {r + 1}/{args.rounds}: best so far {best}: {np.median(times[best]):.4f} s", flush=True)
    fused._libs.pop(base.name, None)
    rows = sorted(times, key=lambda k: np.median(times[k]))
    lines = [
        f"# Engine block shapes for the {base.name} target (bench/tune_engine.py)",
        "",
        f"`python bench/tune_engine.py --target {base.name} --rounds {args.rounds} --threads "
        f"{torch.get_num_threads()}` on {fused.cpu_model()} ({base.about}), {time.strftime('%Y-%m-%d')}: "
        f"{'CPU' if torch.get_num_threads() == 1 else 'wall'} seconds of the training step's solves and Chamfer "
        "backward (16 x 512 points, rk4 x 4, two legs), "
        f"medians of {3 * args.rounds}.",
        "",
        "| TILE | PB | NB | RB | tape | s / step |",
        "|---:|---:|---:|---:|---|---:|",
    ]
    lines += [
        f"| {k[0]} | {k[1]} | {k[2]} | {k[3]} | {'kept' if k[4] else 'solved again'} | {np.median(times[k]):.4f} |"
        for k in rows
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    out = Path(args.out or Path(__file__).parent / "results" / f"engine_tuning_{base.name}.md")
    out.write_text(text)
    print(f"written to {out}")


if __name__ == "__main__":
    main()
