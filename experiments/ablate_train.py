"""Ablation of the training recipe (issue 9, part 2): held-out ratio and SMS gain per change.

python -m experiments.ablate_train data
    Builds the two built-in collections the way the pipeline does (pipeline.shapes.procedural +
    pipeline.preprocess with the demo catalog's settings) and caches them in the work folder.
python -m experiments.ablate_train run --collection chairs --steps 1500 --variant baseline ...
    Trains each variant (1 torch thread) and appends a JSON line per run to the results log.
python -m experiments.ablate_train table
    Writes experiments/results/train_ablation.md from the log.

Every mode takes `--work DIR` (default data/experiments): the cached collections and kept checkpoints.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from experiments.common import (
    COLLECTIONS,
    RESULTS,
    add_work_option,
    build_collection,
    load_collection,
    scratch,
    use_work,
    work,
)


# ------------------------------------------------------------------------------------------ evaluation
def _validator(model, cfg, train_ids, val_ids, points):
    """The trainer's own held-out scorer (same fixed pairs and point subsets as the run's validation)."""
    from types import SimpleNamespace

    import torch

    from shapeflow_model._impl.training import _Validator

    run = SimpleNamespace(cfg=cfg, train_ids=train_ids, val_ids=val_ids, device=model.device, model=model)
    pts = {sid: torch.as_tensor(p) for sid, p in points.items()}
    return _Validator(run, pts)


def evaluate(
    ckpt: Path,
    run_latents: dict[str, np.ndarray],
    shapes: dict[str, dict[str, np.ndarray]],
    fit_steps: int = 100,
    sms_pairs: int = 200,
    device: str = "cpu",
) -> dict:
    """Held-out ratio (the run's own held-out latents, and latents refitted by a fixed protocol), training-pair
    ratio, and the Semantic Matching Score of canonical space vs the original space (pipeline definition)."""
    import torch

    from pipeline.correspondence import sms_table
    from shapeflow_model import deform_many, embed_shapes, load_model

    model, _, info = load_model(ckpt, device)
    cfg = info.train.replace(chamfer="squared")  # every variant scored with the same (squared) Chamfer
    points = {sid: d["points"] for sid, d in shapes.items()}
    val = _validator(model, cfg, info.train_ids, info.val_ids, points)
    lat_run = {sid: torch.as_tensor(v, device=model.device) for sid, v in run_latents.items()}
    out: dict = {}
    t0 = time.perf_counter()
    with torch.no_grad():
        c, i = val._score(val.pairs, lat_run)
        out["heldout_run"] = c / i
        c, i = val._score(val.train_pairs, lat_run)
        out["train_pairs"] = c / i
    # Fixed fitting protocol, the same for every variant: 100 Adam steps at 1e-2 from the nearest training
    # shape's latent, 4 references per step, 512 points.
    train_lat = {sid: lat_run[sid] for sid in info.train_ids}
    emb = embed_shapes(
        model,
        train_lat,
        {s: points[s] for s in info.train_ids},
        {s: points[s] for s in info.val_ids},
        iterations=fit_steps,
        lr=1e-2,
        refs=4,
        points_per_shape=512,
        seed=12345,
        score=False,
        init="nearest",
    )
    lat_fix = {**train_lat, **{s: v.to(model.device) for s, v in emb.latents.items()}}
    with torch.no_grad():
        c, i = val._score(val.pairs, lat_fix)
    out["heldout_fixed"] = c / i
    out["eval_fit_seconds"] = time.perf_counter() - t0
    # SMS as the pipeline computes it: every shape's surface samples to the hub with the latent table.
    ids = sorted(shapes)
    canon = deform_many(model, [shapes[s]["points"] for s in ids], [run_latents[s] for s in ids], "to_hub")
    table = sms_table(
        {s: (shapes[s]["points"], c_, shapes[s]["labels"]) for s, c_ in zip(ids, canon, strict=False)},
        sms_pairs,
        seed=0,
        n_points=4096,
    )
    out["sms_canonical"] = table["canonical"]["mean"]
    out["sms_baseline"] = table["baseline"]["mean"]
    out["sms_gain"] = out["sms_canonical"] - out["sms_baseline"]
    norms = np.array([np.linalg.norm(run_latents[s]) for s in info.train_ids])
    vnorms = np.array([np.linalg.norm(run_latents[s]) for s in info.val_ids])
    out["latent_norm_train"] = [float(norms.mean()), float(norms.max())]
    out["latent_norm_val"] = [float(vnorms.mean()), float(vnorms.max())]
    out["eval_seconds"] = time.perf_counter() - t0
    return out


def reconstruction_eval(
    ckpt: Path, shapes: dict[str, dict[str, np.ndarray]], observe_points: int = 300, noise: float = 0.005
) -> dict:
    """The reconstruction task (experiments/reconstruction.py, docs/MODEL.md) on the run's held-out shapes:
    300 noisy surface points each -> a complete mesh from the training templates; Chamfer-L1 x10 of the
    result against the true mesh (100,000 points on each), mean over the held-out shapes. Two modes: the
    paper's (latent retrieval, no fine-tuning: the one that got worse with longer training) and the best
    one (fit retrieval + fine-tuning)."""
    from pipeline.metrics import chamfer_l1, sample_surface
    from shapeflow_model import (
        ReconstructConfig,
        Template,
        embed_observations,
        load_model,
        noisy_observation,
        reconstruct,
    )

    model, latents, info = load_model(ckpt, "cpu")
    train_lat = {s: latents[s].cpu().numpy() for s in info.train_ids}
    train_points = {s: shapes[s]["points"] for s in info.train_ids}
    templates = {s: Template(shapes[s]["vertices"], shapes[s]["faces"], shapes[s]["points"]) for s in info.train_ids}
    obs = {s: noisy_observation(shapes[s]["points"], observe_points, noise, seed=k) for k, s in enumerate(info.val_ids)}
    cfg = ReconstructConfig()
    t0 = time.perf_counter()
    emb = embed_observations(model, train_lat, train_points, obs, cfg)
    out = {}
    for name, retrieval, iters in (("recon_latent", "latent", 0), ("recon_fit_ft", "fit", cfg.finetune_iterations)):
        res = reconstruct(
            model,
            train_lat,
            train_points,
            templates,
            obs,
            cfg.replace(retrieval=retrieval, finetune_iterations=iters),
            embedding=emb,
        )
        scores = []
        for k, sid in enumerate(info.val_ids):
            gt = sample_surface(shapes[sid]["vertices"], shapes[sid]["faces"], 100_000, k).points
            best = res[sid].best
            pred = sample_surface(best.vertices, best.faces, 100_000, k + 1000).points
            scores.append(chamfer_l1(pred, gt)["chamfer_l1_x10"])
        out[name] = float(np.mean(scores))
    out["recon_embedded_norm"] = float(np.mean([np.linalg.norm(v) for v in emb.latents.values()]))
    out["recon_seconds"] = time.perf_counter() - t0
    return out


# -------------------------------------------------------------------------------------------- variants
#: The `light` TrainConfig preset as it was on main before this work (0e5ae3d): every variant but the "preset*" ones is
#: these values plus its own overrides, so rows stay comparable whatever the preset becomes.
MAIN_LIGHT_TRAIN = dict(
    lr_net=1e-3,
    lr_latents=1e-2,
    lr_schedule="constant",
    warmup_steps=0,
    lr_final_factor=0.0,
    latent_reg=0.0,
    hub_displacement_weight=0.0,
    batch_pairs=8,
    points_per_shape=512,
    val_fit_steps=30,
    val_refs=2,
    val_fit_points=256,
    chamfer="squared",
)
MAIN_LIGHT_FLOW = dict(latent_size=32, widths=(64, 64, 64), skip_input=False, input_scale=1.0, steps=4, solver="rk4")
RECIPE = dict(lr_net=1e-2, lr_latents=3e-3, lr_schedule="cosine", warmup_steps=100)

#: name -> (TrainConfig overrides, FlowConfig overrides) on top of MAIN_LIGHT_*; "preset" is the `light`
#: presets exactly as config.py defines them now, and the names starting with "preset" are overrides of it.
VARIANTS: dict[str, tuple[dict, dict]] = {
    "preset": ({}, {}),
    # (the log also holds preset_hubcd1 and preset_robust0.05: temporary patches, see the notes' item 16)
    "preset_p1024": ({"points_per_shape": 1024}, {}),
    "preset_w128": ({}, {"widths": (128, 128, 128)}),
    "preset_edge0.05": ({"edge_loss_weight": 0.05, "edges_per_shape": 128}, {}),
    "baseline": ({}, {}),
    # learning rates and schedule
    "lr_net3e-3": ({"lr_net": 3e-3}, {}),
    "lr_lat1e-3": ({"lr_latents": 1e-3}, {}),
    "lr_net5e-3": ({"lr_net": 5e-3}, {}),
    "lr_net1e-2": ({"lr_net": 1e-2}, {}),
    "lr_net2e-2": ({"lr_net": 2e-2}, {}),
    "cos1e-2": ({"lr_net": 1e-2, "lr_schedule": "cosine", "warmup_steps": 50}, {}),
    "cos2e-2": ({"lr_net": 2e-2, "lr_schedule": "cosine", "warmup_steps": 50}, {}),
    "lr1e-2_lat3e-2": ({"lr_net": 1e-2, "lr_latents": 3e-2}, {}),
    "lr1e-2_lat3e-3": ({"lr_net": 1e-2, "lr_latents": 3e-3}, {}),
    "cos2e-2_lat3e-3": ({"lr_net": 2e-2, "lr_latents": 3e-3, "lr_schedule": "cosine", "warmup_steps": 50}, {}),
    "cos2e-2_lat1e-3": ({"lr_net": 2e-2, "lr_latents": 1e-3, "lr_schedule": "cosine", "warmup_steps": 50}, {}),
    # --- the recipe, one change at a time (R: rates 1e-2 / 3e-3, 100 warm-up steps, cosine to 0)
    "R": (dict(RECIPE), {}),
    "R_xs4": (dict(RECIPE), {"input_scale": 4.0}),
    "R_hub0.02": (dict(RECIPE, hub_displacement_weight=0.02), {}),
    "R_hub0.05": (dict(RECIPE, hub_displacement_weight=0.05), {}),
    "R_hub0.1": (dict(RECIPE, hub_displacement_weight=0.1), {}),
    "R_hub0.05_xs4": (dict(RECIPE, hub_displacement_weight=0.05), {"input_scale": 4.0}),
    "R_hub0.1_xs4": (dict(RECIPE, hub_displacement_weight=0.1), {"input_scale": 4.0}),
    "R_hub0.2_xs4": (dict(RECIPE, hub_displacement_weight=0.2), {"input_scale": 4.0}),
    "R_hub0.05_xs2": (dict(RECIPE, hub_displacement_weight=0.05), {"input_scale": 2.0}),
    "R_hub0.05_xs4_edge0.05": (
        dict(RECIPE, hub_displacement_weight=0.05, edge_loss_weight=0.05, edges_per_shape=128),
        {"input_scale": 4.0},
    ),
    "R_hub0.05_xs4_edge0.2": (
        dict(RECIPE, hub_displacement_weight=0.05, edge_loss_weight=0.2, edges_per_shape=128),
        {"input_scale": 4.0},
    ),
    "R_hub0.05_xs4_sym": (
        dict(RECIPE, hub_displacement_weight=0.05, symmetric_duplication=True),
        {"input_scale": 4.0, "symmetry_plane": "yz"},
    ),
    "R_hub0.05_xs4_4x1024": (
        dict(RECIPE, hub_displacement_weight=0.05, batch_pairs=4, points_per_shape=1024),
        {"input_scale": 4.0},
    ),
    "R_hub0.05_xs4_l1": (dict(RECIPE, hub_displacement_weight=0.05, chamfer="l1"), {"input_scale": 4.0}),
    "R_hub0.05_xs4_16x256": (
        dict(RECIPE, hub_displacement_weight=0.05, batch_pairs=16, points_per_shape=256),
        {"input_scale": 4.0},
    ),
    # the MLP's x input scaled (experiment: networks.py would need the option)
    "xscale4": ({}, {"input_scale": 4.0}),
    "xscale4_lr3e-3": ({"lr_net": 3e-3}, {"input_scale": 4.0}),
    "xscale8_lr3e-3": ({"lr_net": 3e-3}, {"input_scale": 8.0}),
    "xscale4_lr1e-2": ({"lr_net": 1e-2}, {"input_scale": 4.0}),
    "lr3e-3_lat3e-3": ({"lr_net": 3e-3, "lr_latents": 3e-3}, {}),
    "lr3e-3_lat3e-2": ({"lr_net": 3e-3, "lr_latents": 3e-2}, {}),
    "cosine": ({"lr_schedule": "cosine", "warmup_steps": 50}, {}),
    "cosine_lr3e-3": ({"lr_schedule": "cosine", "warmup_steps": 50, "lr_net": 3e-3}, {}),
    # latent prior
    "latreg1e-3": ({"latent_reg": 1e-3}, {}),
    "latreg1e-4": ({"latent_reg": 1e-4}, {}),
    # Chamfer kind
    "l1": ({"chamfer": "l1"}, {}),
    # pairs vs points at equal points per step
    "pairs16x256": ({"batch_pairs": 16, "points_per_shape": 256}, {}),
    "pairs4x1024": ({"batch_pairs": 4, "points_per_shape": 1024}, {}),
}

LOG = RESULTS / "train_ablation.jsonl"  # every run, one JSON line


def variant_configs(name: str, train_over: dict, flow_over: dict, base: dict | None = None, steps: int | None = None):
    """(TrainConfig, FlowConfig) of a variant: the `light` presets, pinned to MAIN_LIGHT_* unless the name starts
    with "preset", then `base` (run settings a variant may override), the variant's overrides, and `steps`."""
    from shapeflow_model import FlowConfig, TrainConfig

    pinned_t, pinned_f = ({}, {}) if name.startswith("preset") else (MAIN_LIGHT_TRAIN, MAIN_LIGHT_FLOW)
    train = {**(base or {}), **pinned_t, **train_over, **({} if steps is None else {"steps": steps})}
    return TrainConfig.preset("light", **train), FlowConfig.preset("light", **{**pinned_f, **flow_over})


def run_variant(
    collection: str,
    name: str,
    steps: int,
    seed: int,
    val_every: int,
    keep: Path | None = None,
    train_over: dict | None = None,
    flow_over: dict | None = None,
    recon: bool = False,
    tag: str | None = None,
    group: int | None = None,
) -> dict:
    import torch

    from shapeflow_model import train_deformation_space

    torch.set_num_threads(1)
    shapes = load_collection(collection)
    t_over, f_over = VARIANTS[name] if train_over is None else (train_over, flow_over or {})
    base = {"seed": seed, "val_every": val_every, "checkpoint_every": 10**6}
    cfg, flow_cfg = variant_configs(name, t_over, f_over, base, steps)
    marks = []
    t0 = time.perf_counter()

    def progress(step, loss, val):
        if val is not None:
            marks.append((time.perf_counter() - t0, step, val))
            print(
                f"  [{collection} {name}] {marks[-1][0]:6.0f} s step {step:5d} loss {loss:.5f} held-out {val:.3f}",
                flush=True,
            )

    with scratch(f"{collection}-{name}") as tmp:
        out_dir = keep or tmp
        meshes = {s: (d["vertices"], d["faces"]) for s, d in shapes.items()} if cfg.edge_loss_weight > 0 else None
        res = train_deformation_space(
            {s: d["points"] for s, d in shapes.items()},
            cfg,
            flow_cfg,
            out_dir,
            resume=False,
            progress=progress,
            meshes=meshes,
        )
        ev = evaluate(res.best_checkpoint, res.latents, shapes)
        if recon:
            ev.update(reconstruction_eval(res.best_checkpoint, shapes))
    val_s = sum(v["seconds"] for v in res.val_history)
    rec = {
        "collection": collection,
        "variant": name,
        "steps": res.steps_done,
        "seed": seed,
        "tag": tag,
        "group": group or steps,
        "train_overrides": t_over,
        "flow_overrides": f_over,
        "seconds": res.seconds,
        "validation_seconds": val_s,
        "s_per_step": (res.seconds - val_s) / max(1, res.steps_done),
        "best_step": res.best["step"] if res.best else None,
        "best_ratio": res.best["ratio"] if res.best else None,
        "val_history": [{k: v[k] for k in ("step", "ratio", "train_ratio", "seconds")} for v in res.val_history],
        "loss_last100": float(np.mean(res.loss_history[-100:])),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, 1 thread",
        "date": time.strftime("%Y-%m-%d %H:%M"),
        **ev,
    }
    with open(LOG, "a") as fh:
        fh.write(json.dumps(rec) + "\n")
    print(json.dumps({k: v for k, v in rec.items() if k != "val_history"}), flush=True)
    return rec


def preset_checkpoint(steps: int = 1500) -> Path:
    """best.pt of the `light` preset trained `steps` on the demo chairs, kept under the cache (trained here
    the first time): the checkpoint experiments/sms_ceiling.py and experiments/asset_intersections.py study."""
    keep = work(f"sms_ceiling_preset_{steps}")
    if not (keep / "best.pt").exists():
        keep.mkdir(parents=True, exist_ok=True)
        run_variant("chairs", "preset", steps, 0, 500, keep=keep, tag="kept")
    return keep / "best.pt"


# ---------------------------------------------------------------------------------------------- cost
def measure_cost(collection: str, names: list[str], rounds: int = 5, steps: int = 4) -> dict[str, float]:
    """Seconds per training step of each variant, measured in ONE process, interleaved: `rounds` rounds of
    `steps` steps of every variant in turn (median of the per-round means), so that a busy machine slows
    all of them alike. The step is the trainer's own (`_step_loss`, backward, Adam)."""
    import torch

    from shapeflow_model._impl.sampling import PointBank
    from shapeflow_model._impl.training import _Run, _step_loss, split_shapes

    torch.set_num_threads(1)
    shapes = load_collection(collection)
    points = {s: torch.as_tensor(d["points"]) for s, d in shapes.items()}
    runs = {}
    for name in names:
        cfg, flow_cfg = variant_configs(name, *VARIANTS[name])
        train_ids, val_ids = split_shapes(list(points), cfg.val_fraction, cfg.seed)
        run = _Run(cfg, flow_cfg, train_ids, val_ids, torch.device("cpu"))
        runs[name] = (run, PointBank(train_ids, points, torch.device("cpu")))
    times: dict[str, list[float]] = {n: [] for n in names}
    for r in range(rounds + 1):
        for name, (run, bank) in runs.items():
            t0 = time.perf_counter()
            for _ in range(steps):
                _, objective = _step_loss(run, bank, None)
                run.optimizer.zero_grad(set_to_none=True)
                objective.backward()
                run.optimizer.step()
            if r:  # round 0 warms up
                times[name].append((time.perf_counter() - t0) / steps)
    return {n: float(np.median(v)) for n, v in times.items()}


# ------------------------------------------------------------------------------------ longer-not-worse
#: a run twice as long passes when it is no worse than the shorter one by more than these (measurement noise
#: of one seed: the held-out ratio on 16 fixed pairs, the reconstruction Chamfer on the held-out shapes)
LONGER_TOL = {"heldout_fixed": 0.01, "best_ratio": 0.01, "recon_fit_ft": 0.005, "recon_latent": 0.005, "sms_gain": 0.01}


def longer_check(collection: str, variant: str, steps: int, seed: int, val_every: int) -> dict:
    """Train `variant` for `steps` and for 2 x `steps` (same seed; a schedule spans each run's own length)
    and compare held-out ratios, SMS gain and reconstruction of the held-out shapes."""
    short = run_variant(collection, variant, steps, seed, val_every, recon=True, tag=f"longer check {steps}")
    long = run_variant(collection, variant, 2 * steps, seed, 2 * val_every, recon=True, tag=f"longer check {steps}")
    checks = {}
    for key, tol in LONGER_TOL.items():
        a, b = short[key], long[key]
        better_is_lower = key != "sms_gain"
        ok = (b <= a + tol) if better_is_lower else (b >= a - tol)
        checks[key] = {"short": a, "long": b, "tolerance": tol, "ok": bool(ok)}
    rec = {
        "kind": "longer",
        "collection": collection,
        "variant": variant,
        "steps": [steps, 2 * steps],
        "seed": seed,
        "checks": checks,
        "passed": all(c["ok"] for c in checks.values()),
        "date": time.strftime("%Y-%m-%d %H:%M"),
    }
    with open(LOG, "a") as fh:
        fh.write(json.dumps(rec) + "\n")
    return rec


def longer_rows(records: list[dict]) -> list[str]:
    lines = []
    names = {
        "best_ratio": "held-out ratio (run's validation)",
        "heldout_fixed": "held-out ratio (refitted)",
        "sms_gain": "SMS gain",
        "recon_latent": "reconstruction, latent retrieval, no fine-tuning (Chamfer-L1 x10)",
        "recon_fit_ft": "reconstruction, fit retrieval + fine-tuning (Chamfer-L1 x10)",
    }
    for r in records:
        if r.get("kind") != "longer":
            continue
        a, b = r["steps"]
        lines += [
            "",
            f"Longer is not worse: `{r['variant']}` on {r['collection']}, seed {r['seed']}, {a} vs {b} "
            f"steps: **{'passed' if r['passed'] else 'FAILED'}** ({r['date']})",
            "",
            f"| figure | {a} steps | {b} steps | tolerance | ok |",
            "|---|---:|---:|---:|---|",
        ]
        for key, c in r["checks"].items():
            lines.append(
                f"| {names.get(key, key)} | {c['short']:.3f} | {c['long']:.3f} | {c['tolerance']} | "
                f"{'yes' if c['ok'] else 'NO'} |"
            )
    return lines


# --------------------------------------------------------------------------------------------- table
TABLE = RESULTS / "train_ablation.md"


def read_log(path: Path = LOG) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _fmt(v, digits=3):
    return "-" if v is None else f"{v:.{digits}f}"


def table_rows(records: list[dict]) -> list[str]:
    """One Markdown row per run, grouped by (collection, steps, seed) in log order, with the baseline of
    the group (when present) as the reference for the deltas."""
    latest: dict[tuple, dict] = {}
    for r in records:  # a rerun of the same variant, steps, seed (and tag) replaces the earlier record
        if r.get("kind") not in ("cost", "longer"):
            latest[(r["collection"], r["variant"], r["steps"], r["seed"], r.get("tag"))] = r
    groups: dict[tuple, list[dict]] = {}
    for r in latest.values():
        groups.setdefault((r["collection"], r.get("group", r["steps"]), r["seed"]), []).append(r)
    lines = []
    for (collection, steps, seed), rows in groups.items():
        lines += [
            "",
            f"### {collection}, {steps} steps (or the same wall time), seed {seed}",
            "",
            "| variant | held-out ratio (run's validation, best) | held-out ratio (refitted) | training pairs | "
            "SMS canonical | SMS original | SMS gain | best step | latent norm mean / max | s / step | "
            "validation s |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for r in rows:
            name = r["variant"] + (f" @ {r['steps']} steps" if r["steps"] != steps else "")
            tag = r.get("tag") or ""
            name += f" ({tag})" if tag and not tag.startswith("equal time") else ""
            lines.append(
                f"| {name} | {_fmt(r['best_ratio'])} | {_fmt(r['heldout_fixed'])} | {_fmt(r['train_pairs'])} | "
                f"{_fmt(r['sms_canonical'])} | {_fmt(r['sms_baseline'])} | {r['sms_gain']:+.3f} | {r['best_step']} | "
                f"{r['latent_norm_train'][0]:.2f} / {r['latent_norm_train'][1]:.2f} | {r['s_per_step']:.2f} | "
                f"{r['validation_seconds']:.0f} |"
            )
    return lines


def cost_rows(records: list[dict]) -> list[str]:
    lines = []
    for r in records:
        if r.get("kind") != "cost":
            continue
        base = r["s_per_step"]["baseline"]
        lines += [
            "",
            f"Cost per step ({r['collection']}, {r['machine']}, {r['date']}, interleaved in one process):",
            "",
            "| variant | s / step | x baseline |",
            "|---|---:|---:|",
        ]
        lines += [f"| {n} | {v:.3f} | {v / base:.2f} |" for n, v in r["s_per_step"].items()]
    return lines


def write_table(out: Path = TABLE, notes: Path | None = None) -> str:
    records = read_log()
    head = [
        "# Training recipe ablation (issue 9, part 2)",
        "",
        "Written by `python -m experiments.ablate_train table` from the runs logged by "
        "`python -m experiments.ablate_train run`"
        " (commands below). Data: the built-in collections as the pipeline builds them (catalog `demo`: 40 "
        "procedural chairs, seed 0; `demo_tables`: 24 tables, seed 0; preprocess as the demo catalog: 16,384 "
        "surface samples per shape); the trainer's own seeded split (20% held out: 8 chairs, 5 tables).",
        "",
        "- held-out ratio (run's validation): Chamfer through the hub / identity Chamfer on the trainer's fixed "
        "held-out pairs, at the best checkpoint, with the held-out latents the run itself fitted (what "
        "`shapeflow run` reports).",
        "- held-out ratio (refitted): the same pairs and points, held-out latents refitted on the best checkpoint "
        "by one fixed protocol for every variant (100 Adam steps at 1e-2 from the nearest training shape's "
        "latent, 4 references, 512 points), squared Chamfer: a variant cannot win by fitting its own "
        "validation differently.",
        "- training pairs: the same score on fixed training pairs with their trained latents (under-fitting "
        "diagnostic).",
        "- SMS: Semantic Matching Score as `pipeline/correspondence.py` computes it for `shapeflow run` "
        "(`sms_table`, 200 random pairs of all shapes, 4,096 labelled surface points each, seed 0): "
        "canonical space (every shape's samples to the hub with the run's latent table, held-out shapes with "
        "their fitted latents) vs nearest neighbour in the original space; gain = canonical - original.",
        "- s / step: wall seconds per training step of that run (validation excluded), 1 torch thread on a "
        "2-core machine shared with other work: compare costs with the interleaved cost table, not across runs.",
    ]
    text = "\n".join(head + table_rows(records) + longer_rows(records) + cost_rows(records)) + "\n"
    if notes is not None and notes.exists():
        text += "\n" + notes.read_text()
    out.write_text(text)
    return text


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="mode", required=True)
    sub.add_parser("data")
    sr = sub.add_parser("run")
    sr.add_argument("--collection", nargs="+", default=["chairs"], choices=sorted(COLLECTIONS))
    sr.add_argument("--variant", nargs="+", default=["baseline"])
    sr.add_argument("--steps", type=int, default=1500)
    sr.add_argument("--seed", type=int, default=0)
    sr.add_argument("--val-every", type=int, default=500)
    sr.add_argument("--keep", help="keep the checkpoints of the (single) run in this folder (under --work if relative)")
    sr.add_argument("--recon", action="store_true", help="also score reconstruction of the held-out shapes")
    sr.add_argument("--tag", help="label of this batch of runs in the table")
    sc = sub.add_parser("cost")
    sc.add_argument("--collection", default="chairs", choices=sorted(COLLECTIONS))
    sc.add_argument("--variant", nargs="+", default=["baseline"])
    sc.add_argument("--rounds", type=int, default=5)
    st = sub.add_parser("table")
    st.add_argument("--out", type=Path, default=TABLE)
    st.add_argument("--notes", type=Path, default=RESULTS / "train_ablation_notes.md")
    sl = sub.add_parser("longer", help="is a run twice as long at least as good? (held-out pairs, reconstruction)")
    sl.add_argument("--collection", default="chairs", choices=sorted(COLLECTIONS))
    sl.add_argument("--variant", default="preset")
    sl.add_argument("--steps", type=int, default=1500)
    sl.add_argument("--seed", type=int, default=0)
    sl.add_argument("--val-every", type=int, default=500)
    for mode in (sub.choices[name] for name in ("data", "run", "cost", "longer")):
        add_work_option(mode)
    args = ap.parse_args(argv)
    if args.mode != "table":
        use_work(args.work)
    if args.mode == "longer":
        rec = longer_check(args.collection, args.variant, args.steps, args.seed, args.val_every)
        print(json.dumps(rec, indent=1))
    if args.mode == "table":
        print(write_table(args.out, args.notes))
    if args.mode == "cost":
        names = ["baseline"] + [v for v in args.variant if v != "baseline"]
        cost = measure_cost(args.collection, names, args.rounds)
        rec = {
            "kind": "cost",
            "collection": args.collection,
            "s_per_step": cost,
            "machine": f"{platform.machine()}, {os.cpu_count()} cores, 1 thread",
            "date": time.strftime("%Y-%m-%d %H:%M"),
        }
        with open(LOG, "a") as fh:
            fh.write(json.dumps(rec) + "\n")
        for n, v in cost.items():
            print(f"{n:24s} {v:.3f} s/step  {v / cost['baseline']:.2f} x baseline")
    if args.mode == "run":
        # NAME or NAME@STEPS (a variant that costs more or less per step runs the steps the same wall time
        # buys, and is grouped with the --steps runs under the tag "equal time as N steps")
        plan = [(v.partition("@")[0], int(v.partition("@")[2] or args.steps)) for v in args.variant]
        unknown = sorted({n for n, _ in plan} - set(VARIANTS))
        if unknown:
            ap.error(f"unknown variant(s) {unknown}; known: {sorted(VARIANTS)}")
        for collection in args.collection:
            for name, steps in plan:
                keep = work(args.keep) if args.keep else None
                if keep:
                    keep.mkdir(parents=True, exist_ok=True)
                tag = args.tag or (f"equal time as {args.steps} steps" if steps != args.steps else None)
                run_variant(
                    collection,
                    name,
                    steps,
                    args.seed,
                    args.val_every,
                    keep,
                    recon=args.recon,
                    tag=tag,
                    group=args.steps,
                )
    if args.mode == "data":
        for name in COLLECTIONS:
            build_collection(name)


if __name__ == "__main__":
    main()
