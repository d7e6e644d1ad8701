"""Data-parallel training: steps/s and scaling efficiency for 1 and 2 ranks (gloo on the CPU), and on GPUs
when there are any.

    python bench/bench_distributed.py [--steps 40] [--warmup 5] [--out bench/results/distributed.md]

Every configuration trains the light preset (rk4 x4, the fused CPU engine) on the same synthetic shapes,
launched by `pipeline.data_parallel.launch` (torchrun; one rank is the one-process loop under it), one
thread per rank; steps/s is measured on rank 0's progress lines after `--warmup` steps, so process start,
rendezvous and the first step are left out. Strong scaling: the same global batch (8 pairs, the light
default) on 1 and 2 ranks; weak scaling: 8 pairs per rank. Efficiency = steps/s on N ranks /
(N x steps/s on 1 rank with the same global batch) for strong scaling, and t(1 rank, 8 pairs) /
t(N ranks, 8 N pairs) for weak scaling. For reference, one process with 2 threads (what a user on this
machine runs) is measured in this process. With CUDA present the paper preset's step time is measured on
1 GPU and on every GPU (nccl); without, the file says so. Runs are one after another, never at once.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from pipeline.data_parallel import launch
from shapeflow_model import FlowConfig, TrainConfig, train_deformation_space


def shapes(count: int = 24, points: int = 4096, seed: int = 0) -> dict[str, np.ndarray]:
    """Ellipsoid-like shapes with bumps (the step cost depends on the sizes, not on the shapes)."""
    rng = np.random.default_rng(seed)
    out = {}
    for k in range(count):
        v = rng.normal(size=(points, 3))
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        axes = rng.uniform(0.15, 0.45, size=3)
        bump = 1 + 0.1 * np.sin(rng.integers(1, 5) * np.arctan2(v[:, 1], v[:, 0]))
        out[f"s{k:02d}"] = (v * axes * bump[:, None]).astype(np.float32)
    return out


def config(preset: str, steps: int, pairs: int, device: str) -> tuple[TrainConfig, FlowConfig]:
    cfg = TrainConfig.preset(
        preset, steps=steps, batch_pairs=pairs, val_every=0, val_fraction=0.0, checkpoint_every=10**9, device=device
    )
    return cfg, FlowConfig.preset(preset)


def measure(data, preset: str, ranks: int, pairs: int, steps: int, warmup: int, threads: int, device: str = "cpu"):
    """Steady-state steps/s of one configuration (rank 0's step times after `warmup` steps)."""
    cfg, flow = config(preset, steps, pairs, device)
    stamps: dict[int, float] = {}

    def progress(step: int, loss: float, val) -> None:
        stamps[step] = time.perf_counter()

    with tempfile.TemporaryDirectory(prefix="bench-ddp-") as out:
        if ranks == 0:  # this process, `threads` threads: the path a user on one machine takes
            before = torch.get_num_threads()
            torch.set_num_threads(threads)
            try:
                train_deformation_space(data, cfg, flow, out, resume=False, progress=progress)
            finally:
                torch.set_num_threads(before)
        else:
            old = os.environ.get("OMP_NUM_THREADS")
            os.environ["OMP_NUM_THREADS"] = str(threads)  # the ranks' threads (launch passes its environment on)
            try:
                launch(data, cfg, flow, out, ranks, resume=False, progress=progress)
            finally:
                if old is None:
                    del os.environ["OMP_NUM_THREADS"]
                else:
                    os.environ["OMP_NUM_THREADS"] = old
    t = [stamps[s] for s in range(warmup, steps + 1)]
    return (len(t) - 1) / (t[-1] - t[0])


def machine() -> list[str]:
    cpu = platform.processor() or platform.machine()
    try:
        names = [
            ln.split(":", 1)[1].strip()
            for ln in Path("/proc/cpuinfo").read_text().splitlines()
            if ln.startswith("model name")
        ]
        cpu = names[0] if names else cpu
    except OSError:
        pass
    try:
        mem = int(Path("/proc/meminfo").read_text().split()[1]) / 2**20
    except (OSError, ValueError, IndexError):
        mem = float("nan")
    gpus = [torch.cuda.get_device_name(k) for k in range(torch.cuda.device_count())]
    return [
        f"- machine: {cpu}, {os.cpu_count()} logical cores, {mem:.0f} GiB; {platform.system()} "
        f"{platform.release()}; Python {platform.python_version()}, torch {torch.__version__}",
        f"- GPUs: {', '.join(gpus) if gpus else 'none visible'}",
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--out", default="bench/results/distributed.md")
    args = ap.parse_args()
    data = shapes()
    load_before = os.getloadavg()
    started = time.strftime("%Y-%m-%d %H:%M:%S")
    rows = []  # (label, ranks, threads per rank, global pairs, steps/s)
    for label, ranks, threads, pairs in (
        ("1 rank (torchrun)", 1, 1, 8),
        ("2 ranks, gloo", 2, 1, 8),
        ("1 process, 2 threads (no torchrun)", 0, 2, 8),
        ("1 rank (torchrun)", 1, 1, 16),
        ("2 ranks, gloo", 2, 1, 16),
    ):
        sps = measure(data, "light", ranks, pairs, args.steps, args.warmup, threads)
        rows.append((label, ranks, threads, pairs, sps))
        print(f"{label:36s} pairs {pairs:3d}: {sps:.3f} steps/s", flush=True)
    load_after = os.getloadavg()
    base = {pairs: sps for label, ranks, _, pairs, sps in rows if ranks == 1}
    lines = [
        "# Data-parallel training: steps/s and scaling (bench/bench_distributed.py)",
        "",
        *machine(),
        f"- run {started}, `nice -n 10 python bench/bench_distributed.py --steps {args.steps} --warmup "
        f"{args.warmup}`, once; load average (1, 5, 15 min) before {tuple(round(x, 2) for x in load_before)}, "
        f"after {tuple(round(x, 2) for x in load_after)}",
        "- light preset (latent 32, 3 x 64 ELU, rk4 x4, fused CPU engine), 512 points per shape, 24 synthetic "
        "shapes of 4096 points; steps/s from rank 0's step times, steps "
        f"{args.warmup}..{args.steps} (process start, rendezvous and the first steps excluded); one thread per rank",
        "",
        "| configuration | ranks | threads / rank | global pairs | pairs / rank | steps/s | s / step | "
        "speedup (vs 1 rank, same global batch) | strong-scaling efficiency |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for label, ranks, threads, pairs, sps in rows:
        n = max(ranks, 1)
        speedup = sps / base[pairs]
        eff = f"{speedup / n:.0%}" if ranks == 2 else ""
        cells = [label, n, threads, pairs, pairs // n, f"{sps:.3f}", f"{1 / sps:.3f}", f"{speedup:.2f}", eff]
        lines.append("| " + " | ".join(map(str, cells)) + " |")
    weak = next(sps for _, ranks, _, pairs, sps in rows if ranks == 2 and pairs == 16) / base[8]
    lines += [
        "",
        f"Weak scaling (8 pairs per rank): steps/s of 2 ranks at 16 pairs / 1 rank at 8 pairs = {weak:.0%}. "
        "Efficiency = speedup / ranks; the 2-thread row is one ordinary process (no torchrun, no process group).",
    ]
    if max(load_before) > (os.cpu_count() or 1) / 2:
        lines.append(
            "The machine was shared with other work during this run (load average above half its cores): the "
            "figures are indicative; rerun on a quiet machine for firm ones."
        )
    lines += ["", "## GPU", ""]
    if torch.cuda.is_available():
        n = torch.cuda.device_count()
        for ranks in sorted({1, n}):
            sps = measure(data, "paper", ranks, 16 * ranks, 12, 3, 1, device="cuda")
            lines.append(
                f"- paper preset, 16 pairs per GPU, {ranks} GPU(s) (nccl): {sps:.3f} steps/s, {1 / sps:.2f} s / step"
            )
    else:
        lines.append(
            "- No GPU was visible to this run: no GPU figure. The nccl path (one rank per GPU, device "
            "cuda:LOCAL_RANK) has not been measured here; this benchmark measures it where CUDA is "
            "present (the paper preset, 16 pairs per GPU, on 1 GPU and on all of them)."
        )
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
