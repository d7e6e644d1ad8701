"""Stage `interpolate`: pose interpolation between key frames, and its volume curves.

Key frames: two or more meshes of one body with the same connectivity (`load_pose_sequence` checks it),
or the built-in articulated figure in two poses. Each flow variant of the paper (unconstrained,
divergence-free, divergence-free + edge loss) is trained on the linearly interpolated frames
(`train_variant`, `shapeflow_model.train_pose_flow`), then the in-between frames are written as meshes, with the
enclosed volume ratio along the interpolation parameter for linear interpolation and each variant
(`pipeline.layout.PoseFiles`): frames per method, the plot, a bare table the HTML report embeds, notes and
a JSON record. Catalog-independent: any folder, or a catalog's `reports/pose` to have its report show it.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.files import atomic_path, atomic_write, write_json
from pipeline.layout import PoseFiles
from pipeline.stages.base import now

STAGE = "interpolate"
DEFAULT_OUT = "data/05_reports/pose"
#: What a command leaves unset on a CPU (no CUDA). The paper's recipe draws every vertex and edge each
#: step; on 2 cores that is about 16 times the points of these draws (the figure has 2,036 vertices), tens
#: of minutes per variant. experiments/results/pose.md measured these settings: every variant within its 160 s,
#: one-sided ratios of the divergence-free flows within 0.15% of 1.
CPU_DEFAULTS: dict[str, Any] = {"vertices_per_step": 128, "edges_per_step": 32, "max_seconds": 160.0}
METHOD_LABELS = {
    "linear": "linear interpolation",
    "unconstrained": "ShapeFlow, unconstrained",
    "divergence_free": "ShapeFlow, divergence-free",
    "divergence_free_edge": "ShapeFlow, divergence-free + edge loss",
}


def training_overrides(given: dict[str, Any], cuda: bool) -> dict[str, Any]:
    """The command's training overrides (None: not given), with CPU_DEFAULTS for what it left unset when no
    GPU is there."""
    given = {k: v for k, v in given.items() if v is not None}
    return given if cuda else {**CPU_DEFAULTS, **given}


def headline(rows: dict[str, dict[str, Any]]) -> list[str]:
    """One line per method: the one-sided (per-map) volume ratio first (each single flow map against its own
    source frame: what a divergence-free flow conserves by construction), then the averaged frames' (the
    paper's figure, which also carries the disagreement of the two maps that are averaged)."""

    def span(lo: Any, hi: Any) -> str:
        return "-" if lo is None else f"{float(lo):.4f}..{float(hi):.4f}"

    lines = []
    for method, r in rows.items():
        label = METHOD_LABELS.get(method, method)
        if method == "linear":
            lines.append(f"{label}: volume ratio {span(r.get('min'), r.get('max'))} (one frame per parameter)")
        else:
            one_sided = span(r.get("one_sided_min"), r.get("one_sided_max"))
            lines.append(
                f"{label}: volume ratio per map (one-sided) {one_sided}; "
                f"averaged frames {span(r.get('min'), r.get('max'))}"
            )
    return lines


def key_frames(meshes: list[str] | None, n_faces: int) -> tuple[np.ndarray, np.ndarray, str]:
    """(frames (T, V, 3), faces, description) from mesh files, or the built-in figure's two poses."""
    from pipeline.shapes.figure import built_in_pose_pair, load_pose_sequence

    if meshes:
        frames, faces = load_pose_sequence([Path(m) for m in meshes])
        return frames, faces, f"{len(meshes)} key frames from {', '.join(meshes)}"
    a, b, faces = built_in_pose_pair(n_faces)
    return np.stack([a, b]), faces, f"built-in articulated figure, 2 poses ({len(a)} vertices, {len(faces)} faces)"


def write_frames(folder: Path, vertices: np.ndarray, faces: np.ndarray) -> list[str]:
    """Frames (n, V, 3) as folder/frame_NN.ply (stale frames of an earlier, longer run removed)."""
    import trimesh

    folder.mkdir(parents=True, exist_ok=True)
    for old in folder.glob("frame_*.ply"):
        old.unlink()
    paths = []
    for k, v in enumerate(vertices):
        mesh = trimesh.Trimesh(np.asarray(v, np.float64), np.asarray(faces), process=False)
        paths.append(str(atomic_write(folder / f"frame_{k:02d}.ply", mesh.export(file_type="ply"))))
    return paths


def plot_volume_curves(curves: dict[str, dict[str, Any]], path: Path, title: str = "") -> Path:
    """PNG of volume ratio against the interpolation parameter: curves {method: {"params", "ratios"}}."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from shapeflow_model import PAPER_VOLUME_RATIO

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
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return path


def train_variant(
    frames: np.ndarray,
    faces: np.ndarray,
    variant: str,
    overrides: dict[str, Any],
    n_eval: int,
    progress: Callable[[int, float], None] | None = None,
) -> dict[str, Any]:
    """Train one variant, interpolate, summarise: {summary, blended frames, losses, config}."""
    from shapeflow_model import PoseConfig, interpolate, summarise_sequence, train_pose_flow

    cfg = PoseConfig.preset(variant, **overrides)
    result = train_pose_flow(frames, faces, cfg, progress)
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


def linear_rows(out: PoseFiles, frames: np.ndarray, faces: np.ndarray, per_segment: int) -> tuple[dict, dict]:
    """Linear interpolation (the baseline): its summary row and frame files."""
    from shapeflow_model import linear_interpolation, summarise_sequence

    params, vertices = linear_interpolation(frames, per_segment)
    row = summarise_sequence(None, frames, faces, (params, vertices))
    return {"linear": row}, {"linear": write_frames(out.frames("linear"), vertices, faces)}


def write_outputs(
    out: PoseFiles, described: str, per_segment: int, rows: dict, files: dict, history: dict, variants: list[str]
) -> str:
    """The bare table (the report embeds it), notes, plot and JSON record; returns the table."""
    from shapeflow_model import volume_table

    table = volume_table(rows)
    steps_note = ", ".join(f"{v}: {rows[v]['steps']} steps in {rows[v]['seconds']:.0f} s" for v in variants)
    lines = "\n".join(f"- {line}" for line in headline(rows))
    notes = (
        f"Volume ratio min..max along the interpolation:\n\n{lines}\n\n"
        f"Key frames: {described}. Ratio = enclosed volume of the averaged frame "
        "(Phi_k->a(X_k) + Phi_k+1->a(X_k+1)) / 2 over the first key frame's; one-sided = each single flow map "
        "against its own source frame (exactly what a divergence-free flow conserves). Paper: SMPL human, "
        f"1000 steps. Ours: {steps_note}.\n\n{table}"
    )
    atomic_write(out.table, table)
    atomic_write(out.notes, notes)
    plot_volume_curves(rows, out.plot, f"Volume along the interpolation ({described.split(',')[0]})")
    record = {
        "last_run": now(),
        "key_frames": described,
        "frames_per_segment": per_segment,
        "methods": rows,
        "files": files,
        "training": history,
    }
    write_json(out.record, record)
    return table
