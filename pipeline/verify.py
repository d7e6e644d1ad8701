"""`shapeflow verify CATALOG [--repair]`: every record of a catalog's store, and its model, checked.

`verify_catalog` reads every chunk file of every record and checks the CRC32C it carries (nothing is
decompressed, `pipeline.integrity`), every metadata file against the sha256 its record's ledger holds, the
root's consolidated metadata against the files it copies, and the current checkpoint and latent table
against the sha256 recorded when they were written. It only reads: it takes no lock.

`repair_catalog` (run under the store's writer lock) removes each damaged record and files a failure for
it that names the damaged file and is retried by the next run: the stage that owns the record recomputes
it (its inputs exist) and the failure goes; a record whose shape is no longer listed keeps its failure. A
damaged root (the stage manifests) is rewritten empty: every stage then finds its records by their keys.
A damaged model is trained anew by `shapeflow train` (it sees the damage itself). Consolidated metadata that
differs from the files is rewritten from them (as the next stage's end does too).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline import outputs, store
from pipeline.catalog import Catalog
from pipeline.errors import StoreError
from pipeline.files import TMP_PREFIX, atomic_write
from pipeline.records import CorrespondManifest, ModelManifest, ReportManifest
from pipeline.stages.registry import owners

ROOT = "(root)"
REPORT = "(report)"  # the report page and its renderings (their ledger in the report's manifest)
SCORES = "(scores)"  # the SMS files beside the report (their ledger in the correspond manifest)
CONSOLIDATED = "(consolidated metadata)"  # the root's copy of every node's metadata, for zarr and xarray
EMPTY_ROOT = '{"zarr_format": 3, "node_type": "group", "attributes": {}}'


@dataclass
class Verification:
    """What `verify_catalog` found: {"group/name": problem} for every damaged record, and the counts."""

    catalog: str
    store: str
    checked: dict[str, int] = field(default_factory=dict)  # records checked per group
    damaged: dict[str, str] = field(default_factory=dict)  # "group/name" (or ROOT) -> what is wrong
    unchecked: list[str] = field(default_factory=list)  # older ledgers (store.UNCHECKED): recomputed once
    model: str | None = None  # what is wrong with the checkpoint or latent table
    trained: bool = False  # whether the store names a model (checked above)
    repaired: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.damaged and self.model is None

    def to_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__} | {"ok": self.ok}


def _records(group_dir: Path) -> list[str]:
    if not group_dir.is_dir():
        return []
    return sorted(c.name for c in group_dir.iterdir() if c.is_dir() and not c.name.startswith(TMP_PREFIX))


def verify_catalog(catalog: Catalog) -> Verification:
    """Check every record of the catalog's store and its model (see the module doc); only reads."""
    store_path = catalog.store_path
    if not (store_path / "zarr.json").is_file():
        raise StoreError(f"catalog {catalog.name!r}: no store at {store_path}; nothing to verify")
    found = Verification(catalog.name, str(store_path))
    try:
        store.read_root_attrs(store_path)
    except Exception as exc:  # noqa: BLE001 - unreadable root metadata, whatever zarr raises for it
        found.damaged[ROOT] = f"{store_path / 'zarr.json'}: the stage manifests are unreadable ({type(exc).__name__})"
    for group in store.stage_groups(store_path):
        if problem := store.group_problem(store_path, group):
            found.damaged[group] = problem
        names = _records(store_path / group)
        found.checked[group] = len(names)
        for name in names:
            problem = store.record_problem(store_path, group, name, deep=True)
            if problem == store.UNCHECKED:
                found.unchecked.append(f"{group}/{name}")
            elif problem:
                found.damaged[f"{group}/{name}"] = problem
    for stage in store.manifest_stages(store_path) if ROOT not in found.damaged else []:
        if problem := store.manifest_problem(store_path, stage):
            found.damaged[f"{ROOT} {stage} manifest"] = problem
    if ROOT not in found.damaged and (problem := store.consolidated_problem(store_path, damaged=found.damaged)):
        found.damaged[CONSOLIDATED] = problem
    page = ReportManifest.read(store_path) if ROOT not in found.damaged else None
    if page is not None and (problem := outputs.problem(catalog.layout.reports, page.files)):
        found.damaged[REPORT] = problem
    scores = CorrespondManifest.read(store_path) if ROOT not in found.damaged else None
    if scores is not None and (problem := outputs.problem(catalog.layout.reports, scores.files)):
        found.damaged[SCORES] = problem
    if ROOT not in found.damaged and (model := ModelManifest.read(store_path)) is not None and model.checkpoint:
        found.trained, found.model = True, model.damage()
    return found


def repair_catalog(catalog: Catalog, found: Verification) -> list[str]:
    """Remove the damaged records found (their stages recompute them; see the module doc). Returns what it did.
    Call it holding the store's writer lock."""
    store_path, done = catalog.store_path, []
    owner, groups = owners(), store.stage_groups(store_path)  # the stage that recomputes each group's records
    if ROOT in found.damaged:
        atomic_write(store_path / "zarr.json", EMPTY_ROOT)
        done.append(f"{ROOT}: rewritten empty; every stage rewrites its manifest on its next run")
    elif CONSOLIDATED in found.damaged:
        store.consolidate(store_path)
        done.append(f"{CONSOLIDATED}: rewritten from the records' own metadata")
    if damaged_groups := sorted(set(found.damaged) & set(groups)):
        store.restore_groups(store_path)
        done += [f"{group}: its metadata rewritten (an empty group)" for group in damaged_groups]
    for record, problem in sorted(found.damaged.items()):
        if record.startswith(f"{ROOT} ") and ROOT not in found.damaged:  # an edited manifest: its stage rewrites it
            stage = record.split(" ")[1]
            store.drop_manifest(store_path, stage)
            done.append(f"{record}: removed; the next `shapeflow {stage} {catalog.name}` writes it anew")
        if record == REPORT:  # the report stage sees it itself and writes the page anew
            done.append(f"{record}: the next `shapeflow report {catalog.name}` writes it anew")
        if record == SCORES:  # the correspond stage sees it itself and scores anew
            done.append(f"{record}: the next `shapeflow correspond {catalog.name}` writes them anew")
        if record.startswith(ROOT) or record in (CONSOLIDATED, REPORT, SCORES) or record in groups:
            continue
        group, name = record.split("/", 1)
        store.remove_record(store_path, group, name)
        if group not in owner:  # a failure record: its item is retried anyway
            done.append(f"{record}: removed")
            continue
        reason = (
            f"record {record} was damaged ({problem}) and removed by `shapeflow verify --repair`; "
            f"the next run of {owner[group]} recomputes it"
        )
        store.write_failure(
            store_path, store.FailureRecord(owner[group], name, problem.split(":", 1)[0], reason, "", retry=True)
        )
        done.append(f"{record}: removed; the next `shapeflow {owner[group]} {catalog.name}` recomputes it")
    found.repaired = done
    return done


def describe(found: Verification) -> str:
    """The CLI's report: counts, then one line per damaged record and what the repair did."""
    checked = ", ".join(f"{group} {n}" for group, n in found.checked.items())
    model = "model DAMAGED" if found.model else "model ok" if found.trained else "no model (not trained yet)"
    model = "model not checked (the root is damaged)" if ROOT in found.damaged else model
    lines = [
        f"verify {found.catalog}: {sum(found.checked.values())} records checked ({checked}); "
        f"{len(found.damaged)} damaged; {model}"
    ]
    lines += [f"  DAMAGED {record}: {problem}" for record, problem in sorted(found.damaged.items())]
    if found.model:
        lines.append(f"  DAMAGED model: {found.model}; `shapeflow train {found.catalog}` trains it anew")
    if found.unchecked:
        lines.append(
            f"  {len(found.unchecked)} record(s) written by an older version (without checksums of their metadata): "
            "their stages recompute them on the next run"
        )
    lines += [f"  repaired {line}" for line in found.repaired]
    if found.damaged and not found.repaired:
        lines.append(f"  `shapeflow verify {found.catalog} --repair` removes them for the next run to recompute")
    return "\n".join(lines)
