"""`shapeflow status`: each catalog's stages as the store records them (no Prefect server needed)."""

from __future__ import annotations

from typing import Any

from pipeline import store
from pipeline.catalog import load_catalog_file

MAX_LISTED_FAILURES = 12
STAGE_ORDER = ("preprocess", "train", "canonicalize", "correspond", "assets", "report")


def catalog_status(catalog_file: str, name: str | None = None) -> list[dict[str, Any]]:
    """[{catalog, store, exists, stages: [{stage, state, ready, last_run}], failures: [...], locked_by}]."""
    catalogs = load_catalog_file(catalog_file)
    if name is not None:
        from pipeline.catalog import load_catalog

        catalogs = {name: load_catalog(catalog_file, name)}
    out = []
    for catalog in catalogs.values():
        entry: dict[str, Any] = {
            "catalog": catalog.name,
            "store": str(catalog.store_path),
            "stages": [],
            "failures": [],
            "locked_by": None,
        }
        lock = store.StoreLock(catalog.store_path)
        entry["locked_by"] = lock._holder() if lock.path.exists() else None
        try:
            root = store.read_root_attrs(catalog.store_path)
        except store.StoreError:
            entry["exists"] = False
            out.append(entry)
            continue
        entry["exists"] = True
        for stage in STAGE_ORDER:
            manifest = root.get(stage, {})
            ready = manifest.get("ready", manifest.get("shapes", []))
            entry["stages"].append(
                {
                    "stage": stage,
                    "state": "done" if manifest else "not run",
                    "ready": len(ready),
                    "last_run": manifest.get("last_run", "-"),
                    "gone": len(manifest.get("gone", [])),
                }
            )
        entry["failures"] = store.list_failures(catalog.store_path)
        out.append(entry)
    return out


def format_status(entries: list[dict[str, Any]]) -> str:
    lines = []
    for entry in entries:
        lines.append(f"catalog {entry['catalog']}  ({entry['store']})")
        if entry["locked_by"]:
            holder = entry["locked_by"]
            lines.append(f"  RUNNING: {holder.get('owner')} (pid {holder.get('pid')} since {holder.get('since')})")
        if not entry["exists"]:
            lines.append(f"  not preprocessed yet: run `shapeflow run {entry['catalog']}`")
            continue
        lines.append(f"  {'stage':<13} {'state':<8} {'ready':>6} {'gone':>5}  last run")
        for s in entry["stages"]:
            lines.append(f"  {s['stage']:<13} {s['state']:<8} {s['ready']:>6} {s['gone']:>5}  {s['last_run']}")
        lines.append(f"  failures: {len(entry['failures'])}")
        for failure in entry["failures"][:MAX_LISTED_FAILURES]:
            lines.append(f"    [{failure['stage']}] {failure['source']}: {failure['reason'].splitlines()[0][:200]}")
        if len(entry["failures"]) > MAX_LISTED_FAILURES:
            lines.append(f"    ... and {len(entry['failures']) - MAX_LISTED_FAILURES} more")
    return "\n".join(lines)
