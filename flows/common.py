"""What every stage flow shares: content keys, chunked submission to Dask with progress, the current model."""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from prefect.futures import as_completed
from tqdm import tqdm

from pipeline import store
from pipeline.catalog import Catalog
from pipeline.errors import CatalogError, StoreError


def content_key(*parts: Any) -> str:
    """sha256 of the JSON form of `parts` (dicts sorted): the cache key of anything derived from them."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


def chunked(items: Sequence, size: int) -> list[list]:
    size = max(1, int(size))
    return [list(items[i : i + size]) for i in range(0, len(items), size)]


def run_chunks(
    submit: Callable[[list], Any],
    chunks: list[list],
    *,
    store_path: Path,
    stage: str,
    describe: Callable[[Any], tuple[str, str, str]],
    desc: str,
    show_progress: bool,
    unit: str = "shape",
) -> list[dict[str, Any]]:
    """Submit one task per chunk, gather the per-item result dicts as they complete, with a progress bar.

    Each result dict has `shape_id` (the item's id) and `status` ("ok" or "failed"). The store's failure
    records follow: an item that succeeded loses its old failure record; every item of a chunk whose task
    itself failed (a crashed worker, a native abort) gets one, so the run goes on and nothing is dropped.
    `describe(item) -> (item id, source, cache key)`.
    """
    futures = {submit(chunk): chunk for chunk in chunks}
    results: list[dict[str, Any]] = []
    bar = tqdm(total=sum(map(len, chunks)), desc=desc, unit=unit, disable=not show_progress)
    for future in as_completed(list(futures)):
        chunk = futures[future]
        try:
            chunk_results = future.result()
        except Exception as exc:  # noqa: BLE001 - isolate the chunk, keep the run going
            reason = (
                f"{stage} task failed (worker crash or error outside the per-item guard): {type(exc).__name__}: {exc}"
            )
            chunk_results = []
            for item in chunk:
                item_id, source, key = describe(item)
                store.write_failure(store_path, stage, item_id, source, reason, key)
                chunk_results.append({"shape_id": item_id, "status": "failed", "reason": reason, "source": source})
        for result in chunk_results:
            if result["status"] == "ok":
                store.remove_record(store_path, "failures", store.failure_name(stage, result["shape_id"]))
        results.extend(chunk_results)
        bar.update(len(chunk))
        bar.set_postfix(failed=sum(r.get("status") == "failed" for r in results))
    bar.close()
    return results


def options_from_dict(cls: type, data: dict[str, Any], where: str) -> Any:
    """A frozen options dataclass from a catalog section; unknown keys are refused, lists become tuples."""
    valid = set(cls.__dataclass_fields__)
    unknown = sorted(set(data) - valid)
    if unknown:
        raise CatalogError(f"{where}: unknown key(s) {unknown}; valid keys are {sorted(valid)}")
    try:
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})
    except (TypeError, ValueError) as exc:
        raise CatalogError(f"{where}: {exc}") from exc


def ready_shapes(catalog: Catalog) -> list[str]:
    """Shape ids the last preprocess run left ready; StoreError if preprocessing never ran."""
    manifest = store.read_manifest(catalog.store_path, "preprocess")
    if "ready" not in manifest:
        raise StoreError(
            f"catalog {catalog.name!r}: no preprocessed shapes in {catalog.store_path}; "
            f"run `shapeflow preprocess {catalog.name}` first"
        )
    return list(manifest["ready"])


def preprocess_keys(catalog: Catalog) -> dict[str, str]:
    return dict(store.read_manifest(catalog.store_path, "preprocess").get("keys", {}))


def current_model(catalog: Catalog) -> dict[str, Any]:
    """The train stage's manifest: checkpoint path and sha, latent table path and its per-shape keys."""
    manifest = store.read_manifest(catalog.store_path, "train")
    if "checkpoint" not in manifest:
        raise StoreError(f"catalog {catalog.name!r}: no trained model yet; run `shapeflow train {catalog.name}`")
    return manifest
