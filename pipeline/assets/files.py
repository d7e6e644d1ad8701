"""Annotated asset meshes as files: PLY and GLB writers and readers, and the canonical-coordinate colours.

An asset is a template's own mesh (its connectivity and details) moved into a target shape. Each vertex
carries its canonical (hub) coordinates, also shown as its colour (RGB = normalised canonical xyz, as in
the paper's figures, so that corresponding regions of different assets have the same colour), the part
label transferred from the target, and the index of its corresponding vertex on the target.

- PLY, binary little-endian, written here with numpy structured arrays (exact, and any reader that
  ignores unknown properties, MeshLab and Blender included, opens it): per vertex x, y, z (float32),
  red, green, blue, alpha (uchar), canonical_x, canonical_y, canonical_z (float32), label (int32),
  quality (float32: the label again, as the per-vertex scalar MeshLab and pymeshlab read:
  ``vertex_scalar_array()``, "Colorize by vertex quality"), target_vertex (int32) and optionally
  target_distance (float32); faces as ``list uchar int``. The header carries the asset's metadata (template,
  target, frame, the 4x4 transforms to the target's original and normalised frames, label names) as compact
  JSON cut over ``comment shapeflow <k>/<n> <part>`` lines, and one ``comment label <id> <name>`` line per
  part label. No header line is longer than PLY_LINE_LIMIT (200) characters, whatever the catalog's names
  and frames: MeshLab's PLY reader refuses a header line of 510 characters or more ("Syntax error on
  header"). The JSON is ASCII (json's escapes) and no part begins or ends with a space (a space there is
  written as its JSON escape), so a reader that trims lines still reads it back equal; a label line too
  long is shortened with "..." (the full name is in the metadata), a long free comment continues on the
  next comment lines. Files written with the older single ``comment shapeflow {JSON}`` line read back.
- GLB (glTF 2.0 binary), written here from the spec: POSITION, COLOR_0 (normalised RGBA bytes) and the
  application-specific attributes _CANONICAL (VEC3 float), _LABEL and _TARGET_VERTEX (SCALAR float: the
  spec forbids unsigned ints for custom attributes and has no 32-bit signed type; float32 holds every
  integer below 2^24 exactly, and the writer refuses larger ones); the same metadata in the mesh's extras.

`load_asset_trimesh(path)` opens either as a ``trimesh.Trimesh`` whose ``vertex_attributes`` hold the
annotations (label, canonical, target_vertex, ...) and whose ``metadata`` holds the asset's metadata.

Every write is atomic (``pipeline.files.atomic_write``).
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from pipeline.errors import InvalidMeshError
from pipeline.files import atomic_write

# The colour box: the unit cube of normalised shapes padded by 0.05 on each side, fixed so that colours
# are comparable across shapes (a per-shape min/max box would give the same point different colours).
COLOR_LO = -0.55
COLOR_HI = 0.55

# float32 represents every integer of magnitude below 2^24 exactly (the GLB integer attributes).
_FLOAT32_EXACT_INT = 1 << 24


def canonical_colors(
    canonical: np.ndarray, lo: float | np.ndarray | None = None, hi: float | np.ndarray | None = None
) -> np.ndarray:
    """Vertex colours from canonical coordinates (N, 3) -> RGBA (N, 4) uint8.

    RGB = (canonical - lo) / (hi - lo) x 255, rounded, clipped to [0, 255]; alpha 255. ``lo``/``hi``
    (scalars or (3,)) default to the padded unit cube [-0.55, 0.55]^3. Non-finite coordinates map to 0.
    """
    c = np.asarray(canonical, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 3:
        raise ValueError(f"canonical: expected (N, 3), got {c.shape}")
    lo_ = np.broadcast_to(np.asarray(COLOR_LO if lo is None else lo, dtype=np.float64), (3,))
    hi_ = np.broadcast_to(np.asarray(COLOR_HI if hi is None else hi, dtype=np.float64), (3,))
    if not np.all(hi_ > lo_):
        raise ValueError(f"colour box needs hi > lo, got lo={lo_}, hi={hi_}")
    rgb = np.nan_to_num((c - lo_) / (hi_ - lo_) * 255.0, nan=0.0, posinf=255.0, neginf=0.0)
    out = np.full((len(c), 4), 255, dtype=np.uint8)
    out[:, :3] = np.clip(np.rint(rgb), 0, 255).astype(np.uint8)
    return out


@dataclass
class AnnotatedMesh:
    """What an asset file holds: a mesh and, per vertex, its annotations."""

    vertices: np.ndarray  # (V, 3)
    faces: np.ndarray  # (F, 3) int
    canonical: np.ndarray  # (V, 3) canonical (hub) coordinates
    labels: np.ndarray  # (V,) int part label (-1 unlabelled)
    target_vertex: np.ndarray  # (V,) int: the corresponding vertex of the target
    target_distance: np.ndarray | None = None  # (V,) canonical-space distance of that match
    colors: np.ndarray | None = None  # (V, 4) uint8; default canonical_colors(canonical)


def _check_asset(mesh: AnnotatedMesh, source: str) -> tuple[np.ndarray, ...]:
    """(vertices, faces, canonical, labels, target_vertex, rgba) checked; InvalidMeshError naming `source`."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces)
    c = np.asarray(mesh.canonical, dtype=np.float64)
    lab = np.asarray(mesh.labels)
    idx = np.asarray(mesh.target_vertex)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise InvalidMeshError(source, f"expected vertices (V, 3), got {v.shape}")
    n = len(v)
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise InvalidMeshError(source, f"expected integer faces (F, 3), got {f.shape} {f.dtype}")
    if f.size and (f.min() < 0 or f.max() >= n):
        raise InvalidMeshError(source, f"face indices out of range for {n} vertices")
    if not np.isfinite(v).all():
        raise InvalidMeshError(source, "non-finite vertex coordinates")
    if c.shape != (n, 3):
        raise InvalidMeshError(source, f"canonical shape {c.shape} does not match {n} vertices")
    for name, a in (("labels", lab), ("target_vertex", idx)):
        if a.shape != (n,) or not np.issubdtype(a.dtype, np.integer):
            raise InvalidMeshError(source, f"{name}: expected ({n},) integers, got {a.shape} {a.dtype}")
        if a.size and (a.min() < -(2**31) or a.max() >= 2**31):
            raise InvalidMeshError(source, f"{name}: values do not fit in int32")
    rgba = canonical_colors(c) if mesh.colors is None else np.asarray(mesh.colors, dtype=np.uint8)
    if rgba.shape != (n, 4):
        raise InvalidMeshError(source, f"colors: expected ({n}, 4) uint8, got {rgba.shape}")
    return v, f.astype(np.int64), c, lab.astype(np.int64), idx.astype(np.int64), rgba


# ---------------------------------------------------------------------------------------------------
# PLY


_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


METADATA_COMMENT = "shapeflow "  # the PLY comment lines that hold the asset's metadata as JSON
PLY_LINE_LIMIT = 200  # the longest header line written (MeshLab refuses lines of 510 characters and more)
_METADATA_PART = 160  # JSON characters per metadata line: "comment shapeflow k/n " + part <= PLY_LINE_LIMIT


def _header_text(text: Any) -> str:
    """`text` as one header line's ASCII words: whitespace (a newline would end the line early and corrupt
    the file) collapsed to single spaces, other characters outside ASCII as backslash escapes."""
    return " ".join(str(text).split()).encode("ascii", "backslashreplace").decode("ascii")


def _comment_lines(text: Any) -> list[str]:
    """A free comment as ``comment`` lines of at most PLY_LINE_LIMIT characters (cut between words in a
    line's second half, else at the limit)."""
    width = PLY_LINE_LIMIT - len("comment ")
    lines, rest = [], _header_text(text)
    while len(rest) > width:
        cut = rest.rfind(" ", width // 2, width + 1)
        cut = cut if cut > 0 else width
        lines.append(rest[:cut])
        rest = rest[cut:].lstrip(" ")
    return [f"comment {line}" for line in [*lines, rest]]


def _metadata_lines(metadata: Mapping[str, Any]) -> list[str]:
    """The metadata as ``comment shapeflow <k>/<n> <part>`` lines (module docstring): compact ASCII JSON
    cut into parts of at most _METADATA_PART characters, the spaces a part begins or ends with escaped."""
    text = json.dumps(dict(metadata), separators=(",", ":"))
    parts, start = [], 0
    while start < len(text):
        stop = min(start + _METADATA_PART, len(text))
        # Compact JSON has spaces only inside strings, where the escape \\u0020 means the same character.
        while len(part := _edge_spaces_escaped(text[start:stop])) > _METADATA_PART:
            stop -= 1  # an escaped space is longer: take fewer characters
        parts.append(part)
        start = stop
    lines = [f"comment {METADATA_COMMENT}{k}/{len(parts)} {part}" for k, part in enumerate(parts, 1)]
    assert max(map(len, lines)) <= PLY_LINE_LIMIT, "metadata header line over the limit"
    return lines


def _edge_spaces_escaped(part: str) -> str:
    head = len(part) - len(part.lstrip(" "))
    tail = len(part) - len(part.rstrip(" "))
    if head == len(part):
        return "\\u0020" * len(part)
    return "\\u0020" * head + part[head : len(part) - tail] + "\\u0020" * tail


def write_asset_ply(
    path: str | os.PathLike,
    mesh: AnnotatedMesh,
    comments: Sequence[str] = (),
    metadata: Mapping[str, Any] | None = None,
) -> Path:
    """Write an annotated asset as a binary PLY (layout in the module docstring); returns the path.

    Vertices and canonical coordinates are stored as float32, labels and target vertices as int32, target
    distances as float32 when given. ``comments`` (e.g. template and target ids) go into the header, and
    ``metadata`` (plain JSON) as ``shapeflow k/n`` comments, with a ``label`` comment per ``label_names``
    entry; no header line is longer than PLY_LINE_LIMIT characters (module docstring).
    """
    path = Path(path)
    v, f, c, lab, idx, rgba = _check_asset(mesh, str(path))
    fields = [
        ("x", "<f4"),
        ("y", "<f4"),
        ("z", "<f4"),
        ("red", "u1"),
        ("green", "u1"),
        ("blue", "u1"),
        ("alpha", "u1"),
        ("canonical_x", "<f4"),
        ("canonical_y", "<f4"),
        ("canonical_z", "<f4"),
        ("label", "<i4"),
        ("quality", "<f4"),
        ("target_vertex", "<i4"),
    ]
    if mesh.target_distance is not None:
        dist = np.asarray(mesh.target_distance, dtype=np.float32)
        if dist.shape != (len(v),):
            raise InvalidMeshError(str(path), f"target_distance: expected ({len(v)},), got {dist.shape}")
        fields.append(("target_distance", "<f4"))
    vert = np.empty(len(v), dtype=fields)
    for k, name in enumerate("xyz"):
        vert[name] = v[:, k]
        vert[f"canonical_{name}"] = c[:, k]
    for k, name in enumerate(("red", "green", "blue", "alpha")):
        vert[name] = rgba[:, k]
    vert["label"] = lab
    vert["quality"] = lab
    vert["target_vertex"] = idx
    if mesh.target_distance is not None:
        vert["target_distance"] = dist
    face = np.empty(len(f), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    face["n"] = 3
    face["v"] = f
    ply_type = {"<f4": "float", "u1": "uchar", "<i4": "int"}
    header = ["ply", "format binary_little_endian 1.0"]
    for line in comments:
        header += _comment_lines(line)
    if metadata:
        header += _metadata_lines(metadata)
        for k, n in enumerate(metadata.get("label_names", ())):
            line = f"comment label {k} {_header_text(n)}"
            header.append(line if len(line) <= PLY_LINE_LIMIT else line[: PLY_LINE_LIMIT - 3] + "...")
    header.append(f"element vertex {len(v)}")
    header += [f"property {ply_type[t]} {name}" for name, t in fields]
    header += [f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    data = ("\n".join(header) + "\n").encode("ascii") + vert.tobytes() + face.tobytes()
    atomic_write(path, data)
    return path


def _parse_ply_header(raw: bytes, source: str) -> tuple[str, list[str], list[dict], int]:
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise InvalidMeshError(source, "not a PLY file (no 'ply' magic or no end_header)")
    nl = raw.find(b"\n", end)
    body_start = nl + 1 if nl >= 0 else len(raw)
    fmt, comments, elements = "", [], []
    for line in raw[:end].decode("ascii", errors="replace").splitlines()[1:]:
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "format":
            fmt = parts[1]
        elif parts[0] in ("comment", "obj_info"):
            comments.append(line.split(None, 1)[1] if len(parts) > 1 else "")
        elif parts[0] == "element":
            elements.append({"name": parts[1], "count": int(parts[2]), "props": []})
        elif parts[0] == "property":
            if not elements:
                raise InvalidMeshError(source, "PLY property before any element")
            try:
                if parts[1] == "list":
                    elements[-1]["props"].append((parts[4], "list", _PLY_TYPES[parts[2]], _PLY_TYPES[parts[3]]))
                else:
                    elements[-1]["props"].append((parts[2], _PLY_TYPES[parts[1]]))
            except (KeyError, IndexError) as exc:
                raise InvalidMeshError(source, f"unsupported PLY property line {line!r}") from exc
    if fmt not in ("binary_little_endian", "binary_big_endian"):
        raise InvalidMeshError(source, f"PLY format {fmt or '(none)'} not supported (binary only)")
    return fmt, comments, elements, body_start


def read_asset_ply(path: str | os.PathLike) -> dict[str, Any]:
    """Read a binary triangle PLY (those ``write_asset_ply`` writes, and others with scalar vertex
    properties) back exactly.

    Returns "vertices" (V, 3) and "faces" (F, 3) int64, "properties" (every vertex property by name, in
    its stored dtype), "comments" (header comment lines), "metadata" (the JSON of the ``shapeflow``
    comments, {} without them), and when present "colors" (V, 4) uint8
    (alpha 255 if absent), "canonical" (V, 3), "label" (V,) int64, "target_vertex" (V,) int64,
    "target_distance" (V,).
    """
    source = str(path)
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise InvalidMeshError(source, f"cannot read: {exc}") from exc
    fmt, comments, elements, offset = _parse_ply_header(raw, source)
    order = "<" if fmt == "binary_little_endian" else ">"
    out: dict[str, Any] = {"comments": comments, "metadata": _ply_metadata(comments, source)}
    for el in elements:
        props = el["props"]
        if any(p[1] == "list" for p in props):
            if el["name"] != "face" or len(props) != 1:
                raise InvalidMeshError(source, f"PLY element {el['name']!r}: list properties not supported")
            _, _, count_t, item_t = props[0]
            dtype = np.dtype([("n", order + count_t), ("v", order + item_t, (3,))])
        else:
            dtype = np.dtype([(name, order + t) for name, t in props])
        size = dtype.itemsize * el["count"]
        if offset + size > len(raw):
            raise InvalidMeshError(source, f"PLY truncated in element {el['name']!r}")
        arr = np.frombuffer(raw, dtype=dtype, count=el["count"], offset=offset)
        offset += size
        if el["name"] == "face":
            if np.any(arr["n"] != 3):
                raise InvalidMeshError(source, "only triangle faces are supported")
            out["faces"] = arr["v"].astype(np.int64)
        elif el["name"] == "vertex":
            out["properties"] = {name: arr[name].copy() for name in arr.dtype.names}
    props = out.get("properties")
    if props is None or not {"x", "y", "z"} <= props.keys():
        raise InvalidMeshError(source, "PLY has no vertex element with x, y, z")
    out["vertices"] = np.stack([props[k] for k in "xyz"], axis=1)
    out.setdefault("faces", np.zeros((0, 3), dtype=np.int64))
    if {"red", "green", "blue"} <= props.keys():
        alpha = props.get("alpha", np.full(len(props["x"]), 255, dtype=np.uint8))
        out["colors"] = np.stack([props["red"], props["green"], props["blue"], alpha], axis=1).astype(np.uint8)
    if {"canonical_x", "canonical_y", "canonical_z"} <= props.keys():
        out["canonical"] = np.stack([props[f"canonical_{k}"] for k in "xyz"], axis=1)
    for key in ("label", "target_vertex"):
        if key in props:
            out[key] = props[key].astype(np.int64)
    if "target_distance" in props:
        out["target_distance"] = props["target_distance"]
    return out


def _ply_metadata(comments: list[str], source: str) -> dict[str, Any]:
    """The asset's metadata from its ``shapeflow k/n`` comment lines (or the older single JSON line)."""
    parts: dict[int, str] = {}
    counts = set()
    for line in comments:
        if not line.startswith(METADATA_COMMENT):
            continue
        rest = line[len(METADATA_COMMENT) :].strip()
        if rest.startswith("{"):  # written before the metadata was cut over lines
            parts, counts = {1: rest}, {1}
            break
        number, _, part = rest.partition(" ")
        k, _, n = number.partition("/")
        if not (k.isdigit() and n.isdigit() and 1 <= int(k) <= int(n)) or int(k) in parts:
            raise InvalidMeshError(source, f"unreadable shapeflow metadata comment {line[:60]!r}")
        parts[int(k)] = part.strip()
        counts.add(int(n))
    if not parts:
        return {}
    if len(counts) != 1 or len(parts) != max(counts):
        missing = sorted(set(range(1, max(counts) + 1)) - set(parts))
        raise InvalidMeshError(source, f"shapeflow metadata comment lines {missing} missing (of {max(counts)})")
    try:
        return json.loads("".join(parts[k] for k in sorted(parts)))
    except json.JSONDecodeError as exc:
        raise InvalidMeshError(source, f"unreadable shapeflow metadata comment: {exc}") from exc


# ---------------------------------------------------------------------------------------------------
# GLB

_GL_FLOAT, _GL_UNSIGNED_BYTE, _GL_UNSIGNED_INT = 5126, 5121, 5125
_GL_ARRAY_BUFFER, _GL_ELEMENT_ARRAY_BUFFER = 34962, 34963


class _GlbArray(NamedTuple):
    """One array of the GLB's binary chunk: its glTF attribute (None: the triangle indices), its data and
    its accessor's component type, type, bufferView target and whether it is normalised."""

    attribute: str | None
    data: np.ndarray
    component: int
    type: str
    target: int = _GL_ARRAY_BUFFER
    normalized: bool = False


def _glb_buffer(arrays: list[_GlbArray]) -> tuple[bytearray, list[dict], list[dict]]:
    """The binary chunk (each bufferView 4-byte aligned, as vertex attributes must be), its bufferViews
    and its accessors, one of each per array in order."""
    buffer = bytearray()
    views, accessors = [], []
    for arr in arrays:
        buffer += b"\0" * (-len(buffer) % 4)
        views.append({"buffer": 0, "byteOffset": len(buffer), "byteLength": arr.data.nbytes, "target": arr.target})
        acc = {"bufferView": len(views) - 1, "componentType": arr.component, "count": len(arr.data), "type": arr.type}
        if arr.normalized:
            acc["normalized"] = True
        accessors.append(acc)
        buffer += arr.data.tobytes()
    buffer += b"\0" * (-len(buffer) % 4)
    return buffer, views, accessors


def _glb_file(gltf: dict[str, Any], buffer: bytes) -> bytes:
    """The GLB container: its header, the JSON chunk (padded with spaces) and the binary one (zeros)."""
    js = json.dumps(gltf, separators=(",", ":")).encode("utf-8")
    js += b" " * (-len(js) % 4)
    total = 12 + 8 + len(js) + 8 + len(buffer)
    return (
        struct.pack("<4sII", b"glTF", 2, total)
        + struct.pack("<I4s", len(js), b"JSON")
        + js
        + struct.pack("<I4s", len(buffer), b"BIN\0")
        + bytes(buffer)
    )


def write_asset_glb(
    path: str | os.PathLike, mesh: AnnotatedMesh, metadata: Mapping[str, Any] | None = None, name: str = "asset"
) -> Path:
    """Write an annotated asset as GLB (glTF 2.0 binary, attributes in the module docstring).

    One mesh, one triangle primitive, vertices in the given order (no welding or reordering);
    ``metadata`` (plain JSON, e.g. template and target ids) goes into the mesh's "extras". Labels and
    target indices must be below 2^24 in magnitude (exact in float32). Returns the path.
    """
    path = Path(path)
    v, f, c, lab, idx, rgba = _check_asset(mesh, str(path))
    for key, a in (("labels", lab), ("target_vertex", idx)):
        if a.size and np.abs(a).max() >= _FLOAT32_EXACT_INT:
            raise InvalidMeshError(str(path), f"{key}: values of 2^24 or more are not exact in a GLB float")
    pos = np.ascontiguousarray(v, dtype="<f4")
    arrays = [
        _GlbArray("POSITION", pos, _GL_FLOAT, "VEC3"),
        _GlbArray("COLOR_0", np.ascontiguousarray(rgba), _GL_UNSIGNED_BYTE, "VEC4", normalized=True),
        _GlbArray("_CANONICAL", np.ascontiguousarray(c, dtype="<f4"), _GL_FLOAT, "VEC3"),
        _GlbArray("_LABEL", lab.astype("<f4"), _GL_FLOAT, "SCALAR"),
        _GlbArray("_TARGET_VERTEX", idx.astype("<f4"), _GL_FLOAT, "SCALAR"),
        _GlbArray(
            None, np.ascontiguousarray(f.reshape(-1), dtype="<u4"), _GL_UNSIGNED_INT, "SCALAR", _GL_ELEMENT_ARRAY_BUFFER
        ),
    ]
    buffer, views, accessors = _glb_buffer(arrays)
    # POSITION accessors must carry min and max (glTF 2.0, 3.6.2.4); computed on the stored float32.
    accessors[0]["min"] = pos.min(axis=0).tolist() if len(pos) else [0.0] * 3
    accessors[0]["max"] = pos.max(axis=0).tolist() if len(pos) else [0.0] * 3
    primitive = {
        "attributes": {arr.attribute: k for k, arr in enumerate(arrays) if arr.attribute is not None},
        "indices": len(arrays) - 1,
        "mode": 4,
    }
    gltf_mesh: dict[str, Any] = {"name": name, "primitives": [primitive]}
    if metadata:
        gltf_mesh["extras"] = dict(metadata)
    gltf = {
        "asset": {"version": "2.0", "generator": "shapeflow-pipeline"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": name}],
        "meshes": [gltf_mesh],
        "accessors": accessors,
        "bufferViews": views,
        "buffers": [{"byteLength": len(buffer)}],
    }
    atomic_write(path, _glb_file(gltf, buffer))
    return path


def read_asset_glb(path: str | os.PathLike) -> dict[str, Any]:
    """Reopen an asset GLB with trimesh (an independent reader, as a user's tool would) -> "vertices"
    (V, 3) float32, "faces" (F, 3) int64, "colors" (V, 4) uint8, "canonical" (V, 3), "label" (V,) int64,
    "target_vertex" (V,) int64, "metadata" (the mesh's extras)."""
    import trimesh

    source = str(path)
    try:
        loaded = trimesh.load(path, process=False, force="scene")
    except Exception as exc:  # trimesh raises many types for a bad file; name the file either way
        raise InvalidMeshError(source, f"cannot load GLB: {exc}") from exc
    geoms = list(loaded.geometry.values())
    if len(geoms) != 1:
        raise InvalidMeshError(source, f"expected one mesh, found {len(geoms)}")
    m = geoms[0]
    attrs = m.vertex_attributes
    missing = {"_CANONICAL", "_LABEL", "_TARGET_VERTEX"} - set(attrs)
    if missing:
        raise InvalidMeshError(source, f"missing vertex attributes {sorted(missing)}")
    return {
        "vertices": np.asarray(m.vertices, dtype=np.float32),
        "faces": np.asarray(m.faces, dtype=np.int64),
        "colors": np.asarray(m.visual.vertex_colors, dtype=np.uint8),
        "canonical": np.asarray(attrs["_CANONICAL"], dtype=np.float32).reshape(-1, 3),
        "label": np.rint(np.asarray(attrs["_LABEL"], dtype=np.float64).reshape(-1)).astype(np.int64),
        "target_vertex": np.rint(np.asarray(attrs["_TARGET_VERTEX"], dtype=np.float64).reshape(-1)).astype(np.int64),
        "metadata": _glb_extras(path),
    }


def _glb_extras(path: str | os.PathLike) -> dict[str, Any]:
    """The first mesh's extras of a GLB (read from its JSON chunk: trimesh does not keep mesh extras)."""
    raw = Path(path).read_bytes()
    (length,) = struct.unpack_from("<I", raw, 12)
    gltf = json.loads(raw[20 : 20 + length])
    return dict(gltf.get("meshes", [{}])[0].get("extras") or {})


def load_asset_trimesh(path: str | os.PathLike):
    """An asset file (PLY or GLB) as a ``trimesh.Trimesh``: vertex colours, ``vertex_attributes`` "label",
    "canonical" (V, 3), "target_vertex" (and "target_distance" when stored), ``metadata`` the asset's own
    (template, target, frame, transforms, label_names)."""
    import trimesh

    path = Path(path)
    data = read_asset_ply(path) if path.suffix.lower() == ".ply" else read_asset_glb(path)
    names = ("label", "canonical", "target_vertex", "target_distance")
    mesh = trimesh.Trimesh(data["vertices"], data["faces"], vertex_colors=data.get("colors"), process=False)
    for name in names:
        if name in data:
            mesh.vertex_attributes[name] = data[name]
    mesh.metadata.update(data["metadata"])
    return mesh
