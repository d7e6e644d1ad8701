"""Tiny catalogs for flow tests: generated chairs written as mesh files with .seg labels."""

from __future__ import annotations

from pathlib import Path

import trimesh
import yaml

from pipeline.shapes.procedural import LABEL_NAMES, generate_shape

SMALL_PREPROCESS = {"n_surface": 1024, "n_occupancy": 4096}
TINY_TRAIN = {
    "train": {
        "steps": 30,
        "val_every": 0,
        "val_fit_steps": 10,
        "val_pairs": 4,
        "checkpoint_every": 10,
        "batch_pairs": 4,
        "points_per_shape": 256,
    }
}


def write_chair(folder: Path, index: int, seed: int = 5, name: str | None = None) -> Path:
    raw = generate_shape("chair", index, seed=seed)
    path = folder / f"{name or f'chair{index}'}.ply"
    trimesh.Trimesh(raw.vertices, raw.faces, process=False).export(path)
    path.with_suffix(".seg").write_text("\n".join(map(str, raw.face_labels)) + "\n")
    return path


def write_folder_catalog(tmp_path: Path, n_chairs: int, name: str = "chairs", **sections) -> tuple[Path, Path]:
    """A `directory` catalog of `n_chairs` generated chairs; returns (catalog file, mesh folder)."""
    folder = tmp_path / "data" / "01_raw" / name
    folder.mkdir(parents=True)
    for index in range(n_chairs):
        write_chair(folder, index)
    entry = {
        "source": {"kind": "directory", "path": f"01_raw/{name}"},
        "label_names": LABEL_NAMES["chair"],
        "preprocess": SMALL_PREPROCESS,
        **sections,
    }
    path = tmp_path / "data_catalog.yaml"
    path.write_text(yaml.safe_dump({"data_root": "data", "catalogs": {name: entry}}))
    return path, folder
