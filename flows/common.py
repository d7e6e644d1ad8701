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
from pipeline.errors import StoreError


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
    desc: str,
    show_progress: bool,
    on_crash: Callable[[list, BaseException], list[dict[str, Any]]],
    unit: str = "shape",
) -> list[dict[str, Any]]:
    """Submit one task per chunk, gather the per-item result dicts as they complete, with a progress bar.

    A chunk whose task itself failed (a crashed worker, a native abort) is turned into per-item failure
    results by `on_crash`, so the run goes on and nothing is dropped.
    """
    futures = {submit(chunk): chunk for chunk in chunks}
    results: list[dict[str, Any]] = []
    bar = tqdm(total=sum(map(len, chunks)), desc=desc, unit=unit, disable=not show_progress)
    for future in as_completed(list(futures)):
        chunk = futures[future]
        try:
            chunk_results = future.result()
        except Exception as exc:  # noqa: BLE001 - isolate the chunk, keep the run going
            chunk_results = on_crash(chunk, exc)
        results.extend(chunk_results)
        bar.update(len(chunk))
        bar.set_postfix(failed=sum(r.get("status") == "failed" for r in results))
    bar.close()
    return results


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
        raise StoreError(
            f"catalog {catalog.name!r}: no trained model yet; run `shapeflow train {catalog.name}`"
        )
    return manifest
