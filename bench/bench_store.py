"""How the store opens as the catalog grows (issue 23): `shapeflow status` and opening one record, at 40, 400
and 4,000 shapes.

The store is synthetic and cheap to build: one small record per group (survey, shapes, canonical,
correspondence: the array names and counts of the real records, a few points each) written with the
store's own `write_record`, then copied under every shape's name (a copy is what `write_record` would
have written for that name), and each stage's manifest written with `write_manifest` (which consolidates
the metadata, as a stage's end does). What is timed, each in a fresh process (what a user waits for):

- `shapeflow status CATALOG` (the whole command: Python's start, the imports, the catalog, the store);
- `xarray.open_zarr(STORE, group="canonical/<id>")` and `zarr.open_group(STORE/canonical/<id>)`;
- `pipeline.store.read_record` of one shapes record (what the stages do);

and in the building process the consolidation at a stage's end and the root zarr.json's size. The rows
"before" are what the store did until issue 23: status parsing the whole root document (the tree's
consolidated copy with it) for every manifest, and zarr's own consolidation pass.

    python bench/bench_store.py [40 400 4000]
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zarr
from benchlib import RESULTS, ROOT, catalog_file, write_table

from pipeline import store

NAME = "scale"
POINTS = 8  # rows per array: the metadata, not the data, is what grows with the catalog
SHAPES = (
    ["vertices", "surface_points", "surface_normals", "occupancy_points", "original_vertices"],
    ["faces", "original_faces"],
    ["face_labels", "surface_labels", "occupancy", "original_face_labels"],
)
GROUPS = {
    "survey": ["points", "hull", "centroid", "vertices"],
    "canonical": ["surface_canonical", "vertices_canonical", "original_canonical"],
    "correspondence": [f"t{k}__{m}" for k in range(2) for m in ("vertex_index", "sample_labels", "original_index")],
}
STAGES = ("preprocess", "canonicalize", "correspond")
NOTES = [
    "",
    "The `shapeflow status` command is mostly its start, the same at every size: Python, the stage registry's "
    "modules (about 1.3 s) and torch (about 1.8 s, imported by loading the catalog's `reconstruct:` section); "
    "the store's own part is the row `again in that process`. Until issue 23 status parsed the root's whole "
    "document, the tree's consolidated copy with it, once per manifest (the `before` row). xarray's default "
    "`open_zarr(STORE, group=...)` opens the root's consolidated copy first and then the group, so it parses "
    "the copy of every record; `consolidated=False` reads the record's files alone (what remains is importing "
    "Dask). The consolidation at a stage's end reads every node's zarr.json once; zarr's own pass (`before`) "
    "does the same through its node objects.",
]


def record_arrays(group: str) -> dict[str, np.ndarray]:
    if group == "shapes":
        floats, ints, labels = SHAPES
        arrays = {k: np.zeros((POINTS, 3), np.float32) for k in floats}
        arrays |= {k: np.zeros((POINTS, 3), np.int32) for k in ints}
        return arrays | {k: np.zeros(POINTS, np.int8) for k in labels}
    return {k: np.zeros((POINTS, 3) if k != "centroid" else 3, np.float32) for k in GROUPS[group]}


def build(folder: Path, n: int) -> tuple[Path, Path, dict[str, float]]:
    """A catalog file and its store of `n` shapes; the seconds the building steps took."""
    file = catalog_file(folder, NAME, {"source": {"kind": "procedural", "family": "chair", "count": n}})
    from flows.registry import load_catalog

    store_path = load_catalog(file, NAME).store_path
    store.init_store(store_path)
    ids = [f"chair_{i:05d}" for i in range(n)]
    for group in ("survey", "shapes", *GROUPS):
        if (store_path / group / ids[0]).exists():
            continue
        store.write_record(store_path, group, ids[0], record_arrays(group), {"key": "0" * 64, "shape_id": ids[0]})
        for sid in ids[1:]:
            shutil.copytree(store_path / group / ids[0], store_path / group / sid)
    keys = {sid: f"{i:064d}" for i, sid in enumerate(ids)}
    figures = {}
    for stage in STAGES:
        started = time.perf_counter()
        manifest = {"ready": ids, "keys": keys, "last_run": "2026-12-22T06:00:00", "processed": n, "seconds": 1.0}
        store.write_manifest(store_path, stage, manifest)
        figures[f"{stage} manifest + consolidation (s)"] = time.perf_counter() - started
    return file, store_path, figures


def timed(code: str) -> float:
    """Seconds the snippet reports (it prints them), in a fresh interpreter."""
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, capture_output=True, text=True)
    return float(out.stdout.strip().splitlines()[-1])


def measure(n: int) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as tmp:
        file, store_path, figures = build(Path(tmp), n)
        sid = "chair_00001"
        started = time.perf_counter()
        cli = [sys.executable, "-m", "flows.cli", "status", NAME, "--catalog-file", str(file)]
        subprocess.run(cli, cwd=ROOT, check=True, capture_output=True)
        figures["`shapeflow status` command (s)"] = time.perf_counter() - started
        figures["status, in a warm process (s)"] = timed(
            "import time; from flows.status import catalog_status as s; t = time.perf_counter(); "
            f"s({str(file)!r}, {NAME!r}); print(time.perf_counter() - t)"
        )
        opening = "import time, warnings, {m}; warnings.simplefilter('ignore'); t = time.perf_counter(); {call}; "
        opening += "print(time.perf_counter() - t)"
        figures["status, again in that process: the store's part (s)"] = timed(
            f"import time; from flows.status import catalog_status as s; s({str(file)!r}, {NAME!r}); "
            f"t = time.perf_counter(); s({str(file)!r}, {NAME!r}); print(time.perf_counter() - t)"
        )
        record = str(store_path / "canonical" / sid)
        for label, module, call in (
            (
                "xarray.open_zarr(group=canonical/<id>) (s)",
                "xarray",
                f"xarray.open_zarr({str(store_path)!r}, group='canonical/{sid}').load()",
            ),
            (
                "xarray.open_zarr(group=..., consolidated=False) (s)",
                "xarray",
                f"xarray.open_zarr({str(store_path)!r}, group='canonical/{sid}', consolidated=False).load()",
            ),
            ("zarr.open_group(record) (s)", "zarr", f"zarr.open_group({record!r}, mode='r')"),
            (
                "store.read_record(shapes/<id>) (s)",
                "pipeline.store",
                f"pipeline.store.read_record(__import__('pathlib').Path({str(store_path)!r}), 'shapes', {sid!r})",
            ),
        ):
            figures[label] = timed(opening.format(m=module, call=call))
        figures["before: status again, the root's JSON parsed whole (s)"] = timed(
            "import json, time; from pipeline import store; from flows.status import catalog_status as s; "
            "store.read_root_attrs = lambda p: json.loads(open(f'{p}/zarr.json').read())['attributes']; "
            f"s({str(file)!r}, {NAME!r}); t = time.perf_counter(); s({str(file)!r}, {NAME!r}); "
            "print(time.perf_counter() - t)"
        )
        started = time.perf_counter()
        zarr.consolidate_metadata(str(store_path))
        figures["before: zarr.consolidate_metadata (s)"] = time.perf_counter() - started
        figures["root zarr.json (MB)"] = (store_path / "zarr.json").stat().st_size / 1e6
        return figures


def main() -> int:
    sizes = [int(a) for a in sys.argv[1:]] or [40, 400, 4000]
    results = {n: measure(n) for n in sizes}
    for n, figures in results.items():
        print(n, json.dumps(figures))
    rows = list(next(iter(results.values())))
    machine = subprocess.run("lscpu | grep 'Model name'", shell=True, capture_output=True, text=True).stdout
    machine = " ".join(machine.split(":", 1)[-1].split()) or "unknown"
    lines = [
        f"Opening the store as the catalog grows: a synthetic store of N shapes (records of the real array "
        f"names, {POINTS} points each; survey, shapes, canonical and correspondence records), each figure a fresh "
        f"process. Machine: {machine}, 2 cores shared with other work; `python bench/bench_store.py "
        f"{' '.join(map(str, sizes))}`, {time.strftime('%Y-%m-%d')}.",
        "",
        "| | " + " | ".join(f"{n:,} shapes" for n in sizes) + " |",
        "|---|" + "---|" * len(sizes),
    ]
    lines += [f"| {row} | " + " | ".join(f"{results[n][row]:.2f}" for n in sizes) + " |" for row in rows]
    write_table(RESULTS / "store.md", lines + NOTES)
    return 0


if __name__ == "__main__":
    sys.exit(main())
