"""Prefect flow `canonicalize`: every shape deformed to the hub (surface samples and mesh vertices).

Batched: each Dask task loads the model once and deforms a chunk of shapes in shared solves. Cached on
(shape's preprocess key, its latent, the checkpoint): a new checkpoint or a re-embedded shape recomputes,
an unchanged one does nothing. Each record also keeps the round-trip error |Phi_0i(Phi_i0(x)) - x| of
its samples, the integrator's quality figure (MODEL.md).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
from prefect import flow, task
from prefect.cache_policies import NO_CACHE

from flows.common import chunked, content_key, current_model, now, run_chunks
from flows.train import load_latent_table
from pipeline import store
from pipeline.catalog import load_catalog

STAGE = "canonicalize"
ROUND_TRIP_POINTS = 1024


def canonical_keys(model: dict[str, Any]) -> dict[str, str]:
    """{shape_id: cache key of its canonical record} for every shape of the current latent table."""
    return {
        sid: content_key(STAGE, info["preprocess_key"], info["latent_key"], model["checkpoint_sha"])
        for sid, info in model["shapes"].items()
    }


@task(name="canonicalize-shapes", cache_policy=NO_CACHE)
def canonicalize_chunk(
    store_path: Path,
    checkpoint: str,
    shape_ids: list[str],
    latents: dict[str, np.ndarray],
    keys: dict[str, str],
    chunk_points: int,
) -> list[dict]:
    from shapeflow_model import deform_many, load_model

    started = time.perf_counter()
    model, _, _ = load_model(checkpoint)
    shapes = [store.read_record(store_path, "shapes", sid, ["surface_points", "vertices"])[0] for sid in shape_ids]
    z = [latents[sid] for sid in shape_ids]
    samples_hub = deform_many(model, [s["surface_points"] for s in shapes], z, "to_hub", chunk_points)
    vertices_hub = deform_many(model, [s["vertices"] for s in shapes], z, "to_hub", chunk_points)
    back = deform_many(model, [h[:ROUND_TRIP_POINTS] for h in samples_hub], z, "from_hub", chunk_points)
    results = []
    for sid, shape, s_hub, v_hub, s_back in zip(shape_ids, shapes, samples_hub, vertices_hub, back, strict=True):
        error = np.linalg.norm(s_back - shape["surface_points"][:ROUND_TRIP_POINTS], axis=1)
        attrs = {
            "key": keys[sid],
            "checkpoint": checkpoint,
            "round_trip_mean": float(error.mean()),
            "round_trip_max": float(error.max()),
        }
        store.write_record(
            store_path, "canonical", sid, {"surface_canonical": s_hub, "vertices_canonical": v_hub}, attrs
        )
        results.append({"shape_id": sid, "status": "ok", **attrs})
    seconds = time.perf_counter() - started
    for result in results:
        result["seconds"] = seconds / len(results)
    return results


@flow(name="canonicalize")
def canonicalize_flow(
    catalog_name: str,
    catalog_file: str = "data_catalog.yaml",
    shapes_per_task: int = 8,
    chunk_points: int = 8192,
    show_progress: bool = True,
) -> dict[str, Any]:
    """Deform every shape of the current latent table to the hub; skip shapes whose record is current."""
    started = time.perf_counter()
    catalog = load_catalog(catalog_file, catalog_name)
    store_path = catalog.store_path
    model = current_model(catalog)
    keys = canonical_keys(model)
    done = store.list_records(store_path, "canonical")
    todo = [sid for sid in sorted(keys) if done.get(sid, {}).get("key") != keys[sid]]
    latents = load_latent_table(Path(model["latent_table"])) if todo else {}
    if todo:
        from shapeflow_model import load_model

        load_model(model["checkpoint"], device="cpu")  # an unreadable model fails the stage, not each shape

    def submit(chunk: list[str]):
        return canonicalize_chunk.submit(
            store_path,
            model["checkpoint"],
            chunk,
            {sid: latents[sid] for sid in chunk},
            {sid: keys[sid] for sid in chunk},
            chunk_points,
        )

    results = run_chunks(
        submit,
        chunked(todo, shapes_per_task),
        store_path=store_path,
        stage=STAGE,
        describe=lambda sid: (sid, sid, keys[sid]),
        desc=f"canonicalize {catalog.name}",
        show_progress=show_progress,
    )
    records = store.list_records(store_path, "canonical")
    ready = sorted(sid for sid in keys if records.get(sid, {}).get("key") == keys[sid])
    round_trip = [records[sid]["round_trip_mean"] for sid in ready]
    summary = {
        "catalog": catalog.name,
        "shapes": len(keys),
        "attempted": len(results),
        "processed": sum(r["status"] == "ok" for r in results),
        "skipped": len(keys) - len(todo),
        "failed": [r for r in results if r["status"] == "failed"],
        "round_trip_mean": float(np.mean(round_trip)) if round_trip else None,
        "round_trip_max": max((records[sid]["round_trip_max"] for sid in ready), default=None),
        "seconds": time.perf_counter() - started,
    }
    store.write_manifest(
        store_path,
        STAGE,
        {
            "ready": ready,
            "keys": {sid: keys[sid] for sid in ready},
            "checkpoint": model["checkpoint"],
            "round_trip_mean": summary["round_trip_mean"],
            "round_trip_max": summary["round_trip_max"],
            "last_run": now(),
            "processed": summary["processed"],
            "seconds": summary["seconds"],
        },
    )
    return summary
