"""Prefect flow `assets`: the deformed asset library.

For each target shape, its top-k templates (nearest in latent space) are deformed into it: the
template's own mesh (its style: connectivity, details) moved by Phi_template->target (the target's
structure). Each asset is written as PLY and GLB, every vertex annotated with its canonical coordinates
(also as RGB colour), the part label transferred from the target, and the index of its corresponding
target vertex; the per-vertex maps also go to the store (`assets/<asset_id>`), and an index of the
library (CSV + Parquet) lists every asset with its quality figures. Cached per asset on the canonical
keys of both shapes and the model.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from prefect import flow, task
from prefect.cache_policies import NO_CACHE

from flows.common import chunked, content_key, current_model, now, options_from_dict, run_chunks
from flows.correspond import load_canonical_shape
from flows.train import load_latent_table
from pipeline import store
from pipeline.assets import asset_quality, write_asset_glb, write_asset_ply, write_library_index
from pipeline.catalog import load_catalog
from pipeline.correspondence import nearest_correspondence, transfer_labels
from pipeline.errors import StoreError
from shapeflow_model import nearest_in_latent

STAGE = "assets"


@dataclass(frozen=True)
class AssetsConfig:
    """Options of the `assets:` section of a catalog."""

    # Templates deformed into each target (nearest in latent space first).
    top_k: int = 3
    # Mesh formats written per asset.
    formats: tuple[str, ...] = ("ply", "glb")
    # Points sampled on the deformed mesh for its Chamfer-L1 to the target.
    quality_samples: int = 30_000

    def __post_init__(self) -> None:
        bad = sorted(set(self.formats) - {"ply", "glb"})
        if bad:
            raise ValueError(f"formats: unknown format(s) {bad}; valid are ['glb', 'ply']")
        if self.top_k < 1:
            raise ValueError("top_k must be >= 1")

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "assets") -> AssetsConfig:
        return options_from_dict(cls, data, where)


def asset_id(template: str, target: str) -> str:
    return f"{template}__to__{target}"


@task(name="build-assets", cache_policy=NO_CACHE)
def assets_chunk(
    store_path: Path,
    assets_dir: Path,
    checkpoint: str,
    jobs: list[dict[str, Any]],
    latents: dict[str, np.ndarray],
    cfg: AssetsConfig,
) -> list[dict]:
    """jobs: [{target, template, key}]. Writes the files and store records; returns index rows."""
    from shapeflow_model import deform_points, load_model

    model, _, _ = load_model(checkpoint)
    cache: dict[str, dict[str, np.ndarray]] = {}

    def shape(sid: str) -> dict[str, np.ndarray]:
        if sid not in cache:
            cache[sid] = load_canonical_shape(store_path, sid)
            cache[sid]["surface_normals"] = store.read_record(store_path, "shapes", sid, ["surface_normals"])[0][
                "surface_normals"
            ]
        return cache[sid]

    rows = []
    for job in jobs:
        started = time.perf_counter()
        template, target = shape(job["template"]), shape(job["target"])
        aid = asset_id(job["template"], job["target"])
        deformed = deform_points(model, latents, template["vertices"], job["template"], job["target"])
        canonical = template["vertices_canonical"]  # Phi_t0(v): shared by the template and its deformation
        index, distance = nearest_correspondence(canonical, target["vertices_canonical"], name=aid)
        labels = transfer_labels(index, target["vertex_labels"]).astype(np.int32)
        quality = asset_quality(
            deformed,
            template["faces"],
            template["vertices"],
            target["surface_points"],
            target["surface_normals"],
            n_samples=cfg.quality_samples,
            name=aid,
        )
        folder = assets_dir / job["target"]
        files = {}
        meta = {"template": job["template"], "target": job["target"], "checkpoint": checkpoint}
        if "ply" in cfg.formats:
            files["ply"] = write_asset_ply(
                folder / f"{aid}.ply",
                deformed,
                template["faces"],
                canonical,
                labels,
                index,
                distance,
                comments=[f"template {job['template']}", f"target {job['target']}"],
            )
        if "glb" in cfg.formats:
            files["glb"] = write_asset_glb(
                folder / f"{aid}.glb",
                deformed,
                template["faces"],
                canonical,
                labels,
                index,
                metadata=meta,
                name=aid,
            )
        row = {
            "asset_id": aid,
            "template": job["template"],
            "target": job["target"],
            "chamfer_l1": quality["chamfer_l1"],
            "volume_ratio": quality["volume_ratio"],
            "degenerate_faces": quality["degenerate_faces"],
            "self_intersects": quality["self_intersects"],
            "n_vertices": quality["n_vertices"],
            "file_ply": str(files.get("ply", "")),
            "file_glb": str(files.get("glb", "")),
            "normal_consistency": quality.get("normal_consistency"),
            "label_agreement_with_template": float((labels == template["vertex_labels"]).mean()),
        }
        store.write_record(
            store_path,
            "assets",
            aid,
            {
                "vertices": deformed,
                "canonical": canonical,
                "labels": labels,
                "target_vertex": index,
                "target_distance": distance,
            },
            {"key": job["key"], "row": row},
        )
        rows.append({"shape_id": aid, "status": "ok", "row": row, "seconds": time.perf_counter() - started})
    return rows


@flow(name="assets")
def assets_flow(
    catalog_name: str,
    catalog_file: str = "data_catalog.yaml",
    assets_per_task: int = 6,
    show_progress: bool = True,
) -> dict[str, Any]:
    """Build (or bring up to date) the catalog's deformed asset library and its index."""
    started = time.perf_counter()
    catalog = load_catalog(catalog_file, catalog_name)
    cfg = AssetsConfig.from_dict(catalog.options(STAGE), f"catalog {catalog.name!r}.assets")
    store_path = catalog.store_path
    store.init_store(store_path)
    model = current_model(catalog)
    canonical_keys = store.read_manifest(store_path, "canonicalize").get("keys", {})
    shape_ids = sorted(sid for sid in model["shapes"] if sid in canonical_keys)
    if len(shape_ids) < 2:
        raise StoreError(f"catalog {catalog.name!r}: assets need at least 2 canonical shapes")
    latents = load_latent_table(Path(model["latent_table"]))
    active = {sid: latents[sid] for sid in shape_ids}
    jobs = []
    for target in shape_ids:
        for template in nearest_in_latent(active, target, cfg.top_k):
            key = content_key(
                STAGE, canonical_keys[template], canonical_keys[target], model["checkpoint_sha"], asdict(cfg)
            )
            jobs.append({"target": target, "template": template, "key": key})
    wanted = {asset_id(j["template"], j["target"]): j for j in jobs}
    done = store.list_records(store_path, "assets")
    todo = [j for aid, j in wanted.items() if done.get(aid, {}).get("key") != j["key"]]
    assets_dir = catalog.paths["assets"]

    def submit(chunk: list[dict]):
        needed = {j["template"] for j in chunk} | {j["target"] for j in chunk}
        return assets_chunk.submit(
            store_path, assets_dir, model["checkpoint"], chunk, {sid: latents[sid] for sid in needed}, cfg
        )

    def describe(job: dict) -> tuple[str, str, str]:
        aid = asset_id(job["template"], job["target"])
        return aid, aid, job["key"]

    results = run_chunks(
        submit,
        chunked(todo, assets_per_task),
        store_path=store_path,
        stage=STAGE,
        describe=describe,
        desc=f"assets {catalog.name}",
        show_progress=show_progress,
        unit="asset",
    )
    records = store.list_records(store_path, "assets")
    rows = [records[aid]["row"] for aid, job in wanted.items() if records.get(aid, {}).get("key") == job["key"]]
    index_files = write_library_index(assets_dir / "library.csv", rows) if rows else []
    summary = {
        "catalog": catalog.name,
        "assets": len(wanted),
        "attempted": len(results),
        "processed": sum(r["status"] == "ok" for r in results),
        "skipped": len(wanted) - len(todo),
        "failed": [r for r in results if r["status"] == "failed"],
        "index": [str(p) for p in index_files],
        "folder": str(assets_dir),
        "self_intersecting": sum(bool(r["self_intersects"]) for r in rows),
        "mean_chamfer_l1": float(np.mean([r["chamfer_l1"] for r in rows])) if rows else None,
        "seconds": time.perf_counter() - started,
    }
    store.write_manifest(
        store_path,
        STAGE,
        {
            "ready": sorted(r["asset_id"] for r in rows),
            "index": summary["index"],
            "last_run": now(),
            "processed": summary["processed"],
            "seconds": summary["seconds"],
            "mean_chamfer_l1": summary["mean_chamfer_l1"],
            "self_intersecting": summary["self_intersecting"],
        },
    )
    return summary
