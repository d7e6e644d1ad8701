"""Prefect flow `correspond`: dense correspondence maps, label transfer and the Semantic Matching Score.

Maps psi(shape -> template) by nearest neighbours in canonical space are materialised for every shape
and each reference template (by default the shapes nearest the hub), for mesh vertices and surface
samples, as index + distance arrays; any other pair is computed on demand by the same function
(`pipeline.correspondence.nearest_correspondence`). Cached on the canonical keys of both ends.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from prefect import flow, task
from prefect.cache_policies import NO_CACHE

from flows.common import chunked, content_key, current_model, now, options_from_dict, run_chunks
from flows.train import load_latent_table
from pipeline import store
from pipeline.catalog import load_catalog
from pipeline.correspondence import (
    nearest_correspondence,
    sms_markdown,
    sms_table,
    transfer_labels,
)
from pipeline.errors import CatalogError, StoreError
from shapeflow_model import choose_templates

STAGE = "correspond"


@dataclass(frozen=True)
class CorrespondConfig:
    """Options of the `correspond:` section of a catalog."""

    # Reference templates every shape is mapped to; chosen as the shapes nearest the hub unless listed.
    n_templates: int = 3
    templates: tuple[str, ...] = ()
    # Random labelled pairs the Semantic Matching Score is averaged over, and points per shape it uses.
    sms_pairs: int = 200
    sms_points: int = 4096
    seed: int = 0

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "correspond") -> CorrespondConfig:
        return options_from_dict(cls, data, where)


def vertex_labels_from_faces(faces: np.ndarray, face_labels: np.ndarray, n_vertices: int) -> np.ndarray:
    """Per-vertex label = the most frequent label among the vertex's faces (ties: smallest label)."""
    n_labels = int(face_labels.max()) + 2 if len(face_labels) else 1
    counts = np.zeros((n_vertices, n_labels), dtype=np.int64)
    # Column 0 counts unlabelled (-1) faces so that any labelled face wins over them.
    np.add.at(counts, (faces.reshape(-1), np.repeat(face_labels + 1, 3)), 1)
    counts[:, 0] = np.where(counts[:, 1:].sum(axis=1) > 0, 0, counts[:, 0])
    return counts.argmax(axis=1).astype(np.int32) - 1


def load_canonical_shape(store_path: Path, shape_id: str) -> dict[str, np.ndarray]:
    """Original (normalised) and canonical points, and labels, of a shape's vertices and samples."""
    shape, _ = store.read_record(
        store_path,
        "shapes",
        shape_id,
        ["vertices", "faces", "face_labels", "surface_points", "surface_labels"],
    )
    canonical, _ = store.read_record(store_path, "canonical", shape_id)
    shape["vertex_labels"] = vertex_labels_from_faces(shape["faces"], shape["face_labels"], len(shape["vertices"]))
    return {**shape, **canonical}


@task(name="correspond-shapes", cache_policy=NO_CACHE)
def correspond_chunk(store_path: Path, shape_ids: list[str], templates: list[str], keys: dict[str, str]) -> list[dict]:
    started = time.perf_counter()
    refs = {t: load_canonical_shape(store_path, t) for t in templates}
    results = []
    for sid in shape_ids:
        shape = refs.get(sid) or load_canonical_shape(store_path, sid)
        arrays, agreement = {}, {}
        for template, ref in refs.items():
            for part, canon, labels, ref_canon, ref_labels in (
                ("vertex", "vertices_canonical", "vertex_labels", "vertices_canonical", "vertex_labels"),
                ("sample", "surface_canonical", "surface_labels", "surface_canonical", "surface_labels"),
            ):
                index, distance = nearest_correspondence(
                    shape[canon], ref[ref_canon], name=f"{sid}->{template} {part}s"
                )
                arrays[f"{template}__{part}_index"] = index
                arrays[f"{template}__{part}_distance"] = distance
                transferred = transfer_labels(index, ref[ref_labels]).astype(np.int32)
                arrays[f"{template}__{part}_labels"] = transferred
                if part == "sample":
                    own = shape[labels]
                    mask = own >= 0
                    agreement[template] = float((transferred[mask] == own[mask]).mean()) if mask.any() else None
        attrs = {"key": keys[sid], "templates": templates, "label_agreement": agreement}
        store.write_record(store_path, "correspondence", sid, arrays, attrs)
        results.append({"shape_id": sid, "status": "ok"})
    for result in results:
        result["seconds"] = (time.perf_counter() - started) / len(results)
    return results


@task(name="semantic-matching-score", cache_policy=NO_CACHE)
def sms_task(store_path: Path, shape_ids: list[str], cfg: CorrespondConfig) -> dict[str, Any]:
    points = {}
    for sid in shape_ids:
        shape = load_canonical_shape(store_path, sid)
        points[sid] = (shape["surface_points"], shape["surface_canonical"], shape["surface_labels"])
    return sms_table(points, cfg.sms_pairs, seed=cfg.seed, n_points=cfg.sms_points)


@flow(name="correspond")
def correspond_flow(
    catalog_name: str,
    catalog_file: str = "data_catalog.yaml",
    shapes_per_task: int = 8,
    show_progress: bool = True,
) -> dict[str, Any]:
    """Materialise maps to the reference templates and score label transfer (SMS vs baseline)."""
    started = time.perf_counter()
    catalog = load_catalog(catalog_file, catalog_name)
    cfg = CorrespondConfig.from_dict(catalog.options(STAGE), f"catalog {catalog.name!r}.correspond")
    store_path = catalog.store_path
    model = current_model(catalog)
    canonical = store.read_manifest(store_path, "canonicalize")
    canonical_keys = canonical.get("keys", {})
    shape_ids = sorted(sid for sid in model["shapes"] if sid in canonical_keys)
    if not shape_ids:
        raise StoreError(f"catalog {catalog.name!r}: no canonical shapes; run `shapeflow canonicalize` first")
    latents = load_latent_table(Path(model["latent_table"]))
    if cfg.templates:
        missing = sorted(set(cfg.templates) - set(shape_ids))
        if missing:
            raise CatalogError(f"catalog {catalog.name!r}.correspond.templates: not canonical shapes: {missing}")
        templates = list(cfg.templates)
    else:
        templates = choose_templates({sid: latents[sid] for sid in shape_ids}, cfg.n_templates)
    template_keys = [canonical_keys[t] for t in templates]
    keys = {sid: content_key(STAGE, canonical_keys[sid], templates, template_keys) for sid in shape_ids}
    done = store.list_records(store_path, "correspondence")
    todo = [sid for sid in shape_ids if done.get(sid, {}).get("key") != keys[sid]]

    def submit(chunk: list[str]):
        return correspond_chunk.submit(store_path, chunk, templates, {sid: keys[sid] for sid in chunk})

    results = run_chunks(
        submit,
        chunked(todo, shapes_per_task),
        store_path=store_path,
        stage=STAGE,
        describe=lambda sid: (sid, sid, keys[sid]),
        desc=f"correspond {catalog.name}",
        show_progress=show_progress,
    )

    previous = store.read_manifest(store_path, STAGE)
    sms_key = content_key("sms", sorted(keys.items()), asdict(cfg))
    if previous.get("sms_key") == sms_key:
        sms = previous["sms"]
    else:
        sms = sms_task(store_path, shape_ids, cfg)
        reports = catalog.paths["reports"]
        reports.mkdir(parents=True, exist_ok=True)
        (reports / "sms.json").write_text(json.dumps(sms, indent=1))
        (reports / "sms.md").write_text(sms_markdown(sms) + "\n")
    records = store.list_records(store_path, "correspondence")
    ready = sorted(sid for sid in shape_ids if records.get(sid, {}).get("key") == keys[sid])
    summary = {
        "catalog": catalog.name,
        "shapes": len(shape_ids),
        "templates": templates,
        "attempted": len(results),
        "processed": sum(r["status"] == "ok" for r in results),
        "skipped": len(shape_ids) - len(todo),
        "failed": [r for r in results if r["status"] == "failed"],
        "sms": {k: sms[k] for k in ("canonical", "baseline")},
        "sms_markdown": sms_markdown(sms),
        "seconds": time.perf_counter() - started,
    }
    store.write_manifest(
        store_path,
        STAGE,
        {
            "ready": ready,
            "keys": {sid: keys[sid] for sid in ready},
            "templates": templates,
            "sms_key": sms_key,
            "sms": {k: v for k, v in sms.items() if k != "pairs"} | {"pairs": []},
            "last_run": now(),
            "processed": summary["processed"],
            "seconds": summary["seconds"],
        },
    )
    return summary
