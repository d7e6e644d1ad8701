"""`shapeflow status`: each catalog's stages as the store records them (no Prefect server needed)."""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

from flows.registry import load_catalog, load_catalog_file, pipeline_stages
from pipeline import store
from pipeline.lock import read_holder
from pipeline.records import read_manifest

MAX_LISTED_FAILURES = 12


def catalog_status(catalog_file: str, name: str | None = None) -> list[dict[str, Any]]:
    """[{catalog, store, exists, stages: [{stage, state, ready, gone, last_run}], failures: [...], locked_by}]."""
    catalogs = [load_catalog(catalog_file, name)] if name is not None else load_catalog_file(catalog_file).values()
    out = []
    for catalog in catalogs:
        entry: dict[str, Any] = {
            "catalog": catalog.name,
            "store": str(catalog.store_path),
            "exists": (catalog.store_path / "zarr.json").is_file(),
            "stages": [],
            "failures": [],
            "locked_by": read_holder(catalog.store_path),  # reads the lock's file: never waits
        }
        out.append(entry)
        if not entry["exists"]:
            continue
        for stage in pipeline_stages():
            manifest = read_manifest(catalog.store_path, stage)
            entry["stages"].append(
                {
                    "stage": stage,
                    "state": "done" if manifest else "not run",
                    "ready": len(manifest.ready) if manifest else 0,
                    "last_run": manifest.last_run if manifest and manifest.last_run else "-",
                    "gone": len(getattr(manifest, "gone", ())),
                }
            )
        preprocessed = read_manifest(catalog.store_path, "preprocess")
        found = getattr(preprocessed, "alignment", None) or {}
        entry["alignment"] = {k: found[k] for k in ("aligned", "normalise", "reference", "turned") if k in found}
        entry["failures"] = [asdict(f) for f in store.list_failures(catalog.store_path)]
    return out


def format_status(entries: list[dict[str, Any]]) -> str:
    lines = []
    for entry in entries:
        lines.append(f"catalog {entry['catalog']}  ({entry['store']})")
        if entry["locked_by"]:
            holder = entry["locked_by"]
            at = f", stage {holder['stage']}" if holder.get("stage") else ""
            lines.append(f"  RUNNING: {holder.get('owner')} (pid {holder.get('pid')} since {holder.get('since')}{at})")
        if not entry["exists"]:
            lines.append(f"  not preprocessed yet: run `shapeflow run {entry['catalog']}`")
            continue
        lines.append(f"  {'stage':<13} {'state':<8} {'ready':>6} {'gone':>5}  last run")
        for s in entry["stages"]:
            lines.append(f"  {s['stage']:<13} {s['state']:<8} {s['ready']:>6} {s['gone']:>5}  {s['last_run']}")
        if turned := entry.get("alignment", {}).get("turned"):
            named = ", ".join(f"{sid} ({turn})" for sid, turn in list(turned.items())[:MAX_LISTED_FAILURES])
            how = "turned onto" if entry["alignment"]["aligned"] else "look inconsistently oriented (align off) against"
            lines.append(f"  alignment: {len(turned)} shape(s) {how} {entry['alignment']['reference']}: {named}")
        lines.append(f"  failures: {len(entry['failures'])}")
        for failure in entry["failures"][:MAX_LISTED_FAILURES]:
            lines.append(f"    [{failure['stage']}] {failure['source']}: {failure['reason'].splitlines()[0][:200]}")
        if len(entry["failures"]) > MAX_LISTED_FAILURES:
            lines.append(f"    ... and {len(entry['failures']) - MAX_LISTED_FAILURES} more")
    return "\n".join(lines)
