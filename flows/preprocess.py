"""Prefect flow `preprocess`: every shape of a catalog into the catalog's Zarr store, on Dask.

Caching is by content: a shape's key is the sha256 of its source file(s) (or generator parameters)
plus the preprocessing config and code version. The key is stored inside the shape's own record, so
a rerun compares keys and submits only shapes whose key changed or that have no record; a run killed
midway resumes with the shapes it had not finished. Failures are recorded in the store (file and
reason) and never stop the run.
"""

from __future__ import annotations

import time
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

import numpy as np
from prefect import flow, task
from prefect.cache_policies import NO_CACHE

from flows.common import chunked, now, run_chunks
from pipeline import store
from pipeline.catalog import Catalog, ShapeEntry, load_catalog
from pipeline.errors import ShapeFlowError
from pipeline.mesh_io import RawShape, load_mesh_file
from pipeline.preprocess import PreprocessConfig, ProcessedShape, preprocess_shape
from pipeline.shapes.procedural import GENERATOR_VERSION, generate_shape

STAGE = "preprocess"
# Bump when the preprocessing code changes what it writes: every shape's key changes with it.
PREPROCESS_VERSION = "1"


def shape_key(entry: ShapeEntry, cfg: PreprocessConfig, label_names: tuple[str, ...]) -> str:
    generator = GENERATOR_VERSION if entry.procedural else ""
    salt = f"{STAGE}/{PREPROCESS_VERSION}/{generator}/{cfg.fingerprint()}/{','.join(label_names)}"
    return entry.content_hash(salt)


def load_raw_shape(entry: ShapeEntry, label_names: tuple[str, ...]) -> RawShape:
    if entry.procedural is not None:
        return generate_shape(*entry.procedural)
    return load_mesh_file(entry.mesh_path, entry.label_path, list(label_names) or None)


def processed_to_record(processed: ProcessedShape) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Split a ProcessedShape into its arrays and its JSON attrs."""
    arrays, attrs = {}, {}
    for item in fields(processed):
        value = getattr(processed, item.name)
        if isinstance(value, np.ndarray) and item.name != "center":
            arrays[item.name] = value
        else:
            attrs[item.name] = value.tolist() if isinstance(value, np.ndarray) else value
    return arrays, attrs


def read_processed(store_path: Path, shape_id: str, keys: list[str] | None = None):
    """(arrays, attrs) of a preprocessed shape."""
    return store.read_record(store_path, "shapes", shape_id, keys)


@task(name="preprocess-shapes", cache_policy=NO_CACHE)
def preprocess_chunk(
    entries: list[ShapeEntry],
    keys: list[str],
    cfg: PreprocessConfig,
    label_names: tuple[str, ...],
    store_path: Path,
) -> list[dict[str, Any]]:
    """Preprocess a few shapes and write each to the store; failures are recorded, never raised."""
    results = []
    for entry, key in zip(entries, keys, strict=True):
        started = time.perf_counter()
        try:
            raw = load_raw_shape(entry, label_names)
            processed = preprocess_shape(raw, cfg)
            arrays, attrs = processed_to_record(processed)
            attrs.update(key=key, source=entry.source, label_names=list(label_names), metadata=raw.metadata)
            store.write_record(store_path, "shapes", entry.shape_id, arrays, attrs)
            results.append(
                {
                    "shape_id": entry.shape_id,
                    "status": "ok",
                    "seconds": time.perf_counter() - started,
                    "stats": processed.stats,
                }
            )
        except Exception as exc:  # noqa: BLE001 - one bad shape must never stop the others
            reason = str(exc) if isinstance(exc, ShapeFlowError) else f"{type(exc).__name__}: {exc}"
            store.write_failure(store_path, STAGE, entry.shape_id, entry.source, reason, key)
            results.append(
                {
                    "shape_id": entry.shape_id,
                    "status": "failed",
                    "reason": reason,
                    "source": entry.source,
                    "seconds": time.perf_counter() - started,
                }
            )
    return results


def plan_preprocess(catalog: Catalog, cfg: PreprocessConfig) -> dict[str, Any]:
    """Which shapes need work: compares each shape's key with what the store already holds."""
    entries = catalog.list_shapes()
    done = store.list_records(catalog.store_path, "shapes")
    failed = {f["shape_id"]: f for f in store.list_failures(catalog.store_path, STAGE)}
    keys = {entry.shape_id: shape_key(entry, cfg, catalog.label_names) for entry in entries}
    todo = [
        entry
        for entry in entries
        if done.get(entry.shape_id, {}).get("key") != keys[entry.shape_id]
        and failed.get(entry.shape_id, {}).get("key") != keys[entry.shape_id]
    ]
    listed = set(keys)
    gone = sorted(set(done) - listed)
    return {"entries": entries, "keys": keys, "todo": todo, "gone": gone}


@flow(name="preprocess", log_prints=False)
def preprocess_flow(
    catalog_name: str,
    catalog_file: str = "data_catalog.yaml",
    chunk_size: int = 4,
    fail_on_error: bool = False,
    retry_failed: bool = False,
    show_progress: bool = True,
) -> dict[str, Any]:
    """Preprocess every new or changed shape of a catalog. Returns a summary (counts, failures, gone)."""
    started = time.perf_counter()
    catalog = load_catalog(catalog_file, catalog_name)
    cfg = PreprocessConfig.from_dict(catalog.options(STAGE))
    store_path = catalog.store_path
    store.init_store(store_path)
    store.clean_temporaries(store_path)
    if retry_failed:
        for failure in store.list_failures(store_path, STAGE):
            store.remove_record(store_path, "failures", store.failure_name(STAGE, failure["shape_id"]))
    plan = plan_preprocess(catalog, cfg)
    todo: list[ShapeEntry] = plan["todo"]

    def submit(chunk: list[ShapeEntry]):
        return preprocess_chunk.submit(
            chunk, [plan["keys"][e.shape_id] for e in chunk], cfg, catalog.label_names, store_path
        )

    results = run_chunks(
        submit,
        chunked(todo, chunk_size),
        store_path=store_path,
        stage=STAGE,
        describe=lambda e: (e.shape_id, e.source, plan["keys"][e.shape_id]),
        desc=f"preprocess {catalog.name}",
        show_progress=show_progress,
    )

    records = store.list_records(store_path, "shapes")
    failures = store.list_failures(store_path, STAGE)
    failed_ids = {f["shape_id"] for f in failures}
    listed = [e.shape_id for e in plan["entries"]]
    ready = [sid for sid in listed if records.get(sid, {}).get("key") == plan["keys"][sid]]
    summary = {
        "catalog": catalog.name,
        "store": str(store_path),
        "listed": len(listed),
        "attempted": len(results),
        "processed": sum(r["status"] == "ok" for r in results),
        "skipped": len(listed) - len(todo),
        "failed": [f for f in failures if f["shape_id"] in set(listed)],
        "gone": plan["gone"],
        "seconds": time.perf_counter() - started,
        "shape_seconds": [r["seconds"] for r in results if r["status"] == "ok"],
    }
    store.write_manifest(
        store_path,
        STAGE,
        {
            "ready": ready,
            "keys": {sid: plan["keys"][sid] for sid in ready},
            "failed": sorted(failed_ids & set(listed)),
            "gone": plan["gone"],
            "label_names": list(catalog.label_names),
            "config": asdict(cfg),
            "last_run": now(),
            "processed": summary["processed"],
            "seconds": summary["seconds"],
        },
    )
    if fail_on_error and summary["failed"]:
        lines = "\n".join(f"  {f['source']}: {f['reason']}" for f in summary["failed"])
        raise ShapeFlowError(f"{len(summary['failed'])} shape(s) failed preprocessing:\n{lines}")
    return summary
