"""HTML building blocks of the report: cells, tables (from dicts, rows or Markdown), figures, scripts."""

from __future__ import annotations

import base64
import datetime as _dt
import html
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import ShapeFlowError


def empty(text: str) -> str:
    return f'<p class="empty">{html.escape(text)}</p>'


def fmt(v: Any) -> str:
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, bool) or v is None:
        return "" if v is None else str(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        if v == 0:
            return "0"
        if v.is_integer() and abs(v) < 1e9:
            return str(int(v))
        return f"{v:.4g}"
    if isinstance(v, _dt.datetime | _dt.date):
        return v.isoformat(sep=" ", timespec="seconds") if isinstance(v, _dt.datetime) else v.isoformat()
    if isinstance(v, _dt.timedelta):
        return f"{v.total_seconds():.1f} s"
    return str(v)


_STATE_WORDS = {"completed", "done", "ok", "cached", "failed", "crashed", "error", "running", "pending"}


def _td(v: Any) -> str:
    """One table cell: nested dicts and lists of dicts become sub-tables, numbers align right, stage
    states get a colour."""
    if isinstance(v, Mapping):
        return f"<td>{kv_table(v)}</td>"
    if isinstance(v, list | tuple) and v and all(isinstance(x, Mapping) for x in v):
        return f"<td>{table_any(list(v))}</td>"
    if isinstance(v, list | tuple | np.ndarray):
        return f"<td>{html.escape(', '.join(fmt(x) for x in v))}</td>"
    text = html.escape(fmt(v))
    if isinstance(v, int | float | np.number) and not isinstance(v, bool):
        return f'<td class="num">{text}</td>'
    if isinstance(v, str) and v.strip().lower() in _STATE_WORDS:
        return f'<td><span class="state-{v.strip().lower()}">{text}</span></td>'
    return f"<td>{text}</td>"


def kv_table(d: Mapping[str, Any]) -> str:
    rows = "".join(f"<tr><th>{html.escape(str(k))}</th>{_td(v)}</tr>" for k, v in d.items())
    return f'<table class="kv">{rows}</table>'


def html_table(columns: Sequence[Any], rows: Sequence[Sequence[Any]]) -> str:
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in columns)
    body = "".join("<tr>" + "".join(_td(v) for v in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def table_any(t: Any) -> str:
    """A markdown pipe table, a list of dicts, a list of rows (header first), or a {col: values} dict."""
    if isinstance(t, str):
        parsed = _parse_markdown_table(t)
        return html_table(*parsed) if parsed else f"<pre>{html.escape(t)}</pre>"
    if isinstance(t, Mapping):
        cols = list(t)
        n = max((len(t[c]) for c in cols), default=0)
        return html_table(cols, [[t[c][i] if i < len(t[c]) else "" for c in cols] for i in range(n)])
    rows = list(t)
    if not rows:
        return empty("(empty table)")
    if all(isinstance(r, Mapping) for r in rows):
        cols = list(dict.fromkeys(k for r in rows for k in r))
        return html_table(cols, [[r.get(c, "") for c in cols] for r in rows])
    return html_table(list(rows[0]), [list(r) for r in rows[1:]])


def _parse_markdown_table(text: str) -> tuple[list[str], list[list[str]]] | None:
    lines = [ln.strip() for ln in text.strip().splitlines() if ln.strip()]
    if len(lines) < 2 or not all(ln.startswith("|") for ln in lines):
        return None

    def cells(ln: str) -> list[str]:
        return [c.strip() for c in ln.strip("|").split("|")]

    sep = cells(lines[1])
    if not all(c and set(c) <= set(":-") for c in sep):
        return None
    return cells(lines[0]), [cells(ln) for ln in lines[2:]]


def _image_bytes(img: Path | str | bytes) -> bytes:
    return bytes(img) if isinstance(img, bytes | bytearray) else Path(img).read_bytes()


def figure(img: Path | str | bytes, caption: str) -> str:
    try:
        raw = _image_bytes(img)
    except OSError as exc:
        return empty(f"Image missing ({caption}): {exc}")
    if raw.startswith(b"\x89PNG"):
        mime = "image/png"
    elif raw.startswith(b"\xff\xd8"):
        mime = "image/jpeg"
    else:
        where = "" if isinstance(img, bytes | bytearray) else f" {img}"
        return empty(f"Not a PNG or JPEG image{where} ({caption}).")
    src = f"data:{mime};base64,{base64.b64encode(raw).decode('ascii')}"
    return (
        f'<figure><img src="{src}" alt="{html.escape(caption)}">'
        f'<figcaption class="caption">{html.escape(caption)}</figcaption></figure>'
    )


def b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a).tobytes()).decode("ascii")


def read_script(path: Path) -> str:
    text = path.read_text(encoding="utf-8")
    if "</script" in text.lower():  # would end the inline <script> block early
        raise ShapeFlowError(f"{path}: contains '</script' and cannot be inlined")
    return text


def link_list(links: Sequence[tuple[str, str]]) -> str:
    """A list of links to files beside the page (hrefs relative to it)."""
    items = "".join(
        f'<li><a href="{html.escape(href, quote=True)}">{html.escape(label)}</a> '
        f'<span class="note">{html.escape(href)}</span></li>'
        for label, href in links
    )
    return f'<ul class="files">{items}</ul>'


ROWS_PER_PAGE = 100  # asset-table rows per data file (rows_NNNN.js), one page of the table


def data_script(key: str, payload: Any) -> str:
    """A data file beside the page: a classic script that hands `payload` to `ShapeFlowData.put(key, ...)`
    (a page opened from file:// may load a sibling script; Chromium refuses it a fetch())."""
    return f"ShapeFlowData.put({json.dumps(key)},{json.dumps(payload, separators=(',', ':'), allow_nan=False)});\n"


def read_data_script(text: str, name: str = "data file") -> tuple[str, Any]:
    """(key, payload) of a data file `data_script` wrote; a file of another form is refused, named."""
    head, tail = "ShapeFlowData.put(", ");\n"
    if not (text.startswith(head) and text.endswith(tail)):
        raise ShapeFlowError(f"{name}: not a report data file (ShapeFlowData.put(key, data);)")
    key, payload = json.loads(f"[{text[len(head) : -len(tail)]}]")
    return key, payload


def _cell(v: Any) -> list[Any]:
    """[text, sort key]: a number sorts by its value (a finite one), anything else by its text."""
    number = isinstance(v, int | float | np.number) and not isinstance(v, bool)
    return [fmt(v), float(v) if number and math.isfinite(float(v)) else None]


def asset_table(rows: Sequence[Mapping[str, Any]], view_of: Mapping[str, int]) -> tuple[str, dict[str, Any], dict]:
    """Every asset in one sortable, filterable, paged table (report_tables.js): its figures, links to its
    files (a row's "files": {format: href}) and a button that shows it in the 3D viewer (`view_of`: its
    view's index). Returns the table's HTML (the header only), its settings for the page, and its data
    files (`ROWS_PER_PAGE` rows each, name -> text), which the page loads a page at a time."""
    columns = [c for c in dict.fromkeys(k for r in rows for k in r) if c != "files"]
    head = "".join(f'<th data-column="{k}" title="sort">{html.escape(c)}</th>' for k, c in enumerate(columns))
    files = {}
    for first in range(0, len(rows), ROWS_PER_PAGE):
        page = [
            {
                "cells": [_cell(r.get(c)) for c in columns],
                "files": [[str(kind), str(href)] for kind, href in (r.get("files") or {}).items()],
                "name": str(r.get("asset_id", "")),
                "view": view_of.get(str(r.get("asset_id", ""))),
            }
            for r in rows[first : first + ROWS_PER_PAGE]
        ]
        name = f"rows_{first // ROWS_PER_PAGE:04d}"
        files[f"{name}.js"] = data_script(name, {"rows": page})
    markup = (
        '<div class="table-tools"><input type="search" class="table-filter" data-table="asset-table" '
        'placeholder="filter rows (any column)"> <span class="table-count"></span> '
        '<button type="button" class="table-prev" title="the previous rows">&lsaquo;</button>'
        '<button type="button" class="table-next" title="the next rows">&rsaquo;</button> '
        '<span class="note">click a column title to sort; rows are loaded a page at a time</span></div>'
        f'<table id="asset-table" class="sortable paged"><thead><tr>{head}<th>files</th><th></th></tr></thead>'
        "<tbody></tbody></table>"
    )
    return markup, {"count": len(rows), "per_page": ROWS_PER_PAGE, "columns": columns}, files
