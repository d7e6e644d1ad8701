"""Benchmarks of the ShapeFlow deformer: training-step cost and inference speed.

    python bench/bench_train.py speed [--full] [--out bench/results/train.md]
        Seconds per training step and NFE (forward / backward) for the light and paper presets, batch
        16 pairs x 512 points (both directions: 32 trajectories per leg), with dopri5 (1e-4), dopri5 +
        adjoint, rk4 with 5 and 10 steps; the divergence-free variant's cost as a ratio to the plain one;
        achieved GFLOP/s of a step against a large float32 matmul measured in the same run; inference
        points/second deforming 50,000 points to the hub. On a CPU the paper preset runs a reduced batch
        (1 pair, 1 step) and its per-step figures are scaled to 16 pairs (linear in points; labelled);
        --full runs it at the full batch (minutes per step on 2 cores).

    python bench/bench_train.py compare [--rounds 6] [--threads 2] [--out bench/results/train_compare_TARGET.md]
        In ONE process, interleaved round by round: the project's light training step (Deformer.pair, the
        Chamfer loss, backward, Adam: what train_deformation_space runs per step) on the path the engine's
        timing guard chose, the same step on the torch path (fused engine off) and on each engine target
        this CPU runs (avx512, avx2, baseline: what SHAPEFLOW_CPU_CAPABILITY selects), a plain torchdiffeq
        step of the same configuration written from scratch (MLP on [x, z] per point, odeint rk4 x 4 per
        leg, two legs, argmin-then-gather Chamfer, Adam: the plain step the speed target is stated
        against), and a 2048^3 matmul for the ceiling. Prints medians, the ratio, GFLOP/s and % of the
        ceiling, and the s/step of train_deformation_space itself.

    Training quality (held-out ratio, SMS gain, per recipe change): python -m experiments.ablate_train.

Thread count: torch's default (all cores) unless --threads is given.
"""

from __future__ import annotations

import argparse
import os
import platform
import random
import tempfile
import time
from pathlib import Path

# As every process of the pipeline runs (flows/environment.py QUIET_ENV): torch's OpenMP threads sleep when
# they wait instead of spinning on the cores the fused engine's threads need. Set it to ACTIVE to measure
# the other way.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from shapeflow_model import Deformer, FlowConfig, TrainConfig, chamfer, train_deformation_space  # noqa: E402
from shapeflow_model._impl.deformer import default_device  # noqa: E402  # an internal: where the model trains

SOLVERS = {
    "dopri5": {"solver": "dopri5", "rtol": 1e-4, "atol": 1e-4},
    "dopri5+adjoint": {"solver": "dopri5", "rtol": 1e-4, "atol": 1e-4, "adjoint": True},
    "rk4 x5": {"solver": "rk4", "steps": 5},
    "rk4 x10": {"solver": "rk4", "steps": 10},
}


# ------------------------------------------------------------------------------------------ FLOP model
def mlp_flops_per_point(cfg: FlowConfig) -> float:
    """Multiply-add FLOPs (x2) of one evaluation of h at one point (the products; activations excluded)."""
    dims, prev = [], 0
    for k, w in enumerate(cfg.widths):
        fed = k == 0 or cfg.skip_input
        # the latent part (Wz z) is computed once per solve, not per point: only x and hidden inputs count
        dims.append((prev + (3 if fed else 0), w))
        prev = w
    dims.append((prev, 3))
    flops = sum(2.0 * a * b for a, b in dims)
    if cfg.divergence_free:
        # three tangents through every hidden-to-hidden product and the output product
        flops += 3 * sum(
            2.0 * a * b
            for (a, b) in [(cfg.widths[k - 1], cfg.widths[k]) for k in range(1, len(cfg.widths))] + [(prev, 3)]
        )
    if cfg.symmetry_plane is not None:
        flops *= 2  # evaluated at x and at its mirror image
    return flops


def step_flops(cfg: FlowConfig, points: int, nfe_f: int, nfe_b: int) -> float:
    """FLOPs of a step: forward evaluations + backward (2x forward each; the adjoint also recomputes h)."""
    per = mlp_flops_per_point(cfg) * points
    backward = (3.0 if cfg.adjoint else 2.0) * per * nfe_b
    forward = per * (nfe_f if not cfg.adjoint else nfe_f - nfe_b)  # adjoint: nfe_f counts backward calls too
    return forward + backward


def matmul_ceiling(device: torch.device, n: int = 2048, reps: int = 5) -> float:
    a = torch.randn(n, n, device=device)
    b = torch.randn(n, n, device=device)
    a @ b
    best = float("inf")
    for _ in range(reps):
        _sync(device)
        t = time.perf_counter()
        a @ b
        _sync(device)
        best = min(best, time.perf_counter() - t)
    return 2.0 * n**3 / best / 1e9


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


# ------------------------------------------------------------------------------------------- timing
def time_training_step(
    flow_cfg: FlowConfig,
    pairs: int,
    points: int,
    steps: int,
    device: torch.device,
    seed: int = 0,
    warmup: bool = True,
) -> dict:
    """Seconds per step (best of `steps`, after one warm-up step unless `warmup` is False) and the NFE of
    the last timed step."""
    g = torch.Generator().manual_seed(seed)
    model = Deformer(flow_cfg, generator=g).to(device)
    n_shapes = max(2, 2 * pairs)
    shapes = (torch.rand(n_shapes, points, 3, generator=g) - 0.5).to(device)
    lat = torch.nn.Parameter((torch.randn(n_shapes, flow_cfg.latent_size, generator=g) * 0.1).to(device))
    opt = torch.optim.Adam([{"params": model.parameters(), "lr": 1e-3}, {"params": [lat], "lr": 1e-2}])

    def one_step() -> tuple[float, int, int]:
        i = torch.randint(n_shapes, (pairs,), generator=g)
        j = (i + 1 + torch.randint(n_shapes - 1, (pairs,), generator=g)) % n_shapes
        rows = torch.cat((i, j)).to(device)
        x = shapes[rows]
        target = torch.cat((x[pairs:], x[:pairs]))
        zs = lat[rows]
        zd = torch.cat((zs[pairs:], zs[:pairs]))
        _sync(device)
        t0 = time.perf_counter()
        model.nfe.reset()
        out = model.pair(x, zs, zd)
        loss = 2.0 * chamfer(out, target).mean()
        nfe_f = model.nfe.forward
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        _sync(device)
        return time.perf_counter() - t0, nfe_f, model.nfe.backward

    if warmup:
        one_step()  # allocations; the process-wide lazy imports are paid once in run_speed
    times, nfe = [], (0, 0)
    for _ in range(steps):
        dt, nf, nb = one_step()
        times.append(dt)
        nfe = (nf, nb)
    flops = step_flops(flow_cfg, 2 * pairs * points, *nfe)
    return {
        "seconds": min(times),
        "median": float(np.median(times)),
        "nfe_f": nfe[0],
        "nfe_b": nfe[1],
        "flops": flops,
    }


def time_inference(flow_cfg: FlowConfig, n_points: int, device: torch.device, chunk: int = 50_000) -> dict:
    from shapeflow_model import deform_points

    g = torch.Generator().manual_seed(1)
    model = Deformer(flow_cfg, generator=g).to(device).eval()
    pts = (torch.rand(n_points, 3, generator=g) - 0.5).numpy()
    lat = {"a": torch.randn(flow_cfg.latent_size, generator=g) * 0.3}
    deform_points(model, lat, pts[:1000], "a", None)  # warm-up
    model.nfe.reset()
    t = time.perf_counter()
    deform_points(model, lat, pts, "a", None, chunk=chunk)
    _sync(device)
    dt = time.perf_counter() - t
    return {"seconds": dt, "points_per_s": n_points / dt, "nfe": model.nfe.forward}


# -------------------------------------------------------------------------------------------- speed
def run_speed(args) -> str:
    device = default_device()
    ceiling = matmul_ceiling(device)
    lines = [
        "# Training-step and inference benchmark (bench/bench_train.py speed)",
        "",
        f"- device: {device} ({platform.processor() or platform.machine()}), torch {torch.__version__}, "
        f"threads {torch.get_num_threads()}",
        f"- float32 2048^3 matmul ceiling: **{ceiling:.0f} GFLOP/s** (best of 5, same run)",
        "- step = both legs of 2 x pairs trajectories (Phi_ij X_i and Phi_ji X_j), symmetric Chamfer, "
        "backward, Adam; best of the timed steps after one warm-up step",
        "- NFE f/b: right-hand-side evaluations in the forward pass / vector-Jacobian products through "
        "them in "
        "the backward pass (per step, both legs)",
        "- GFLOP/s counts only the network's matrix products (2 x multiply-adds), backward = 2 x forward "
        "(3 x for the adjoint's recomputation); divergence-free adds 3 tangents per product",
        "",
        "| preset | solver | pairs x points | s / step | NFE f / b | GFLOP/s | % of matmul |",
        "|---|---|---|---|---|---|---|",
    ]
    results = {}
    full_pairs, points = 16, 512
    time_training_step(FlowConfig(latent_size=4, widths=(8,)), 1, 16, 1, device)  # process-wide warm-up
    for preset in ("light", "paper"):
        reduced = preset == "paper" and device.type == "cpu" and not args.full
        pairs = 1 if reduced else full_pairs
        steps = 1 if preset == "paper" else args.steps
        for name, kw in SOLVERS.items():
            cfg = FlowConfig.preset(preset, **kw)
            r = time_training_step(cfg, pairs, points, steps, device, warmup=preset == "light")
            scale = full_pairs / pairs
            sec = r["seconds"] * scale
            gflops = r["flops"] / r["seconds"] / 1e9
            label = f"{full_pairs} x {points}" + (f" (scaled from {pairs} x {points})" if reduced else "")
            lines.append(
                f"| {preset} | {name} | {label} | {sec:.3f} | {r['nfe_f']} / {r['nfe_b']} | "
                f"{gflops:.1f} | {100 * gflops / ceiling:.0f}% |"
            )
            results[(preset, name)] = r
            print(lines[-1], flush=True)
    # divergence-free cost ratio (light, rk4 x5), same batch
    plain = results[("light", "rk4 x5")]
    div = time_training_step(
        FlowConfig.preset("light", divergence_free=True, solver="rk4", steps=5),
        full_pairs,
        points,
        args.steps,
        device,
    )
    sym = time_training_step(
        FlowConfig.preset("light", symmetry_plane="yz", solver="rk4", steps=5),
        full_pairs,
        points,
        args.steps,
        device,
    )
    both = time_training_step(
        FlowConfig.preset("light", divergence_free=True, symmetry_plane="yz", solver="rk4", steps=5),
        full_pairs,
        points,
        args.steps,
        device,
    )
    lines += [
        "",
        "| variant (light, rk4 x5, 16 x 512) | s / step | ratio to plain | GFLOP/s |",
        "|---|---|---|---|",
    ]
    for label, r in (
        ("plain", plain),
        ("divergence-free (curl)", div),
        ("mirror-symmetric", sym),
        ("divergence-free + symmetric", both),
    ):
        lines.append(
            f"| {label} | {r['seconds']:.3f} | {r['seconds'] / plain['seconds']:.2f} | "
            f"{r['flops'] / r['seconds'] / 1e9:.1f} |"
        )
        print(lines[-1], flush=True)
    # inference
    lines += [
        "",
        "| inference: 50,000 points to the hub | points | s | points / s | NFE |",
        "|---|---|---|---|---|",
    ]
    inf_cases = [
        ("light (rk4 x4)", FlowConfig.preset("light"), 50_000),
        ("light, dopri5 1e-4", FlowConfig.preset("light", solver="dopri5"), 50_000),
    ]
    paper_n = 50_000 if (device.type != "cpu" or args.full) else 5_000
    inf_cases.append(("paper (dopri5 1e-4, symmetric)", FlowConfig.preset("paper"), paper_n))
    for label, cfg, n in inf_cases:
        r = time_inference(cfg, n, device)
        lines.append(f"| {label} | {n:,} | {r['seconds']:.2f} | {r['points_per_s']:,.0f} | {r['nfe']} |")
        print(lines[-1], flush=True)
    if device.type == "cpu" and not args.full:
        lines += [
            "",
            "Paper preset on CPU: a 1-pair batch and 5,000 inference points (rate figures are "
            "per point and scale linearly); run with --full for the whole batch.",
        ]
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------ compare
class _PlainMLP(torch.nn.Module):
    """The plain baseline's network: nn.Linear layers on [x, z] per point (3 x 64 ELU, latent 32)."""

    def __init__(self, latent: int = 32, width: int = 64):
        super().__init__()
        self.l0 = torch.nn.Linear(3 + latent, width)
        self.l1 = torch.nn.Linear(width, width)
        self.l2 = torch.nn.Linear(width, width)
        self.out = torch.nn.Linear(width, 3)
        self.act = torch.nn.ELU()

    def forward(self, x, z):
        h = self.act(self.l0(torch.cat((x, z[:, None, :].expand(-1, x.shape[1], -1)), -1)))
        return self.out(self.act(self.l2(self.act(self.l1(h)))))


class _PlainLeg(torch.nn.Module):
    def __init__(self, net, z):
        super().__init__()
        self.net, self.z, self.scale = net, z, z.norm(dim=-1)[:, None, None]

    def forward(self, t, x):
        return self.net(x, (1 - t) * self.z) * self.scale


def _plain_chamfer(a, b):
    with torch.no_grad():
        d = (a * a).sum(-1)[:, :, None] + (b * b).sum(-1)[:, None, :] - 2 * a @ b.transpose(1, 2)
        ia, ib = d.argmin(2), d.argmin(1)
    ga = torch.gather(b, 1, ia[..., None].expand(-1, -1, 3))
    gb = torch.gather(a, 1, ib[..., None].expand(-1, -1, 3))
    return ((a - ga) ** 2).sum(-1).mean(-1) + ((b - gb) ** 2).sum(-1).mean(-1)


def run_compare(args) -> str:
    from torchdiffeq import odeint

    from shapeflow_model import fused

    pairs, n_pts, n_shapes = 8, 512, 32
    rows_per_step = 2 * pairs
    cfg = FlowConfig.preset("light")
    g = torch.Generator().manual_seed(0)
    shapes = torch.rand(n_shapes, 4096, 3, generator=g) - 0.5

    def batch():
        i = torch.randint(n_shapes, (pairs,), generator=g)
        j = (i + 1 + torch.randint(n_shapes - 1, (pairs,), generator=g)) % n_shapes
        rows = torch.cat((i, j))
        idx = torch.randint(4096, (rows_per_step, n_pts), generator=g)
        xs = torch.gather(shapes[rows], 1, idx[..., None].expand(-1, -1, 3))
        return rows, xs, torch.cat((xs[pairs:], xs[:pairs]))

    plain = _PlainMLP(cfg.latent_size, cfg.widths[0])
    plain_lat = torch.nn.Parameter(torch.randn(n_shapes, cfg.latent_size, generator=g) * 0.1)
    plain_opt = torch.optim.Adam([{"params": plain.parameters(), "lr": 1e-3}, {"params": [plain_lat], "lr": 1e-2}])
    grid_f, grid_b = torch.linspace(0, 1, cfg.steps + 1), torch.linspace(1, 0, cfg.steps + 1)

    def plain_step():
        rows, xs, tg = batch()
        zs = plain_lat[rows]
        zd = torch.cat((zs[pairs:], zs[:pairs]))
        plain_opt.zero_grad(set_to_none=True)
        y = odeint(_PlainLeg(plain, zs), xs, grid_f, method="rk4")[-1]
        y = odeint(_PlainLeg(plain, zd), y, grid_b, method="rk4")[-1]
        loss = 2 * _plain_chamfer(y, tg).mean()
        loss.backward()
        plain_opt.step()

    model = Deformer(cfg, generator=torch.Generator().manual_seed(1))
    lat = torch.nn.Parameter(torch.randn(n_shapes, cfg.latent_size, generator=g) * 0.1)
    opt = torch.optim.Adam([{"params": model.parameters(), "lr": 1e-3}, {"params": [lat], "lr": 1e-2}])

    def project_step():
        rows, xs, tg = batch()
        zs = lat[rows]
        zd = torch.cat((zs[pairs:], zs[:pairs]))
        opt.zero_grad(set_to_none=True)
        loss = 2.0 * chamfer(model.pair(xs, zs, zd), tg, "squared").mean()
        loss.backward()
        opt.step()

    def torch_path_step():
        with fused.disabled():
            project_step()

    def on_target(name):
        def step():
            with fused.using_target(name), fused.forced(True):
                project_step()

        return step

    def timed(f, n):
        out = []
        for _ in range(n):
            t = time.perf_counter()
            f()
            out.append(time.perf_counter() - t)
        return out

    targets = [t.name for t in fused.runnable_targets()]
    native = fused.active_target().name
    with tempfile.TemporaryDirectory() as cache:  # the engine's first-use build, timed from a cold cache
        old = os.environ.get("SHAPEFLOW_CACHE_DIR")
        os.environ["SHAPEFLOW_CACHE_DIR"] = cache
        t = time.perf_counter()
        fused._build(fused._compiler(), fused.active_target())
        build_s = time.perf_counter() - t
        if old is None:
            del os.environ["SHAPEFLOW_CACHE_DIR"]
        else:
            os.environ["SHAPEFLOW_CACHE_DIR"] = old
    engine = fused.library() is not None
    steps = {"plain": plain_step, "chosen": project_step, "torch": torch_path_step}
    if engine:
        steps.update({f"target {name}": on_target(name) for name in targets})
    for f in steps.values():
        f()  # warm-up: allocations, lazy imports, the timing guard's one measurement
    times: dict[str, list[float]] = {k: [] for k in steps}
    G = []
    order = random.Random(0)
    for r in range(args.rounds):
        G.append(matmul_ceiling(torch.device("cpu")))
        # each round in a new order, and one untimed step after each switch: what a step costs in a run of
        # its own (thousands of the same step), not what the step before it left in the caches and the heap
        for k in order.sample(list(steps), len(steps)):
            steps[k]()
            times[k] += timed(steps[k], 3)
        line = "  ".join(f"{k} {np.median(v):.3f}" for k, v in times.items())
        print(f"round {r + 1}/{args.rounds} (s/step): {line}", flush=True)
    med = {k: float(np.median(v)) for k, v in times.items()}
    p, ceil = med["plain"], max(G)
    # the network's useful products only (x part of layer 0, hidden, output): forward + 2 x for backward
    flops = 2 * (3 * 64 + 64 * 64 * 2 + 64 * 3) * rows_per_step * n_pts * (8 * cfg.steps) * 3

    # train_deformation_space itself (no validation, no checkpoint between): its own per-step time
    step_times = []
    with tempfile.TemporaryDirectory() as out_dir:
        data = {f"s{k}": shapes[k].numpy() for k in range(n_shapes)}
        last = [time.perf_counter()]

        def progress(step, loss, val):
            now = time.perf_counter()
            step_times.append(now - last[0])
            last[0] = now

        tc = TrainConfig.preset("light", steps=args.train_steps, val_fraction=0.0, checkpoint_every=10**6)
        train_deformation_space(data, tc, cfg, out_dir, resume=False, progress=progress)
    train_s = float(np.median(step_times[1:]))

    def row(name, sec):
        gf = flops / sec / 1e9
        return f"| {name} | {sec:.3f} | {p / sec:.2f} | {gf:.1f} | {100 * gf / ceil:.0f}% |"

    features = sorted(fused.cpu_features() & {"avx512f", "avx2", "fma", "asimd"})
    chose = "; ".join(fused.choices_made()) or "nothing timed (mode require, or the engine is off)"
    lines = [
        "# Training step: the project against a plain torchdiffeq step (bench/bench_train.py compare)",
        "",
        f"`python bench/bench_train.py compare --rounds {args.rounds} --threads {torch.get_num_threads()}` on "
        f"{fused.cpu_model()} ({platform.machine()}, {os.cpu_count()} cores; {' '.join(features)}), torch "
        f"{torch.__version__}, threads {torch.get_num_threads()}, OMP_WAIT_POLICY "
        f"{os.environ['OMP_WAIT_POLICY']}, {time.strftime('%Y-%m-%d')}.",
        "",
        f"- one step: {pairs} pairs both ways = {rows_per_step} trajectories x {n_pts} points, light preset "
        f"(3 x 64 ELU on [x, z], latent 32), rk4 x {cfg.steps} per leg, two legs (to the hub and from it), "
        "squared Chamfer by argmin-then-gather, backward, Adam",
        "- plain torchdiffeq: nn.Linear MLP on the concatenated [x, z], `odeint(..., method='rk4')` per leg "
        "(the plain step the speed target is stated against); project: `Deformer.pair` + `chamfer` (what "
        "`train_deformation_space` runs) on the path the engine's timing guard chose"
        + ("" if engine else " (the engine is NOT AVAILABLE on this machine: the torch path ran)")
        + f"; project, torch path: the engine off (`SHAPEFLOW_FUSED=0`); project on each target this CPU runs "
        f"({', '.join(targets)}; {native} is the one chosen by the CPU's flags; the others as "
        "`SHAPEFLOW_CPU_CAPABILITY` would lower it), the engine forced",
        f"- the timing guard: {chose}",
        f"- medians of {3 * args.rounds} steps each, interleaved round by round in one process (each round in a "
        "shuffled order, one untimed step after each switch); ceiling: best 2048^3 float32 matmul of the rounds, "
        f"**{ceil:.0f} GFLOP/s** (the rounds' own ranged {min(G):.0f}-{max(G):.0f}: the host's speed over the run)",
        "- GFLOP/s counts the network's useful products (x part of the first layer, hidden and output layers; "
        "backward = 2 x forward)",
        f"- engine build on first use ({native}, C compiler, cached afterwards): {build_s:.1f} s",
        "",
        "| step | s / step | speed-up over plain | GFLOP/s | % of matmul ceiling |",
        "|---|---:|---:|---:|---:|",
        row("plain torchdiffeq", p),
        row("project, torch path", med["torch"]),
        *(row(f"project, engine target {k.split()[1]}", v) for k, v in med.items() if k.startswith("target ")),
        row("**project (the path chosen)**", med["chosen"]),
        row(f"train_deformation_space, per step (median of {len(step_times) - 1})", train_s),
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="mode", required=True)
    sp = sub.add_parser("speed")
    sp.add_argument("--full", action="store_true", help="paper preset at the full batch on CPU too")
    sp.add_argument("--steps", type=int, default=3, help="timed steps per light configuration")
    sp.add_argument("--out", default=str(Path(__file__).parent / "results" / "train.md"))
    sp.add_argument("--threads", type=int)
    sc = sub.add_parser("compare")
    sc.add_argument("--rounds", type=int, default=6)
    sc.add_argument("--train-steps", type=int, default=40, help="steps of the train_deformation_space timing")
    sc.add_argument("--out", help="default: bench/results/train_compare_TARGET.md, TARGET the CPU's engine target")
    sc.add_argument("--threads", type=int)
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    text = {"speed": run_speed, "compare": run_compare}[args.mode](args)
    print()
    print(text)
    out = args.out
    if out is None and args.mode == "compare":
        from shapeflow_model import fused

        out = str(Path(__file__).parent / "results" / f"train_compare_{fused.active_target().name}.md")
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(text)
        print(f"written to {out}")


if __name__ == "__main__":
    main()
