"""The asset library's index: one row per asset with its quality figures, as CSV and Parquet.

Its "clean" column says which assets can be shipped as they are: not self-intersecting, and closed where
their template is closed; an asset that is not carries its flaws (the assets stage's "flaws" column).

The file columns name each asset file relative to the index's own folder, so that the library folder can
be moved or copied whole; `read_library_index(path, resolve=True)` turns them into paths from wherever the
index is now."""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.files import write_if_changed

LIBRARY_COLUMNS = {
    "asset_id": str,
    "template": str,
    "target": str,
    "chamfer_l1": float,
    "volume_ratio": float,
    "degenerate_faces": int,
    "self_intersects": bool,
    "clean": bool,  # not self-intersecting, closed where its template is (pipeline.assets.quality.verdict)
    "n_vertices": int,
    "file_ply": str,
    "file_glb": str,
}
FILE_COLUMNS = ("file_ply", "file_glb", "file_full_ply", "file_full_glb")  # relative to the index's folder
# Required columns an index written before them lacks: such an index reads back with None there (not
# measured), so that `shapeflow report` on an older library still works until the assets are rebuilt.
ADDED_COLUMNS = ("clean",)


def _columns(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    cols = list(LIBRARY_COLUMNS)
    for k, row in enumerate(rows):
        missing = [c for c in LIBRARY_COLUMNS if c not in row]
        if missing:
            raise ValueError(
                f"library index row {k} ({row.get('asset_id', '?')}): missing {missing}; "
                f"required columns: {list(LIBRARY_COLUMNS)}"
            )
        cols += [c for c in row if c not in cols]  # extra columns follow, in order of first appearance
    return cols


def _plain(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    return value


def write_library_index(path: str | os.PathLike, rows: Iterable[Mapping[str, Any]]) -> list[Path]:
    """Write the asset library index, one row per asset, as CSV at ``path`` and as Parquet next to it
    (same name, suffix .parquet) when pyarrow imports. Columns: LIBRARY_COLUMNS first, then any extra
    keys of the rows. A file that already holds the same content is left as it is (not rewritten). Returns
    the index's files."""
    path = Path(path)
    rows = [{k: _plain(v) for k, v in row.items()} for row in rows]
    cols = _columns(rows)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n", extrasaction="raise")
    writer.writeheader()
    for row in rows:
        writer.writerow({c: row.get(c, "") for c in cols})
    csv_path = path if path.suffix == ".csv" else path.with_suffix(".csv")
    write_if_changed(csv_path, buf.getvalue())
    written = [csv_path]
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return written
    arrow_types = {str: pa.string(), float: pa.float64(), int: pa.int64(), bool: pa.bool_()}
    fields = [pa.field(c, arrow_types[LIBRARY_COLUMNS[c]]) for c in LIBRARY_COLUMNS]
    data = {c: [row.get(c) for row in rows] for c in cols}
    table = pa.table({c: pa.array(data[c], type=f.type) for c, f in zip(LIBRARY_COLUMNS, fields, strict=True)})
    for c in cols[len(LIBRARY_COLUMNS) :]:
        table = table.append_column(c, pa.array(data[c]))
    pq_path = csv_path.with_suffix(".parquet")
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    write_if_changed(pq_path, sink.getvalue().to_pybytes())
    written.append(pq_path)
    return written


def _parse_cell(text: str, kind: type | None) -> Any:
    if kind is bool:
        if text not in ("True", "False"):
            raise ValueError(f"not a boolean: {text!r}")
        return text == "True"
    if kind is not None:
        return kind(text)
    # Extra columns: the narrowest type the text reads back as.
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return {"True": True, "False": False}.get(text, text)


def read_library_index(path: str | os.PathLike, resolve: bool = False) -> list[dict[str, Any]]:
    """Read a library index written by ``write_library_index`` (CSV, or Parquet by suffix) -> one dict
    per asset, values typed as LIBRARY_COLUMNS says (extra CSV columns as int, float, bool or str; an
    ADDED_COLUMNS column the index predates as None).
    ``resolve``: the file columns as paths joined to the index's folder (as stored: relative to it)."""
    path = Path(path)
    if path.suffix == ".parquet":
        import pyarrow.parquet as pq

        rows = pq.read_table(path).to_pylist()
    else:
        with open(path, newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            missing = [c for c in LIBRARY_COLUMNS if c not in (reader.fieldnames or []) and c not in ADDED_COLUMNS]
            if missing:
                raise ValueError(f"{path}: not a library index, missing columns {missing}")
            rows = [{k: _parse_cell(v, LIBRARY_COLUMNS.get(k)) for k, v in row.items()} for row in reader]
    for row in rows:
        for c in ADDED_COLUMNS:
            row.setdefault(c, None)
    if resolve:
        for row in rows:
            row.update({c: str(path.parent / row[c]) if row.get(c) else "" for c in FILE_COLUMNS})
    return rows
