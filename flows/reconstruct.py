"""Prefect flow `reconstruct`: complete meshes from sparse point clouds, by retrieval and deformation.

Inputs, one of:
  - a folder of point clouds (PLY / XYZ / NPY; no ground truth). Each is normalised to the unit cube by
    its bounding box (as preprocessing normalises shapes) unless `normalize=False`, and the output
    meshes are moved back to the input's frame. A file that cannot be read is recorded with its reason
    and the others go on;
  - a held-out catalog (preprocessed, in the same catalog file): each of its shapes gives the paper's
    input, `n_points` surface points plus Gaussian noise of std `noise` (reference code 0.005 on the unit
    cube; the paper text says 0.05), and its mesh is the ground truth;
  - nothing: the trained model's own held-out (validation) shapes, which it never trained on.
The trained space is the catalog's current model; only its training shapes are retrieved. The work runs
in the flow's process (one batched embedding, then per-observation fine-tuning on copies of the
network); with ground truth the meshes are scored on Dask (OccNet metrics, `pipeline.metrics`) for
ShapeFlow with and without fine-tuning and for two undeformed baselines: the nearest training shape in
latent space, and the training shape nearest the input points by Chamfer.

Outputs, replaced as a whole (built aside, then swapped in) under `reports/reconstruction/`:
    meshes/<observation>.ply                  best mesh (ShapeFlow, fine-tuned when enabled)
    meshes/<observation>/rank<k>__<template>.ply  every ranked candidate, best first
    metrics.md                                 the table the HTML report embeds (a bare Markdown table)
    notes.md                                   the input, the settings and every failure, then the table
    metrics.json                               settings, per-observation rankings, scores, failures
Cached on content: a rerun with the same model, inputs and settings does nothing.
"""

from __future__ import annotations

import json
import os
import shutil
import time
import uuid
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
from prefect import flow, task
from prefect.cache_policies import NO_CACHE

from flows.common import (
    chunked,
    content_key,
    current_model,
    file_sha256,
    now,
    options_from_dict,
    preprocess_keys,
    ready_shapes,
    run_chunks,
)
from flows.train import load_latent_table
from pipeline import store
from pipeline.catalog import Catalog, load_catalog
from pipeline.errors import CatalogError, InvalidMeshError, ShapeFlowError, StoreError
from pipeline.metrics import PAPER_TABLE1, MeshScores, evaluate_mesh, markdown_table, sample_surface, summarise
from shapeflow_model import nearest_to_latent

STAGE = "reconstruct"
POINT_SUFFIXES = (".ply", ".xyz", ".npy")
# Fewer points than this cannot be embedded meaningfully.
MIN_POINTS = 8
GT_SURFACE_POINTS = 100_000  # OccNet: 100,000 points on each surface

METHODS = {
    "shapeflow_finetuned": "ShapeFlow (embed + retrieve + fine-tune + deform)",
    "shapeflow": "ShapeFlow without fine-tuning (embed + retrieve + deform)",
    "retrieval": "Retrieval only (nearest training shape in latent space, undeformed)",
    "nearest_chamfer": "Nearest training shape to the input points by Chamfer (undeformed)",
}


@dataclass(frozen=True)
class ObservationConfig:
    """How the paper's sparse noisy input is drawn from a shape with ground truth."""

    # Surface points per observation (paper: 300).
    n_points: int = 300
    # Std of the Gaussian noise in unit-cube units (reference code 0.005; the paper text says 0.05).
    noise: float = 0.005
    # Seed of the point draw and noise (each shape adds its index in sorted order).
    seed: int = 0


def reconstruct_settings(catalog: Catalog, overrides: dict[str, Any]) -> tuple[Any, ObservationConfig]:
    """ReconstructConfig and ObservationConfig from the catalog's `reconstruct:` section, then overrides."""
    from shapeflow_model import ConfigError
    from shapeflow_model.reconstruction import ReconstructConfig

    options = {**catalog.options(STAGE), **{k: v for k, v in overrides.items() if v is not None}}
    obs_keys = {f.name for f in fields(ObservationConfig)}
    rec_keys = {f.name for f in fields(ReconstructConfig)}
    where = f"catalog {catalog.name!r}.{STAGE}"
    unknown = sorted(set(options) - obs_keys - rec_keys)
    if unknown:
        raise CatalogError(f"{where}: unknown key(s) {unknown}; valid keys are {sorted(obs_keys | rec_keys)}")
    try:
        rec = ReconstructConfig.from_dict({k: v for k, v in options.items() if k in rec_keys})
    except ConfigError as exc:
        raise CatalogError(f"{where}: {exc}") from exc
    obs = options_from_dict(ObservationConfig, {k: v for k, v in options.items() if k in obs_keys}, where)
    if obs.n_points < MIN_POINTS or obs.noise < 0:
        raise CatalogError(f"{STAGE}: n_points must be >= {MIN_POINTS} and noise >= 0, got {obs}")
    return rec, obs


# ---------------------------------------------------------------------------------------------------
# Reading point clouds


def read_point_cloud(path: str | Path) -> np.ndarray:
    """Points (N, 3) float32 of a PLY (vertices of a point cloud or mesh), XYZ (text, first three
    columns, '#' comments) or NPY ((N, >=3) array) file. InvalidMeshError names the file and the reason."""
    path = Path(path)
    src = str(path)
    suffix = path.suffix.lower()
    if suffix not in POINT_SUFFIXES:
        raise InvalidMeshError(src, f"unknown point cloud format {suffix!r}; supported: {', '.join(POINT_SUFFIXES)}")
    if not path.is_file():
        raise InvalidMeshError(src, "file not found")
    if path.stat().st_size == 0:
        raise InvalidMeshError(src, "file is empty")
    try:
        if suffix == ".npy":
            pts = np.load(path, allow_pickle=False)
        elif suffix == ".xyz":
            pts = np.loadtxt(path, comments="#", ndmin=2)
        else:
            import trimesh

            geom = trimesh.load(path, process=False)
            pts = np.asarray(getattr(geom, "vertices", np.empty((0, 3))))
    except Exception as exc:  # numpy and trimesh raise many types for corrupt files: one error, file named
        raise InvalidMeshError(src, f"cannot read points: {type(exc).__name__}: {exc}") from exc
    pts = np.asarray(pts)
    if pts.ndim != 2 or pts.shape[1] < 3 or not np.issubdtype(pts.dtype, np.number):
        raise InvalidMeshError(src, f"expected an (N, 3) array of numbers, got shape {pts.shape} ({pts.dtype})")
    pts = pts[:, :3].astype(np.float64)
    if not np.isfinite(pts).all():
        raise InvalidMeshError(src, "points contain NaN or infinite values")
    if len(pts) < MIN_POINTS:
        raise InvalidMeshError(src, f"only {len(pts)} points (at least {MIN_POINTS} are needed)")
    if not float(np.ptp(pts, axis=0).max()) > 0:
        raise InvalidMeshError(src, "all points coincide")
    return pts.astype(np.float32)


def load_point_folder(folder: str | Path) -> tuple[dict[str, np.ndarray], dict[str, str], list[dict[str, str]]]:
    """Every point cloud in `folder` (not recursive) -> ({id: points}, {id: file}, failures).

    Ids are the file stems (a clash keeps the suffix: `a.ply`, `a.npy` -> `a_ply`, `a_npy`). Files with
    other suffixes are not point clouds and are left alone. Each unreadable file gives a failure
    {"file", "reason"} and the others go on. CatalogError if the folder does not exist.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise CatalogError(f"point cloud folder {folder} does not exist")
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in POINT_SUFFIXES)
    stems: dict[str, int] = {}
    for p in files:
        stems[p.stem] = stems.get(p.stem, 0) + 1
    points, sources, failures = {}, {}, []
    for p in files:
        oid = p.stem if stems[p.stem] == 1 else f"{p.stem}_{p.suffix.lower().lstrip('.')}"
        try:
            points[oid] = read_point_cloud(p)
            sources[oid] = str(p)
        except InvalidMeshError as exc:
            failures.append({"file": str(p), "observation": oid, "reason": exc.reason})
    return points, sources, failures


def normalise_points(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Bounding box centred at the origin, longest side 1 -> (normalised, center, scale); invert with
    x = normalised / scale + center (the preprocessing's convention)."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    center = (lo + hi) / 2.0
    scale = 1.0 / float((hi - lo).max())
    return ((points - center) * scale).astype(np.float32), center.astype(np.float64), scale


# ---------------------------------------------------------------------------------------------------
# Ground truth and scoring (plain functions: the flow's tasks and bench/ use them)


def ground_truth(store_path: Path, shape_id: str, n_surface: int = GT_SURFACE_POINTS) -> dict[str, np.ndarray]:
    """A preprocessed shape's evaluation data: `n_surface` points with normals sampled on its mesh
    (seeded), and its uniform occupancy points and labels (the first stats["n_occupancy_uniform"])."""
    arrays, attrs = store.read_record(
        store_path, "shapes", shape_id, ["vertices", "faces", "occupancy_points", "occupancy", "surface_points"]
    )
    n_uniform = int(attrs.get("stats", {}).get("n_occupancy_uniform", len(arrays["occupancy"])))
    pts, nrm = sample_surface(arrays["vertices"], arrays["faces"], n_surface, seed=0, source=shape_id)
    return {
        "points": pts,
        "normals": nrm,
        "occ_points": arrays["occupancy_points"][:n_uniform],
        "occ": arrays["occupancy"][:n_uniform],
        "surface_points": arrays["surface_points"],
    }


def score_meshes(gt: dict[str, np.ndarray], meshes: dict[str, tuple[np.ndarray, np.ndarray] | None]) -> dict:
    """{method: MeshScores as dict} for predicted meshes {method: (vertices, faces) or None (failed)}."""
    out = {}
    for method, mesh in meshes.items():
        v, f = (None, None) if mesh is None else mesh
        scores = evaluate_mesh(v, f, gt["points"], gt["normals"], gt["occ_points"], gt["occ"])
        out[method] = asdict(scores)
    return out


def summary_table(
    per_method: dict[str, list[dict[str, Any]]],
    seconds: dict[str, float] | None = None,
    labels: dict[str, str] | None = None,
) -> str:
    """The Markdown table of method means (worst-case scores included for failures), with the paper's
    Table 1 ShapeFlow and OccNet rows (ShapeNet, 13 classes) beside ours for scale. Row names: `labels`,
    else METHODS, else the key."""
    rows = {}
    for method, scores in per_method.items():
        row = summarise([MeshScores(**s) for s in scores])
        if seconds and method in seconds:
            row["seconds"] = seconds[method]
        rows[(labels or {}).get(method) or METHODS.get(method, method)] = row
    for name in ("ShapeFlow", "OccNet"):
        rows[f"paper Table 1: {name} (ShapeNet)"] = dict(PAPER_TABLE1[name])
    columns = {
        "chamfer_l1_x10": "Chamfer-L1 x10",
        "chamfer_l1": "Chamfer-L1",
        "iou": "IoU",
        "normal_consistency": "NC",
        "seconds": "s / shape",
        "n": "shapes",
        "n_failed": "failed",
    }
    return markdown_table(rows, columns)


# ---------------------------------------------------------------------------------------------------
# Tasks


def _training_shapes(store_path: Path, model: dict[str, Any], latents: dict[str, np.ndarray]):
    from shapeflow_model.reconstruction import Template

    train_ids = sorted(sid for sid, info in model["shapes"].items() if info.get("origin") == "train")
    if not train_ids:
        raise StoreError("the current model lists no training shapes to retrieve from")
    templates, points = {}, {}
    for sid in train_ids:
        arrays, _ = store.read_record(store_path, "shapes", sid, ["vertices", "faces", "surface_points"])
        points[sid] = arrays["surface_points"]
        templates[sid] = Template(arrays["vertices"], arrays["faces"], arrays["surface_points"])
    return train_ids, {sid: latents[sid] for sid in train_ids}, points, templates


@task(name="reconstruct-observations", cache_policy=NO_CACHE)
def reconstruct_task(
    store_path: Path,
    model: dict[str, Any],
    observations: dict[str, np.ndarray],
    rec_cfg: Any,
    with_baselines: bool,
    show_progress: bool,
) -> dict[str, Any]:
    """Embed all observations once, then reconstruct with (when enabled) and without fine-tuning."""
    from tqdm import tqdm

    from shapeflow_model import load_model
    from shapeflow_model.reconstruction import embed_observations, nearest_by_chamfer, reconstruct

    net, _, _ = load_model(model["checkpoint"])
    latents = load_latent_table(Path(model["latent_table"]))
    train_ids, train_lat, train_points, templates = _training_shapes(store_path, model, latents)
    emb = embed_observations(net, train_lat, train_points, observations, rec_cfg)
    runs = {
        "shapeflow": reconstruct(
            net, train_lat, train_points, templates, observations, rec_cfg.replace(finetune_iterations=0), embedding=emb
        )
    }
    if rec_cfg.finetune_iterations > 0:
        bar = tqdm(total=len(observations), desc="fine-tune", unit="shape", disable=not show_progress)
        runs["shapeflow_finetuned"] = reconstruct(
            net,
            train_lat,
            train_points,
            templates,
            observations,
            rec_cfg,
            embedding=emb,
            progress=lambda stage, done, total: bar.update(done - bar.n),
        )
        bar.close()
    nearest = nearest_by_chamfer(observations, train_points, seed=rec_cfg.seed) if with_baselines else {}
    # The retrieval-only baseline: the nearest training shape in latent space, whatever `retrieval` is.
    lat_np = {sid: np.asarray(v, np.float32) for sid, v in train_lat.items()}
    latent_nearest = {oid: str(nearest_to_latent(lat_np, z, 1)[0]) for oid, z in emb.latents.items()}
    return {
        "runs": runs,
        "nearest": nearest,
        "latent_nearest": latent_nearest,
        "templates": templates,
        "embed_seconds": emb.seconds,
    }


@task(name="score-reconstructions", cache_policy=NO_CACHE)
def score_chunk(store_path: Path, jobs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """jobs: [{observation, shape_id, meshes: {method: (V, F) or None}}] -> per-observation scores."""
    out = []
    for job in jobs:
        started = time.perf_counter()
        try:
            gt = ground_truth(store_path, job["shape_id"])
            out.append(
                {
                    "shape_id": job["observation"],
                    "status": "ok",
                    "scores": score_meshes(gt, job["meshes"]),
                    "seconds": time.perf_counter() - started,
                }
            )
        except (ShapeFlowError, ValueError) as exc:
            out.append({"shape_id": job["observation"], "status": "failed", "reason": f"{type(exc).__name__}: {exc}"})
    return out


# ---------------------------------------------------------------------------------------------------
# Writing


def _write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    import trimesh

    path.parent.mkdir(parents=True, exist_ok=True)
    trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces), process=False).export(path)


def _swap_in(tmp: Path, final: Path) -> None:
    """Replace folder `final` by `tmp` (old one renamed aside first, then removed)."""
    trash = None
    if final.exists():
        trash = final.with_name(f".old-{final.name}-{uuid.uuid4().hex[:8]}")
        os.rename(final, trash)
    os.rename(tmp, final)
    if trash is not None:
        shutil.rmtree(trash, ignore_errors=True)


# ---------------------------------------------------------------------------------------------------
# Flow


def _observations_from_store(
    store_path: Path, shape_ids: list[str], obs_cfg: ObservationConfig
) -> dict[str, np.ndarray]:
    from shapeflow_model.reconstruction import noisy_observation

    out = {}
    for k, sid in enumerate(sorted(shape_ids)):
        pts = store.read_record(store_path, "shapes", sid, ["surface_points"])[0]["surface_points"]
        out[sid] = noisy_observation(pts, obs_cfg.n_points, obs_cfg.noise, seed=obs_cfg.seed + k)
    return out


@flow(name="reconstruct")
def reconstruct_flow(
    catalog_name: str,
    catalog_file: str = "data_catalog.yaml",
    input_dir: str | None = None,
    heldout: str | None = None,
    fine_tune: bool | None = None,
    top_k: int | None = None,
    retrieval: str | None = None,
    n_points: int | None = None,
    noise: float | None = None,
    normalize: bool = True,
    force: bool = False,
    show_progress: bool = True,
) -> dict[str, Any]:
    """Reconstruct point clouds (a folder, a held-out catalog, or the model's held-out shapes) with the
    catalog's trained space; write meshes and the metrics table. Returns a summary."""
    started = time.perf_counter()
    catalog = load_catalog(catalog_file, catalog_name)
    if input_dir and heldout:
        raise CatalogError("reconstruct: give either a folder of point clouds or a held-out catalog, not both")
    overrides = {"top_k": top_k, "retrieval": retrieval, "n_points": n_points, "noise": noise}
    if fine_tune is False:
        overrides["finetune_iterations"] = 0
    rec_cfg, obs_cfg = reconstruct_settings(catalog, overrides)
    model = current_model(catalog)
    out_dir = Path(catalog.paths["reports"]) / "reconstruction"

    failures: list[dict[str, str]] = []
    sources: dict[str, str] = {}
    transforms: dict[str, tuple[np.ndarray, float]] = {}
    gt_store: Path | None = None
    if input_dir:
        raw, sources, failures = load_point_folder(input_dir)
        observations = {}
        for oid, pts in raw.items():
            if normalize:
                observations[oid], center, scale = normalise_points(pts)
                transforms[oid] = (center, scale)
            else:
                observations[oid] = pts
        input_kind = f"folder {input_dir}"
        input_key = {oid: file_sha256(Path(p)) for oid, p in sources.items()}
    else:
        if heldout:
            source_catalog = load_catalog(catalog_file, heldout)
            ids = ready_shapes(source_catalog)
            input_kind = f"held-out catalog {heldout!r}"
        else:
            source_catalog = catalog
            ids = sorted(sid for sid, info in model["shapes"].items() if info.get("origin") == "validation")
            if not ids:
                raise StoreError(
                    f"catalog {catalog.name!r}: the model holds no shape out of training; "
                    f"pass a folder of point clouds or a held-out catalog"
                )
            input_kind = f"the model's {len(ids)} held-out shapes of {catalog.name!r}"
        gt_store = source_catalog.store_path
        pkeys = preprocess_keys(source_catalog)
        observations = _observations_from_store(gt_store, ids, obs_cfg)
        sources = {sid: f"{source_catalog.name}/{sid}" for sid in ids}
        input_key = {sid: pkeys.get(sid) for sid in ids}

    key = content_key(
        STAGE,
        model["checkpoint_sha"],
        model["latent_table_sha"],
        input_key,
        rec_cfg.to_dict(),
        asdict(obs_cfg),
        normalize,
        sorted(f["file"] for f in failures),
    )
    previous = out_dir / "metrics.json"
    if not force and previous.is_file():
        try:
            old = json.loads(previous.read_text())
        except (OSError, json.JSONDecodeError):
            old = {}
        if old.get("key") == key:
            summary = dict(old.get("summary", {}))
            summary.update(note="up to date: nothing to do", seconds=time.perf_counter() - started)
            return summary

    summary: dict[str, Any] = {
        "catalog": catalog.name,
        "input": input_kind,
        "observations": len(observations),
        "failed": failures,
        "folder": str(out_dir),
    }
    result = {"runs": {}, "nearest": {}, "latent_nearest": {}, "templates": {}, "embed_seconds": 0.0}
    if observations:
        result = reconstruct_task(catalog.store_path, model, observations, rec_cfg, gt_store is not None, show_progress)
    runs = result["runs"]
    primary = "shapeflow_finetuned" if "shapeflow_finetuned" in runs else "shapeflow"
    templates = result["templates"]

    tmp = out_dir.with_name(f".tmp-{out_dir.name}-{uuid.uuid4().hex[:8]}")
    (tmp / "meshes").mkdir(parents=True)
    per_obs: dict[str, dict[str, Any]] = {}
    for oid in observations:
        rec = runs[primary][oid]
        center, scale = transforms.get(oid, (np.zeros(3), 1.0))
        files = []
        for rank, cand in enumerate(rec.candidates, 1):
            path = tmp / "meshes" / oid / f"rank{rank}__{cand.template_id}.ply"
            _write_ply(path, cand.vertices / scale + center, cand.faces)
            files.append(str(out_dir / path.relative_to(tmp)))
        _write_ply(tmp / "meshes" / f"{oid}.ply", rec.best.vertices / scale + center, rec.best.faces)
        per_obs[oid] = {
            "source": sources.get(oid, oid),
            "best": str(out_dir / "meshes" / f"{oid}.ply"),
            "retrieved": rec.retrieved,
            "ranking": [
                {"template": c.template_id, "fit_chamfer_l1": c.fit, "latent_distance": c.latent_distance, "file": f}
                for c, f in zip(rec.candidates, files, strict=True)
            ],
            "seconds": {m: runs[m][oid].seconds for m in runs},
            "normalisation": {"center": list(map(float, center)), "scale": float(scale)} if oid in transforms else None,
        }

    per_method: dict[str, list[dict[str, Any]]] = {}
    if gt_store is not None and observations:
        jobs = []
        for oid in observations:
            meshes = {m: (runs[m][oid].best.vertices, runs[m][oid].best.faces) for m in runs}
            retrieved = templates[result["latent_nearest"][oid]]
            meshes["retrieval"] = (retrieved.vertices, retrieved.faces)
            near = templates[result["nearest"][oid][0]]
            meshes["nearest_chamfer"] = (near.vertices, near.faces)
            jobs.append({"observation": oid, "shape_id": oid, "meshes": meshes})

        scored = run_chunks(
            lambda chunk: score_chunk.submit(gt_store, chunk),
            chunked(jobs, 2),
            store_path=catalog.store_path,
            stage=STAGE,
            describe=lambda job: (job["observation"], sources.get(job["observation"], job["observation"]), key),
            desc="score reconstructions",
            show_progress=show_progress,
        )
        order = [
            m
            for m in ("shapeflow_finetuned", "shapeflow", "retrieval", "nearest_chamfer")
            if m in runs or m in ("retrieval", "nearest_chamfer")
        ]
        for item in scored:
            oid = item["shape_id"]
            if item["status"] != "ok":
                source = sources.get(oid, oid)
                failures.append({"observation": oid, "file": source, "reason": item["reason"]})
                store.write_failure(catalog.store_path, STAGE, oid, source, item["reason"], key)
                item["scores"] = {m: asdict(MeshScores.worst(item["reason"])) for m in order}
            per_obs[oid]["scores"] = item["scores"]
            per_obs[oid]["nearest_chamfer_template"] = result["nearest"][oid][0]
            per_obs[oid]["nearest_latent_template"] = result["latent_nearest"][oid]
        per_method = {m: [per_obs[oid]["scores"][m] for oid in observations] for m in order}

    seconds = {m: float(np.mean([runs[m][oid].seconds for oid in observations])) for m in runs} if observations else {}
    # metrics.md is a bare table (the HTML report embeds it as one); the prose goes to notes.md.
    notes = [f"Input: {input_kind}; {len(observations)} observation(s), {len(failures)} failed.", ""]
    if gt_store is not None:
        notes.append(
            f"{obs_cfg.n_points} surface points + Gaussian noise sigma {obs_cfg.noise} (unit cube; the reference "
            "code's value, the paper text says 0.05); complete meshes scored with OccNet's metrics "
            f"({GT_SURFACE_POINTS} points per surface, IoU on the uniform occupancy points)."
        )
        retrieval = "latent retrieval" if rec_cfg.retrieval == "latent" else "fit retrieval"
        labels = {m: f"{METHODS[m]}, {retrieval}" for m in ("shapeflow", "shapeflow_finetuned")}
        table = summary_table(per_method, seconds, labels)
    else:
        rows = {
            oid: {"fit": runs[primary][oid].best.fit, "seconds": runs[primary][oid].seconds} for oid in observations
        }
        table = markdown_table(
            rows, {"fit": "Chamfer-L1 to the input points (unit cube)", "seconds": "s"}, first_header="Observation"
        )
    notes += [f"- FAILED {f['file']}: {f['reason']}" for f in failures]
    (tmp / "metrics.md").write_text(table)
    (tmp / "notes.md").write_text("\n".join(notes) + "\n\n" + table)
    summary.update(
        methods={m: summarise([MeshScores(**s) for s in v]) for m, v in per_method.items()},
        seconds_per_shape=seconds,
        embed_seconds=result["embed_seconds"],
        failed=failures,
    )
    record = {
        "key": key,
        "last_run": now(),
        "checkpoint": model["checkpoint"],
        "config": rec_cfg.to_dict(),
        "observation": asdict(obs_cfg) if gt_store is not None else None,
        "normalize": normalize if input_dir else None,
        "observations": per_obs,
        "failures": failures,
        "summary": summary,
    }
    (tmp / "metrics.json").write_text(json.dumps(record, indent=1, default=str))
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    _swap_in(tmp, out_dir)
    summary["seconds"] = time.perf_counter() - started
    return summary
