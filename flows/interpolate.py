"""Prefect flow `interpolate`: pose interpolation between key frames, and its volume curves.

Key frames: two or more meshes of one body with the same connectivity (`load_pose_sequence` checks it),
or the built-in articulated figure in two poses. Each flow variant of the paper (unconstrained,
divergence-free, divergence-free + edge loss) is trained on the linearly interpolated frames
(`shapeflow_model.pose`), then the in-between frames are written as meshes, with the enclosed volume
ratio along the interpolation parameter for linear interpolation and each variant:

    OUT/<method>/frame_NN.ply   in-between frames (the paper's averaged frames; key frames included)
    OUT/volume_ratio.png        volume ratio against the interpolation parameter, every method
    OUT/volume.md               min / max ratios beside the paper's figures (a bare table: the HTML report
                                embeds it)
    OUT/notes.md                what was run, then the table
    OUT/volume.json             the curves, training losses and settings

OUT is catalog-independent (default data/05_reports/pose); give a catalog's `reports/pose` folder to have
its HTML report embed the results. Every file is written atomically. Variants run one after the other
in the flow's process (torch uses all its threads).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
from prefect import flow, task
from prefect.cache_policies import NO_CACHE

from flows.common import now
from pipeline.errors import CatalogError

DEFAULT_OUT = "data/05_reports/pose"
METHOD_LABELS = {
    "linear": "linear interpolation",
    "unconstrained": "ShapeFlow, unconstrained",
    "divergence_free": "ShapeFlow, divergence-free",
    "divergence_free_edge": "ShapeFlow, divergence-free + edge loss",
}


def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def write_frames(folder: Path, vertices: np.ndarray, faces: np.ndarray) -> list[str]:
    """Frames (n, V, 3) as folder/frame_NN.ply (stale frames of an earlier, longer run removed)."""
    import trimesh

    folder.mkdir(parents=True, exist_ok=True)
    for old in folder.glob("frame_*.ply"):
        old.unlink()
    paths = []
    for k, v in enumerate(vertices):
        path = folder / f"frame_{k:02d}.ply"
        mesh = trimesh.Trimesh(np.asarray(v, np.float64), np.asarray(faces), process=False)
        _atomic_write(path, mesh.export(file_type="ply"))
        paths.append(str(path))
    return paths


def plot_volume_curves(curves: dict[str, dict[str, Any]], path: Path, title: str = "") -> Path:
    """PNG of volume ratio against the interpolation parameter: curves {method: {"params", "ratios"}}."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from shapeflow_model.pose import PAPER_VOLUME_RATIO

    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=120)
    for method, c in curves.items():
        paper = PAPER_VOLUME_RATIO.get(method)
        label = METHOD_LABELS.get(method, method)
        if paper:
            label += f" (paper {paper[0]:g}..{paper[1]:g})"
        ax.plot(c["params"], c["ratios"], marker="o", markersize=3, label=label)
    ax.axhline(1.0, color="0.6", linewidth=0.8, linestyle="--")
    ax.set_xlabel("interpolation parameter")
    ax.set_ylabel("enclosed volume / volume of the first key frame")
    ax.set_title(title or "Volume along the pose interpolation")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
    fig.savefig(tmp, format="png")
    plt.close(fig)
    os.replace(tmp, path)
    return path


def key_frames(meshes: list[str] | None, n_faces: int) -> tuple[np.ndarray, np.ndarray, str]:
    """(frames (T, V, 3), faces, description) from mesh files, or the built-in figure's two poses."""
    from pipeline.shapes.figure import built_in_pose_pair, load_pose_sequence

    if meshes:
        frames, faces = load_pose_sequence([Path(m) for m in meshes])
        return frames, faces, f"{len(meshes)} key frames from {', '.join(meshes)}"
    a, b, faces = built_in_pose_pair(n_faces)
    return np.stack([a, b]), faces, f"built-in articulated figure, 2 poses ({len(a)} vertices, {len(faces)} faces)"


@task(name="train-pose-variant", cache_policy=NO_CACHE)
def variant_task(
    frames: np.ndarray, faces: np.ndarray, variant: str, overrides: dict[str, Any], n_eval: int, show_progress: bool
) -> dict[str, Any]:
    """Train one variant, interpolate, summarise: {summary, blended frames, losses, config}."""
    from tqdm import tqdm

    from shapeflow_model.pose import PoseConfig, interpolate, summarise_sequence, train_pose_flow

    cfg = PoseConfig.preset(variant, **overrides)
    bar = tqdm(total=cfg.steps, desc=f"pose {variant}", unit="step", disable=not show_progress)

    def progress(step: int, loss: float) -> None:
        bar.n = step
        bar.set_postfix(loss=f"{loss:.4g}", refresh=False)
        bar.refresh()

    try:
        result = train_pose_flow(frames, faces, cfg, progress)
    finally:
        bar.close()
    seq = interpolate(result, frames, n_eval, cfg.steps_per_frame)
    summary = summarise_sequence(seq, frames, faces)
    summary.update(seconds=result.seconds, steps=result.steps_done, final_loss=result.losses[-1])
    return {
        "summary": summary,
        "blended": seq.blended,
        "losses": result.losses,
        "fit_losses": result.fit_losses,
        "edge_losses": result.edge_losses,
        "config": cfg.to_dict(),
    }


@flow(name="interpolate")
def interpolate_flow(
    meshes: list[str] | None = None,
    out_dir: str = DEFAULT_OUT,
    variants: list[str] | None = None,
    steps: int | None = None,
    vertices_per_step: int | None = None,
    edges_per_step: int | None = None,
    max_seconds: float | None = None,
    frames_per_segment: int = 21,
    n_faces: int = 4000,
    show_progress: bool = True,
) -> dict[str, Any]:
    """Train the pose flows, write frames, the volume plot and table. Returns a summary."""
    from shapeflow_model.pose import VARIANTS, linear_interpolation, summarise_sequence, volume_table

    started = time.perf_counter()
    variants = list(variants) if variants else list(VARIANTS)
    unknown = sorted(set(variants) - set(VARIANTS))
    if unknown:
        raise CatalogError(f"interpolate: unknown variant(s) {unknown}; valid are {list(VARIANTS)}")
    if frames_per_segment < 2:
        raise CatalogError(f"interpolate: frames_per_segment must be >= 2, got {frames_per_segment}")
    frames, faces, described = key_frames(meshes, n_faces)
    out = Path(out_dir)
    overrides = {
        k: v
        for k, v in {
            "steps": steps,
            "vertices_per_step": vertices_per_step,
            "edges_per_step": edges_per_step,
            "max_seconds": max_seconds,
        }.items()
        if v is not None
    }

    lin_params, lin_vertices = linear_interpolation(frames, frames_per_segment)
    rows = {"linear": summarise_sequence(None, frames, faces, (lin_params, lin_vertices))}
    files = {"linear": write_frames(out / "linear", lin_vertices, faces)}
    history: dict[str, Any] = {}
    for variant in variants:
        res = variant_task(frames, faces, variant, overrides, frames_per_segment, show_progress)
        rows[variant] = res["summary"]
        files[variant] = write_frames(out / variant, res["blended"], faces)
        history[variant] = {k: res[k] for k in ("losses", "fit_losses", "edge_losses", "config")}

    table = volume_table(rows)
    steps_note = ", ".join(f"{v}: {rows[v]['steps']} steps in {rows[v]['seconds']:.0f} s" for v in variants)
    notes = (
        f"Key frames: {described}. Ratio = enclosed volume of the averaged frame "
        "(Phi_k->a(X_k) + Phi_k+1->a(X_k+1)) / 2 over the first key frame's; one-sided = each single flow map "
        "against its own source frame (exactly what a divergence-free flow conserves). Paper: SMPL human, "
        f"1000 steps. Ours: {steps_note}.\n\n{table}"
    )
    # volume.md is a bare table (the HTML report embeds it as one); the prose goes to notes.md.
    _atomic_write(out / "volume.md", table.encode())
    _atomic_write(out / "notes.md", notes.encode())
    plot_volume_curves(rows, out / "volume_ratio.png", f"Volume along the interpolation ({described.split(',')[0]})")
    record = {
        "last_run": now(),
        "key_frames": described,
        "frames_per_segment": frames_per_segment,
        "methods": rows,
        "files": files,
        "training": history,
    }
    _atomic_write(out / "volume.json", json.dumps(record, indent=1).encode())
    return {
        "folder": str(out),
        "key_frames": described,
        "table": table,
        "methods": {
            m: {k: r.get(k) for k in ("min", "max", "one_sided_min", "one_sided_max", "seconds")}
            for m, r in rows.items()
        },
        "plot": str(out / "volume_ratio.png"),
        "seconds": time.perf_counter() - started,
    }
