"""`shapeflow status`: each catalog's stages as the store records them (no Prefect server needed)."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Any

from flows.registry import load_catalog, load_catalog_file, pipeline_stages
from pipeline import store
from pipeline.lock import read_holder
from pipeline.records import Manifest, read_manifest

MAX_LISTED_FAILURES = 12


def catalog_status(catalog_file: str, name: str | None = None) -> list[dict[str, Any]]:
    """[{catalog, store, exists, stages: [{stage, state, ready, gone, last_run, stale_after}], failures: [...],
    locked_by}]."""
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
        manifests = {stage: read_manifest(catalog.store_path, stage) for stage in pipeline_stages()}
        entry["stages"] = stage_rows(manifests)
        preprocessed = manifests.get("preprocess")
        found = getattr(preprocessed, "alignment", None) or {}
        entry["alignment"] = {k: found[k] for k in ("aligned", "normalise", "reference", "turned") if k in found}
        entry["failures"] = [asdict(f) for f in store.list_failures(catalog.store_path)]
    return out


def stage_rows(manifests: dict[str, Manifest | None]) -> list[dict[str, Any]]:
    """One row per stage, in order: `done`, `not run`, `missing` (its manifest names a page that is not
    there) or `stale` (an earlier stage computed something after this one last ran: its outputs lag, rerun
    it), with `ready` its items (the report: its page, 1 or 0) and `stale_after` the earlier stage."""
    rows, worked = [], []  # worked: (stage, when) of the earlier stages' last work
    for stage, manifest in manifests.items():
        row = {"stage": stage, "state": "not run", "ready": 0, "last_run": "-", "gone": 0, "stale_after": ""}
        if manifest is not None:
            page = getattr(manifest, "report", "")
            there = bool(page) and Path(page).is_file()
            row |= {
                "state": "missing" if page and not there else "done",
                "ready": len(manifest.ready) if manifest.ready or not page else int(there),
                "last_run": manifest.last_run or "-",
                "gone": len(getattr(manifest, "gone", ())),
            }
            later = [earlier for earlier, when in worked if when > manifest.last_run]
            if later and row["state"] == "done":
                row |= {"state": "stale", "stale_after": later[0]}
            # when it last changed its outputs: a stage of items when it computed some; one without items
            # (train, report) writes its manifest only when it works
            if manifest.last_run and (manifest.processed > 0 or not manifest.keys):
                worked.append((stage, manifest.last_run))
        rows.append(row)
    return rows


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
        if stale := [s for s in entry["stages"] if s["state"] == "stale"]:
            named = ", ".join(f"{s['stage']} (after {s['stale_after']})" for s in stale)
            lines.append(f"  stale: {named}: an earlier stage computed items after it last ran; rerun it")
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
