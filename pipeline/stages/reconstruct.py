"""Stage `reconstruct`: complete meshes from sparse point clouds, by retrieval and deformation.

Inputs (`Inputs`), one of: a folder of point clouds (PLY / XYZ / NPY, no ground truth; each normalised to
the unit cube by its bounding box unless asked not to, the output meshes moved back to the input's
frame; an unreadable file is recorded and the others go on); a held-out preprocessed catalog, whose
shapes give the paper's input (`n_points` surface points plus Gaussian noise of std `noise`; reference
code 0.005 on the unit cube, the paper text says 0.05) with their meshes as ground truth; or the trained
model's own held-out (validation) shapes. Only the model's training shapes are retrieved.

`reconstruct_all` embeds all observations once, then reconstructs with (when enabled) and without
fine-tuning; with ground truth the meshes are scored (`SCORING`, OccNet metrics) for ShapeFlow and two
undeformed baselines: the nearest training shape in latent space, and the one nearest the input points by
Chamfer. `write_outputs` writes (`pipeline.layout.ReconstructionFiles`) meshes, the bare table the HTML
report embeds, notes and a JSON record keyed by everything that changes them.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable, Collection, Mapping
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import store
from pipeline.config import load_config
from pipeline.errors import CatalogError, ConfigError, InvalidMeshError, StoreError
from pipeline.files import atomic_write, content_key, file_sha256, read_json, write_json
from pipeline.geometry import normalise_to_unit_cube, sample_surface
from pipeline.layout import ReconstructionFiles
from pipeline.metrics import PAPER_TABLE1, MeshScores, evaluate_mesh, markdown_table, summarise
from pipeline.readers import POINT_SUFFIXES, read_points
from pipeline.records import ModelManifest
from pipeline.stages.base import Item, ItemStage, Outcome, now

STAGE = "reconstruct"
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

    n_points: int = 300
    """Surface points per observation (paper: 300)."""
    noise: float = 0.005
    """Std of the Gaussian noise in unit-cube units (reference code 0.005; the paper text says 0.05)."""
    seed: int = 0
    """Seed of the point draw and noise (each shape adds its index in sorted order)."""

    def __post_init__(self) -> None:
        if self.n_points < MIN_POINTS or self.noise < 0:
            raise ConfigError(f"n_points must be >= {MIN_POINTS} and noise >= 0, got {self.n_points}, {self.noise}")


@dataclass(frozen=True)
class ReconstructSettings:
    """The catalog's `reconstruct:` section: one flat mapping of ObservationConfig and ReconstructConfig keys
    (`seed` sets both)."""

    observation: ObservationConfig = field(default_factory=ObservationConfig)
    model: Any = None  # shapeflow_model.ReconstructConfig

    @classmethod
    def from_section(cls, data: Mapping[str, Any], where: str = STAGE) -> ReconstructSettings:
        from shapeflow_model import ReconstructConfig

        obs_keys = {f.name for f in fields(ObservationConfig)}
        rec_keys = {f.name for f in fields(ReconstructConfig)}
        unknown = sorted(set(data) - obs_keys - rec_keys)
        if unknown:
            raise ConfigError(f"{where}: unknown key(s) {unknown}; valid keys are {sorted(obs_keys | rec_keys)}")
        return cls(
            load_config(ObservationConfig, {k: v for k, v in data.items() if k in obs_keys}, where),
            load_config(ReconstructConfig, {k: v for k, v in data.items() if k in rec_keys}, where),
        )

    def with_overrides(self, where: str = STAGE, **overrides: Any) -> ReconstructSettings:
        """These settings with the command's overrides (None: not given) applied once, each checked by its
        class (a ConfigError naming `where`)."""
        given = {k: v for k, v in overrides.items() if v is not None}
        obs = {k: v for k, v in given.items() if k in {f.name for f in fields(ObservationConfig)}}
        rec = {k: v for k, v in given.items() if k not in obs}
        try:
            return dataclasses.replace(
                self,
                observation=dataclasses.replace(self.observation, **obs),
                model=dataclasses.replace(self.model, **rec),
            )
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{where}: {exc}") from exc


# ---------------------------------------------------------------------------------------------------
# Inputs


@dataclass
class Inputs:
    """The observations to reconstruct, where they came from, and what identifies them."""

    kind: str  # described for the notes, e.g. "folder clouds/"
    observations: dict[str, np.ndarray] = field(default_factory=dict)  # {id: points (N, 3) float32}
    sources: dict[str, str] = field(default_factory=dict)  # {id: file or catalog/shape}
    keys: dict[str, str | None] = field(default_factory=dict)  # {id: content key of its source}
    failures: list[dict[str, str]] = field(default_factory=list)  # [{observation, file, reason}]
    transforms: dict[str, tuple[np.ndarray, float]] = field(default_factory=dict)  # {id: (center, scale)}
    gt_store: Path | None = None  # the store holding the ground truth meshes, if any


def load_point_folder(folder: str | Path, normalize: bool = True) -> Inputs:
    """Every point cloud in `folder` (not recursive). Ids are file stems (a clash keeps the suffix:
    `a.ply`, `a.npy` -> `a_ply`, `a_npy`); other files are left alone; each unreadable file gives a failure
    and the others go on. With `normalize`, each cloud goes to the unit cube by its bounding box."""
    folder = Path(folder)
    if not folder.is_dir():
        raise CatalogError(f"point cloud folder {folder} does not exist")
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in POINT_SUFFIXES)
    stems = [p.stem for p in files]
    inputs = Inputs(kind=f"folder {folder}")
    for p in files:
        oid = p.stem if stems.count(p.stem) == 1 else f"{p.stem}_{p.suffix.lower().lstrip('.')}"
        try:
            points = read_points(p, MIN_POINTS)
        except InvalidMeshError as exc:
            inputs.failures.append({"file": str(p), "observation": oid, "reason": exc.reason})
            continue
        if normalize:
            normalised, center, scale = normalise_to_unit_cube(points)
            points, inputs.transforms[oid] = normalised.astype(np.float32), (center, scale)
        inputs.observations[oid], inputs.sources[oid], inputs.keys[oid] = points, str(p), file_sha256(p)
    return inputs


def inputs_from_store(
    store_path: Path, catalog_name: str, shape_ids: list[str], keys: dict[str, str], obs: ObservationConfig, kind: str
) -> Inputs:
    """The paper's noisy sparse observations of preprocessed shapes, their meshes the ground truth."""
    from shapeflow_model import noisy_observation

    inputs = Inputs(kind=kind, gt_store=store_path)
    for k, sid in enumerate(sorted(shape_ids)):
        pts = store.read_record(store_path, "shapes", sid, ["surface_points"])[0]["surface_points"]
        inputs.observations[sid] = noisy_observation(pts, obs.n_points, obs.noise, seed=obs.seed + k)
        inputs.sources[sid], inputs.keys[sid] = f"{catalog_name}/{sid}", keys.get(sid)
    return inputs


def run_key(model: ModelManifest, inputs: Inputs, settings: ReconstructSettings, normalize: bool) -> str:
    """The outputs' cache key: the model, the inputs and every setting that changes them."""
    return content_key(
        STAGE,
        model.checkpoint_sha,
        model.latent_table_sha,
        inputs.keys,
        settings.model.to_dict(),
        asdict(settings.observation),
        normalize,
        sorted(f["file"] for f in inputs.failures),
    )


def check_out_folder(folder: Path) -> None:
    """An output folder must be new, empty or an earlier run's (which is kept, `keep_earlier`)."""
    foreign = folder.is_dir() and any(folder.iterdir()) and not ReconstructionFiles(folder).record.is_file()
    if folder.is_file() or foreign:
        raise CatalogError(f"reconstruct --out {folder}: exists and holds no reconstruction; give a new folder")


def keep_earlier(files: ReconstructionFiles) -> Path | None:
    """Move an earlier run's outputs aside, to a sibling folder named by when it ran (`reconstruction-
    20261213T101500`), so that a new run does not replace them; returns where they went (None: none)."""
    if not files.folder.is_dir() or not any(files.folder.iterdir()):
        return None
    ran = (read_json(files.record) or {}).get("last_run") or ""
    stamp = ran.replace("-", "").replace(":", "")[:15] or time.strftime("%Y%m%dT%H%M%S")
    kept = files.folder.with_name(f"{files.folder.name}-{stamp}")
    for k in range(2, 1000):
        if not kept.exists():
            break
        kept = files.folder.with_name(f"{files.folder.name}-{stamp}-{k}")
    os.rename(files.folder, kept)
    return kept


def cached_summary(files: ReconstructionFiles, key: str) -> dict[str, Any] | None:
    """The summary of the outputs in `files` when they were made under `key`."""
    record = read_json(files.record) or {}
    return dict(record.get("summary", {})) if record.get("key") == key else None


# ---------------------------------------------------------------------------------------------------
# Reconstruction, scoring


def ground_truth(store_path: Path, shape_id: str, n_surface: int = GT_SURFACE_POINTS) -> dict[str, np.ndarray]:
    """A preprocessed shape's evaluation data: `n_surface` points with normals sampled on its mesh
    (seeded), and its uniform occupancy points and labels (the first stats["n_occupancy_uniform"])."""
    names = ["vertices", "faces", "occupancy_points", "occupancy", "surface_points"]
    arrays, attrs = store.read_record(store_path, "shapes", shape_id, names)
    n_uniform = int(attrs.get("stats", {}).get("n_occupancy_uniform", len(arrays["occupancy"])))
    surface = sample_surface(arrays["vertices"], arrays["faces"], n_surface, 0, source=shape_id)
    return {
        "points": surface.points,
        "normals": surface.normals,
        "occ_points": arrays["occupancy_points"][:n_uniform],
        "occ": arrays["occupancy"][:n_uniform],
        "surface_points": arrays["surface_points"],
    }


def score_meshes(gt: dict[str, np.ndarray], meshes: dict[str, tuple[np.ndarray, np.ndarray] | None]) -> dict:
    """{method: MeshScores as dict} for predicted meshes {method: (vertices, faces) or None (failed)}."""
    out = {}
    for method, mesh in meshes.items():
        v, f = (None, None) if mesh is None else mesh
        out[method] = asdict(evaluate_mesh(v, f, gt["points"], gt["normals"], gt["occ_points"], gt["occ"]))
    return out


def _score(item: Item, gt_store: Path) -> dict[str, Any]:
    shape_id, meshes = item.data
    return {"scores": score_meshes(ground_truth(gt_store, shape_id), meshes)}


def _prepare(gt_store: Path) -> Path:
    return gt_store


# Scoring one observation's meshes against its ground truth: an item stage whose outcomes are the results.
SCORING = ItemStage(name=STAGE, group=None, prepare=_prepare, run=_score, chunk_size=2, unit="shape")


def member_shapes(store_path: Path, model: ModelManifest, latents: dict[str, np.ndarray], exclude=()):
    """(latents, surface points, Templates) of the shapes retrieved: every shape of the space, those trained
    on, those held out for validation and those embedded later (each has its fitted latent), but those in
    `exclude` (the observed shapes themselves, when they are members: the model's held-out shapes)."""
    from shapeflow_model import Template

    train_ids = sorted(set(model.shapes) - set(exclude))
    if not train_ids:
        raise StoreError("the current model lists no shapes to retrieve from")
    points, templates = {}, {}
    for sid in train_ids:
        arrays, _ = store.read_record(store_path, "shapes", sid, ["vertices", "faces", "surface_points"])
        points[sid] = arrays["surface_points"]
        templates[sid] = Template(arrays["vertices"], arrays["faces"], arrays["surface_points"])
    return {sid: latents[sid] for sid in train_ids}, points, templates


def reconstruct_all(
    store_path: Path,
    model: ModelManifest,
    observations: dict[str, np.ndarray],
    rec_cfg: Any,
    with_baselines: bool,
    progress: Callable[[str, int, int], None] | None = None,
    exclude: Collection[str] = (),
) -> dict[str, Any]:
    """Embed all observations once, then reconstruct without and (when enabled) with fine-tuning; the shapes
    in `exclude` are not retrieved (member_shapes).
    Returns {"runs": {method: {id: Reconstruction}}, "nearest", "latent_nearest", "templates", "embed_seconds"}."""
    from shapeflow_model import embed_observations, load_model, nearest_by_chamfer, nearest_to_latent, reconstruct

    net, _, _ = load_model(model.checkpoint)
    train_lat, train_points, templates = member_shapes(store_path, model, model.latents(), exclude)
    emb = embed_observations(net, train_lat, train_points, observations, rec_cfg)
    shared = (net, train_lat, train_points, templates, observations)
    runs = {"shapeflow": reconstruct(*shared, rec_cfg.replace(finetune_iterations=0), embedding=emb)}
    if rec_cfg.finetune_iterations > 0:
        runs["shapeflow_finetuned"] = reconstruct(*shared, rec_cfg, embedding=emb, progress=progress)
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


def scoring_items(inputs: Inputs, result: dict[str, Any], key: str) -> list[Item]:
    """One item per observation: every method's best mesh and the two baselines' templates."""
    runs, templates, items = result["runs"], result["templates"], []
    for oid in inputs.observations:
        meshes = {m: (runs[m][oid].best.vertices, runs[m][oid].best.faces) for m in runs}
        baselines = {"retrieval": result["latent_nearest"][oid], "nearest_chamfer": result["nearest"][oid][0]}
        for method, template in baselines.items():
            meshes[method] = (templates[template].vertices, templates[template].faces)
        items.append(Item(oid, key, inputs.sources.get(oid, oid), (oid, meshes)))
    return items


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
# Writing


def _write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray) -> str:
    import trimesh

    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces), process=False)
    atomic_write(path, mesh.export(file_type="ply"))
    return str(path)


def write_meshes(tmp: ReconstructionFiles, inputs: Inputs, result: dict) -> dict:
    """Every observation's best mesh and ranked candidates into `tmp`, back in the input's frame; returns the
    per-observation record (files named relative to the run's folder, which may move: `keep_earlier`)."""
    runs = result["runs"]
    primary = "shapeflow_finetuned" if "shapeflow_finetuned" in runs else "shapeflow"
    per_obs = {}
    for oid in inputs.observations:
        rec = runs[primary][oid]
        center, scale = inputs.transforms.get(oid, (np.zeros(3), 1.0))
        ranking = []
        for rank, cand in enumerate(rec.candidates, 1):
            _write_ply(tmp.candidate_mesh(oid, rank, cand.template_id), cand.vertices / scale + center, cand.faces)
            ranking.append(
                {
                    "template": cand.template_id,
                    "fit_chamfer_l1": cand.fit,
                    "latent_distance": cand.latent_distance,
                    "file": str(tmp.candidate_mesh(oid, rank, cand.template_id).relative_to(tmp.folder)),
                }
            )
        _write_ply(tmp.best_mesh(oid), rec.best.vertices / scale + center, rec.best.faces)
        per_obs[oid] = {
            "source": inputs.sources.get(oid, oid),
            "best": str(tmp.best_mesh(oid).relative_to(tmp.folder)),
            "retrieved": rec.retrieved,
            "ranking": ranking,
            "seconds": {m: runs[m][oid].seconds for m in runs},
            "normalisation": {"center": list(map(float, center)), "scale": float(scale)}
            if oid in inputs.transforms
            else None,
        }
    return per_obs


def add_scores(per_obs: dict, inputs: Inputs, result: dict, outcomes: list[Outcome]) -> dict[str, list[dict]]:
    """Scores into the per-observation record (a failed scoring counts at the worst scores); per method."""
    order = [m for m in METHODS if m in result["runs"] or m in ("retrieval", "nearest_chamfer")]
    for outcome in outcomes:
        oid = outcome.id
        scores = outcome.info.get("scores")
        if not outcome.ok:
            inputs.failures.append({"observation": oid, "file": inputs.sources.get(oid, oid), "reason": outcome.reason})
            scores = {m: asdict(MeshScores.worst(outcome.reason)) for m in order}
        per_obs[oid].update(
            scores=scores,
            nearest_chamfer_template=result["nearest"][oid][0],
            nearest_latent_template=result["latent_nearest"][oid],
        )
    return {m: [per_obs[oid]["scores"][m] for oid in inputs.observations] for m in order}


def write_tables(
    tmp: ReconstructionFiles, inputs: Inputs, result: dict, per_method: dict, settings: ReconstructSettings
) -> dict[str, float]:
    """The bare table (the HTML report embeds it) and the notes; returns the seconds per shape per method."""
    runs, obs, rec_cfg = result["runs"], settings.observation, settings.model
    ids = list(inputs.observations)
    seconds = {m: float(np.mean([runs[m][oid].seconds for oid in ids])) for m in runs} if ids else {}
    notes = [f"Input: {inputs.kind}; {len(ids)} observation(s), {len(inputs.failures)} failed.", ""]
    if inputs.gt_store is not None:
        notes.append(
            f"{obs.n_points} surface points + Gaussian noise sigma {obs.noise} (unit cube; the reference "
            "code's value, the paper text says 0.05); complete meshes scored with OccNet's metrics "
            f"({GT_SURFACE_POINTS} points per surface, IoU on the uniform occupancy points)."
        )
        retrieval = "latent retrieval" if rec_cfg.retrieval == "latent" else "fit retrieval"
        labels = {m: f"{METHODS[m]}, {retrieval}" for m in ("shapeflow", "shapeflow_finetuned")}
        table = summary_table(per_method, seconds, labels)
    else:
        primary = "shapeflow_finetuned" if "shapeflow_finetuned" in runs else "shapeflow"
        rows = {oid: {"fit": runs[primary][oid].best.fit, "seconds": runs[primary][oid].seconds} for oid in ids}
        columns = {"fit": "Chamfer-L1 to the input points (unit cube)", "seconds": "s"}
        table = markdown_table(rows, columns, first_header="Observation")
    notes += [f"- FAILED {f['file']}: {f['reason']}" for f in inputs.failures]
    atomic_write(tmp.table, table)
    atomic_write(tmp.notes, "\n".join(notes) + "\n\n" + table)
    return seconds


def write_record(
    tmp: ReconstructionFiles,
    key: str,
    model: ModelManifest,
    settings: ReconstructSettings,
    normalize: bool | None,
    per_obs: dict,
    inputs: Inputs,
    summary: dict,
) -> None:
    write_json(
        tmp.record,
        {
            "key": key,
            "last_run": now(),
            "checkpoint": model.checkpoint,
            "config": settings.model.to_dict(),
            "observation": asdict(settings.observation) if inputs.gt_store is not None else None,
            "normalize": normalize,
            "observations": per_obs,
            "failures": inputs.failures,
            "summary": summary,
        },
    )


def method_means(per_method: dict[str, list[dict]]) -> dict[str, dict[str, float]]:
    return {m: summarise([MeshScores(**s) for s in scores]) for m, scores in per_method.items()}


NO_RESULT = {"runs": {}, "nearest": {}, "latent_nearest": {}, "templates": {}, "embed_seconds": 0.0}
