"""The deformed asset library: annotated mesh files (PLY, GLB), their quality checks and the library index.

An asset is a template's own mesh (its connectivity and details) moved into a target shape. Each vertex
carries its canonical (hub) coordinates, also shown as its colour (RGB = normalised canonical xyz, as in
the paper's figures, so that corresponding regions of different assets have the same colour), the part
label transferred from the target, and the index of its corresponding vertex on the target.

Files:
- PLY, binary little-endian, written here with numpy structured arrays (exact, and any reader that
  ignores unknown properties, MeshLab and Blender included, opens it): per vertex x, y, z (float32),
  red, green, blue, alpha (uchar), canonical_x, canonical_y, canonical_z (float32), label (int32),
  target_vertex (int32) and optionally target_distance (float32); faces as ``list uchar int``.
- GLB (glTF 2.0 binary), written here from the spec: POSITION, COLOR_0 (normalised RGBA bytes) and the
  application-specific attributes _CANONICAL (VEC3 float), _LABEL and _TARGET_VERTEX (SCALAR float: the
  spec forbids unsigned ints for custom attributes and has no 32-bit signed type; float32 holds every
  integer below 2^24 exactly, and the writer refuses larger ones).

Every write is atomic (temporary name in the same folder, then rename).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import struct
import uuid
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import InvalidMeshError
from pipeline.metrics import chamfer_l1, normal_consistency, sample_surface
from shapeflow_model import enclosed_volume

# The colour box: the unit cube of normalised shapes padded by 0.05 on each side, fixed so that colours
# are comparable across shapes (a per-shape min/max box would give the same point different colours).
COLOR_LO = -0.55
COLOR_HI = 0.55

# float32 represents every integer of magnitude below 2^24 exactly (the GLB integer attributes).
_FLOAT32_EXACT_INT = 1 << 24


def _atomic_write(path: Path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".tmp-{path.name}-{uuid.uuid4().hex[:8]}")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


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


def _check_asset(
    vertices: np.ndarray,
    faces: np.ndarray,
    canonical: np.ndarray,
    labels: np.ndarray,
    correspondence_index: np.ndarray,
    source: str,
) -> tuple[np.ndarray, ...]:
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    c = np.asarray(canonical, dtype=np.float64)
    lab = np.asarray(labels)
    idx = np.asarray(correspondence_index)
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
    for name, a in (("labels", lab), ("correspondence_index", idx)):
        if a.shape != (n,) or not np.issubdtype(a.dtype, np.integer):
            raise InvalidMeshError(source, f"{name}: expected ({n},) integers, got {a.shape} {a.dtype}")
        if a.size and (a.min() < -(2**31) or a.max() >= 2**31):
            raise InvalidMeshError(source, f"{name}: values do not fit in int32")
    return v, f.astype(np.int64), c, lab.astype(np.int64), idx.astype(np.int64)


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


def write_asset_ply(
    path: str | os.PathLike,
    vertices: np.ndarray,
    faces: np.ndarray,
    canonical: np.ndarray,
    labels: np.ndarray,
    correspondence_index: np.ndarray,
    correspondence_distance: np.ndarray | None = None,
    comments: Sequence[str] = (),
    colors: np.ndarray | None = None,
) -> Path:
    """Write an annotated asset as a binary PLY (layout in the module docstring); returns the path.

    vertices (V, 3) and canonical (V, 3) are stored as float32, labels (V,) and correspondence_index
    (V,) (the corresponding vertex on the target) as int32, correspondence_distance (V,) as float32 if
    given. Colours default to ``canonical_colors(canonical)``. ``comments`` (e.g. template and target
    ids) go into the header, one line each.
    """
    path = Path(path)
    v, f, c, lab, idx = _check_asset(vertices, faces, canonical, labels, correspondence_index, str(path))
    rgba = canonical_colors(c) if colors is None else np.asarray(colors, dtype=np.uint8)
    if rgba.shape != (len(v), 4):
        raise InvalidMeshError(str(path), f"colors: expected ({len(v)}, 4) uint8, got {rgba.shape}")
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
        ("target_vertex", "<i4"),
    ]
    if correspondence_distance is not None:
        dist = np.asarray(correspondence_distance, dtype=np.float32)
        if dist.shape != (len(v),):
            raise InvalidMeshError(
                str(path), f"correspondence_distance: expected ({len(v)},), got {dist.shape}"
            )
        fields.append(("target_distance", "<f4"))
    vert = np.empty(len(v), dtype=fields)
    for k, name in enumerate("xyz"):
        vert[name] = v[:, k]
        vert[f"canonical_{name}"] = c[:, k]
    for k, name in enumerate(("red", "green", "blue", "alpha")):
        vert[name] = rgba[:, k]
    vert["label"] = lab
    vert["target_vertex"] = idx
    if correspondence_distance is not None:
        vert["target_distance"] = dist
    face = np.empty(len(f), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    face["n"] = 3
    face["v"] = f
    ply_type = {"<f4": "float", "u1": "uchar", "<i4": "int"}
    header = ["ply", "format binary_little_endian 1.0"]
    # A newline inside a comment would end the header line early and corrupt the file.
    header += [f"comment {' '.join(str(line).split())}" for line in comments]
    header.append(f"element vertex {len(v)}")
    header += [f"property {ply_type[t]} {name}" for name, t in fields]
    header += [f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    data = ("\n".join(header) + "\n").encode("ascii") + vert.tobytes() + face.tobytes()
    _atomic_write(path, data)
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
                    elements[-1]["props"].append(
                        (parts[4], "list", _PLY_TYPES[parts[2]], _PLY_TYPES[parts[3]])
                    )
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
    its stored dtype), "comments" (header comment lines), and when present "colors" (V, 4) uint8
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
    out: dict[str, Any] = {"comments": comments}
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
        out["colors"] = np.stack([props["red"], props["green"], props["blue"], alpha], axis=1).astype(
            np.uint8
        )
    if {"canonical_x", "canonical_y", "canonical_z"} <= props.keys():
        out["canonical"] = np.stack([props[f"canonical_{k}"] for k in "xyz"], axis=1)
    for key in ("label", "target_vertex"):
        if key in props:
            out[key] = props[key].astype(np.int64)
    if "target_distance" in props:
        out["target_distance"] = props["target_distance"]
    return out


# ---------------------------------------------------------------------------------------------------
# GLB

_GL_FLOAT, _GL_UNSIGNED_BYTE, _GL_UNSIGNED_INT = 5126, 5121, 5125
_GL_ARRAY_BUFFER, _GL_ELEMENT_ARRAY_BUFFER = 34962, 34963


def write_asset_glb(
    path: str | os.PathLike,
    vertices: np.ndarray,
    faces: np.ndarray,
    canonical: np.ndarray,
    labels: np.ndarray,
    correspondence_index: np.ndarray,
    metadata: Mapping[str, Any] | None = None,
    colors: np.ndarray | None = None,
    name: str = "asset",
) -> Path:
    """Write an annotated asset as GLB (glTF 2.0 binary, attributes in the module docstring).

    One mesh, one triangle primitive, vertices in the given order (no welding or reordering). Colours
    default to ``canonical_colors(canonical)``; ``metadata`` (plain JSON, e.g. template and target ids)
    goes into the mesh's "extras". Labels and target indices must be below 2^24 in magnitude (exact in
    float32). Returns the path.
    """
    path = Path(path)
    v, f, c, lab, idx = _check_asset(vertices, faces, canonical, labels, correspondence_index, str(path))
    for key, a in (("labels", lab), ("correspondence_index", idx)):
        if a.size and np.abs(a).max() >= _FLOAT32_EXACT_INT:
            raise InvalidMeshError(str(path), f"{key}: values of 2^24 or more are not exact in a GLB float")
    rgba = canonical_colors(c) if colors is None else np.asarray(colors, dtype=np.uint8)
    if rgba.shape != (len(v), 4):
        raise InvalidMeshError(str(path), f"colors: expected ({len(v)}, 4) uint8, got {rgba.shape}")
    pos = np.ascontiguousarray(v, dtype="<f4")
    blobs: list[tuple[np.ndarray, int, str, int, bool]] = [
        (pos, _GL_FLOAT, "VEC3", _GL_ARRAY_BUFFER, False),
        (np.ascontiguousarray(rgba), _GL_UNSIGNED_BYTE, "VEC4", _GL_ARRAY_BUFFER, True),
        (np.ascontiguousarray(c, dtype="<f4"), _GL_FLOAT, "VEC3", _GL_ARRAY_BUFFER, False),
        (lab.astype("<f4"), _GL_FLOAT, "SCALAR", _GL_ARRAY_BUFFER, False),
        (idx.astype("<f4"), _GL_FLOAT, "SCALAR", _GL_ARRAY_BUFFER, False),
        (
            np.ascontiguousarray(f.reshape(-1), dtype="<u4"),
            _GL_UNSIGNED_INT,
            "SCALAR",
            _GL_ELEMENT_ARRAY_BUFFER,
            False,
        ),
    ]
    buffer = bytearray()
    views, accessors = [], []
    for arr, ctype, atype, target, normalized in blobs:
        buffer += b"\0" * (-len(buffer) % 4)  # bufferViews of vertex attributes must be 4-byte aligned
        views.append({"buffer": 0, "byteOffset": len(buffer), "byteLength": arr.nbytes, "target": target})
        acc = {"bufferView": len(views) - 1, "componentType": ctype, "count": len(arr), "type": atype}
        if normalized:
            acc["normalized"] = True
        accessors.append(acc)
        buffer += arr.tobytes()
    accessors[-1]["count"] = int(f.size)
    # POSITION accessors must carry min and max (glTF 2.0, 3.6.2.4); computed on the stored float32.
    accessors[0]["min"] = pos.min(axis=0).tolist() if len(pos) else [0.0] * 3
    accessors[0]["max"] = pos.max(axis=0).tolist() if len(pos) else [0.0] * 3
    buffer += b"\0" * (-len(buffer) % 4)
    mesh: dict[str, Any] = {
        "name": name,
        "primitives": [
            {
                "attributes": {
                    "POSITION": 0,
                    "COLOR_0": 1,
                    "_CANONICAL": 2,
                    "_LABEL": 3,
                    "_TARGET_VERTEX": 4,
                },
                "indices": 5,
                "mode": 4,
            }
        ],
    }
    if metadata:
        mesh["extras"] = dict(metadata)
    gltf = {
        "asset": {"version": "2.0", "generator": "shapeflow-pipeline"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": name}],
        "meshes": [mesh],
        "accessors": accessors,
        "bufferViews": views,
        "buffers": [{"byteLength": len(buffer)}],
    }
    js = json.dumps(gltf, separators=(",", ":")).encode("utf-8")
    js += b" " * (-len(js) % 4)  # the JSON chunk is padded with spaces, the binary one with zeros
    total = 12 + 8 + len(js) + 8 + len(buffer)
    data = (
        struct.pack("<4sII", b"glTF", 2, total)
        + struct.pack("<I4s", len(js), b"JSON")
        + js
        + struct.pack("<I4s", len(buffer), b"BIN\0")
        + bytes(buffer)
    )
    _atomic_write(path, data)
    return path


def read_asset_glb(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Reopen an asset GLB with trimesh (an independent reader, as a user's tool would) -> "vertices"
    (V, 3) float32, "faces" (F, 3) int64, "colors" (V, 4) uint8, "canonical" (V, 3), "label" (V,) int64,
    "target_vertex" (V,) int64."""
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
        "target_vertex": np.rint(np.asarray(attrs["_TARGET_VERTEX"], dtype=np.float64).reshape(-1)).astype(
            np.int64
        ),
    }


# ---------------------------------------------------------------------------------------------------
# Self-intersection: a uniform-grid broad phase, then Moller's (1997) triangle-triangle test, vectorised.


def _orient2d(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    return (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (
        c[..., 0] - a[..., 0]
    )


def _snap(x: np.ndarray, eps: float | np.ndarray) -> np.ndarray:
    return np.where(np.abs(x) < eps, 0.0, x)


def _segments_meet_2d(p: np.ndarray, q: np.ndarray, r: np.ndarray, s: np.ndarray, eps2: float) -> np.ndarray:
    """Do 2-d segments pq and rs (P, 2 each) meet (touching included)?"""
    o1, o2 = _snap(_orient2d(p, q, r), eps2), _snap(_orient2d(p, q, s), eps2)
    o3, o4 = _snap(_orient2d(r, s, p), eps2), _snap(_orient2d(r, s, q), eps2)
    collinear = (o1 == 0) & (o2 == 0) & (o3 == 0) & (o4 == 0)
    # Collinear segments meet only if their extents overlap on both axes.
    box = np.all(
        np.maximum(np.minimum(p, q), np.minimum(r, s)) <= np.minimum(np.maximum(p, q), np.maximum(r, s)),
        axis=1,
    )
    return np.where(collinear, box, (o1 * o2 <= 0) & (o3 * o4 <= 0))


def _inside_2d(pt: np.ndarray, t: np.ndarray, eps2: float) -> np.ndarray:
    """Is the 2-d point pt (P, 2) in the triangle t (P, 3, 2) (boundary included)?"""
    o = np.stack([_snap(_orient2d(t[:, k], t[:, (k + 1) % 3], pt), eps2) for k in range(3)], axis=1)
    return np.all(o >= 0, axis=1) | np.all(o <= 0, axis=1)


def _coplanar_overlap(v2: np.ndarray, u2: np.ndarray, eps2: float) -> np.ndarray:
    """Do coplanar triangles overlap? v2, u2 (P, 3, 2): projected onto their common plane."""
    hit = np.zeros(len(v2), dtype=bool)
    for i in range(3):
        for j in range(3):
            hit |= _segments_meet_2d(v2[:, i], v2[:, (i + 1) % 3], u2[:, j], u2[:, (j + 1) % 3], eps2)
    # No edges cross: either one triangle lies inside the other, or they are apart.
    return hit | _inside_2d(v2[:, 0], u2, eps2) | _inside_2d(u2[:, 0], v2, eps2)


def _project_2d(points: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Drop the dominant axis of each normal (P, 3): points (P, K, 3) -> (P, K, 2), areas kept non-zero."""
    drop = np.argmax(np.abs(normal), axis=1)
    keep = np.stack([(drop + 1) % 3, (drop + 2) % 3], axis=1)
    return np.take_along_axis(points, keep[:, None, :], axis=2)


def _unit_normals(t: np.ndarray) -> np.ndarray:
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def segments_hit_triangles(p: np.ndarray, q: np.ndarray, tri: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Does segment pq meet triangle tri? p, q (P, 3), tri (P, 3, 3) with non-zero area -> (P,) bool.

    Touching counts; ``eps`` (a length) is the tolerance for lying on the plane or on an edge.
    """
    n = _unit_normals(tri)
    dp = _snap(np.einsum("pd,pd->p", p - tri[:, 0], n), eps)
    dq = _snap(np.einsum("pd,pd->p", q - tri[:, 0], n), eps)
    in_plane = (dp == 0) & (dq == 0)
    crossing = (dp * dq <= 0) & ~in_plane
    out = np.zeros(len(p), dtype=bool)
    if crossing.any():
        c = np.flatnonzero(crossing)
        x = p[c] + (dp[c] / (dp[c] - dq[c]))[:, None] * (q[c] - p[c])
        t = tri[c]
        # Signed distance of x from each edge line, inwards positive: inside when none is below -eps.
        side = np.stack(
            [
                np.einsum("pd,pd->p", np.cross(t[:, (k + 1) % 3] - t[:, k], x - t[:, k]), n[c])
                / np.linalg.norm(t[:, (k + 1) % 3] - t[:, k], axis=1)
                for k in range(3)
            ],
            axis=1,
        )
        out[c] = np.all(side >= -eps, axis=1)
    if in_plane.any():
        c = np.flatnonzero(in_plane)
        t2 = _project_2d(tri[c], n[c])
        seg = _project_2d(np.stack([p[c], q[c]], axis=1), n[c])
        hit = _inside_2d(seg[:, 0], t2, eps * eps)
        for k in range(3):
            hit |= _segments_meet_2d(seg[:, 0], seg[:, 1], t2[:, k], t2[:, (k + 1) % 3], eps * eps)
        out[c] = hit
    return out


def _interval(p: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where a triangle crosses the other's plane, as an interval on the planes' common line.

    p (P, 3): vertices projected on the line, d (P, 3): their signed distances to the other plane
    (not all zero, not all of one strict sign).
    """
    d0, d1, d2 = d[:, 0], d[:, 1], d[:, 2]
    # The vertex alone on its side of the plane (Moller's case analysis).
    lone = np.where(
        d0 * d1 > 0,
        2,
        np.where(d0 * d2 > 0, 1, np.where((d1 * d2 > 0) | (d0 != 0), 0, np.where(d1 != 0, 1, 2))),
    )
    rows = np.arange(len(p))
    a, b = (lone + 1) % 3, (lone + 2) % 3
    pl, dl = p[rows, lone], d[rows, lone]
    with np.errstate(divide="ignore", invalid="ignore"):
        ta = pl + (p[rows, a] - pl) * dl / (dl - d[rows, a])
        tb = pl + (p[rows, b] - pl) * dl / (dl - d[rows, b])
    return np.minimum(ta, tb), np.maximum(ta, tb)


def triangles_intersect(tri_a: np.ndarray, tri_b: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Exact-up-to-``eps`` triangle-triangle intersection (Moller 1997), vectorised over pairs.

    tri_a, tri_b (P, 3, 3) -> (P,) bool; touching counts as intersecting. ``eps`` is a length: vertices
    closer than it to the other triangle's plane count as on it. Triangles must have non-zero area.
    """
    V = np.asarray(tri_a, dtype=np.float64)
    U = np.asarray(tri_b, dtype=np.float64)
    n1, n2 = _unit_normals(V), _unit_normals(U)
    du = _snap(np.einsum("pkd,pd->pk", U - V[:, None, 0], n1), eps)
    dv = _snap(np.einsum("pkd,pd->pk", V - U[:, None, 0], n2), eps)
    apart = np.all(du > 0, 1) | np.all(du < 0, 1) | np.all(dv > 0, 1) | np.all(dv < 0, 1)
    coplanar = ~apart & (np.all(du == 0, 1) | np.all(dv == 0, 1))
    crossing = ~apart & ~coplanar
    out = np.zeros(len(V), dtype=bool)
    if crossing.any():
        c = np.flatnonzero(crossing)
        line = np.cross(n1[c], n2[c])
        # Projecting on the dominant axis of the line keeps the interval order and is cheaper.
        axis = np.argmax(np.abs(line), axis=1)
        pv = np.take_along_axis(V[c], axis[:, None, None], axis=2)[..., 0]
        pu = np.take_along_axis(U[c], axis[:, None, None], axis=2)[..., 0]
        lo_v, hi_v = _interval(pv, dv[c])
        lo_u, hi_u = _interval(pu, du[c])
        out[c] = np.maximum(lo_v, lo_u) <= np.minimum(hi_v, hi_u)
    if coplanar.any():
        c = np.flatnonzero(coplanar)
        out[c] = _coplanar_overlap(_project_2d(V[c], n1[c]), _project_2d(U[c], n1[c]), eps * eps)
    return out


def _adjacent_pairs_intersect(
    tri_a: np.ndarray, tri_b: np.ndarray, ids_a: np.ndarray, ids_b: np.ndarray, eps: float
) -> np.ndarray:
    """Do triangles that share one or two vertices (ids_a/ids_b (P, 3)) meet beyond what they share?

    One shared vertex s: T_a and T_b meet elsewhere iff the edge of one opposite s meets the other (their
    crossings of the planes' common line both start at s; the shorter one ends inside the other
    triangle). Two shared vertices: only a face folded flat onto its neighbour, i.e. coplanar with both
    free vertices on the same side of the shared edge. Three (duplicate faces) are not examined.
    """
    eq = ids_a[:, :, None] == ids_b[:, None, :]  # (P, 3 of a, 3 of b)
    n_shared = eq.sum(axis=(1, 2))
    out = np.zeros(len(tri_a), dtype=bool)
    rows = np.arange(len(tri_a))
    one = np.flatnonzero(n_shared == 1)
    if len(one):
        sa = np.argmax(eq[one].any(axis=2), axis=1)  # position of the shared vertex in a, and in b
        sb = np.argmax(eq[one].any(axis=1), axis=1)
        ta, tb = tri_a[one], tri_b[one]
        r = rows[: len(one)]
        out[one] = segments_hit_triangles(ta[r, (sa + 1) % 3], ta[r, (sa + 2) % 3], tb, eps) | (
            segments_hit_triangles(tb[r, (sb + 1) % 3], tb[r, (sb + 2) % 3], ta, eps)
        )
    two = np.flatnonzero(n_shared == 2)
    if len(two):
        fa = np.argmin(eq[two].any(axis=2), axis=1)  # the free vertex of a, and of b
        fb = np.argmin(eq[two].any(axis=1), axis=1)
        ta, tb = tri_a[two], tri_b[two]
        r = rows[: len(two)]
        c, d = ta[r, fa], tb[r, fb]
        p0, p1 = ta[r, (fa + 1) % 3], ta[r, (fa + 2) % 3]  # the shared edge
        n = _unit_normals(ta)
        flat = np.abs(np.einsum("pd,pd->p", d - p0, n)) < eps
        same_side = np.einsum("pd,pd->p", np.cross(p1 - p0, c - p0), np.cross(p1 - p0, d - p0)) > 0
        out[two] = flat & same_side
    return out


def self_intersecting_pairs(
    vertices: np.ndarray,
    faces: np.ndarray,
    vertex_ids: np.ndarray | None = None,
    skip_faces: np.ndarray | None = None,
    tol: float = 1e-10,
    pair_chunk: int = 1 << 19,
    stop_at_first: bool = False,
) -> np.ndarray:
    """Pairs of faces (K, 2) int64 (i < j, sorted) that intersect other than along what they share.

    Faces with no common vertex: any contact (Moller's test). Faces sharing a vertex: contact away from
    it (a fold around the vertex). Faces sharing an edge: one folded flat onto the other.
    vertices (V, 3), faces (F, 3). ``vertex_ids`` (V,) says which vertices are the same point for
    adjacency (default: the vertex index; give welded ids for a mesh stored with split vertices).
    Faces in the boolean mask ``skip_faces`` (e.g. zero-area ones, which have no plane) are ignored.
    ``tol`` x the bounding-box diagonal is the plane-distance tolerance. Broad phase: each triangle's
    bounding box goes into the cells of a uniform grid it overlaps (cell = median triangle extent);
    candidate pairs share a cell, and a pair is examined only in the cell holding the low corner of its
    boxes' intersection, so no pair is tested twice. Memory is bounded by ``pair_chunk`` candidates.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    ids = np.arange(len(v)) if vertex_ids is None else np.asarray(vertex_ids)
    active = np.ones(len(f), dtype=bool) if skip_faces is None else ~np.asarray(skip_faces, dtype=bool)
    face_ids = np.flatnonzero(active)
    empty = np.zeros((0, 2), dtype=np.int64)
    if len(face_ids) < 2:
        return empty
    tri = v[f[face_ids]]
    fv = ids[f[face_ids]]
    lo, hi = tri.min(axis=1), tri.max(axis=1)
    origin = lo.min(axis=0)
    diag = float(np.linalg.norm(hi.max(axis=0) - origin))
    if not diag > 0:
        return empty
    eps = tol * diag
    ext = (hi - lo).max(axis=1)
    h = max(float(np.median(ext)), diag * 1e-6)
    budget = 16 * len(tri) + 100_000
    while True:
        ilo = np.floor((lo - origin) / h).astype(np.int64)
        ihi = np.floor((hi - origin) / h).astype(np.int64)
        span = ihi - ilo + 1
        counts = span.prod(axis=1)
        # A few huge triangles can cover many cells; coarsen until the grid stays within budget.
        if counts.sum() <= budget:
            break
        h *= 2.0
    dims = ihi.max(axis=0) + 1
    total = int(counts.sum())
    rep = np.repeat(np.arange(len(tri)), counts)
    k = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    sx, sy = span[rep, 0], span[rep, 1]
    cell = ilo[rep] + np.stack([k % sx, (k // sx) % sy, k // (sx * sy)], axis=1)
    key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    order = np.argsort(key, kind="stable")
    key, rep = key[order], rep[order]
    pos = np.arange(total)
    n_after = np.searchsorted(key, key, side="right") - pos - 1  # later entries in the same cell
    cum = np.cumsum(n_after)
    found: list[np.ndarray] = []
    start = 0
    while start < total:
        # Take entries until their candidate pairs fill a chunk (at least one entry per chunk).
        base = cum[start - 1] if start else 0
        stop = max(int(np.searchsorted(cum, base + pair_chunk, side="right")), start + 1)
        cnt = n_after[start:stop]
        m = int(cnt.sum())
        if m:
            first = np.repeat(pos[start:stop], cnt)
            second = first + 1 + np.arange(m) - np.repeat(np.cumsum(cnt) - cnt, cnt)
            a, b = rep[first], rep[second]
            overlap = np.all((lo[a] <= hi[b]) & (lo[b] <= hi[a]), axis=1)
            low = np.maximum(ilo[a], ilo[b])
            owner = (low[:, 0] * dims[1] + low[:, 1]) * dims[2] + low[:, 2] == key[first]
            sel = overlap & owner
            a, b = a[sel], b[sel]
            if len(a):
                shared = np.any(fv[a][:, :, None] == fv[b][:, None, :], axis=(1, 2))
                hit = np.zeros(len(a), dtype=bool)
                hit[~shared] = triangles_intersect(tri[a[~shared]], tri[b[~shared]], eps)
                hit[shared] = _adjacent_pairs_intersect(
                    tri[a[shared]], tri[b[shared]], fv[a[shared]], fv[b[shared]], eps
                )
                if hit.any():
                    pa, pb = face_ids[a[hit]], face_ids[b[hit]]
                    found.append(np.stack([np.minimum(pa, pb), np.maximum(pa, pb)], axis=1))
                    if stop_at_first:
                        break
        start = stop
    if not found:
        return empty
    pairs = np.concatenate(found)
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]


# ---------------------------------------------------------------------------------------------------
# Quality of one asset


def _face_geometry(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    return area, cross


def _best_rotation(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The proper rotation R (3, 3) minimising sum ||R (src - mean) - (dst - mean)||^2 (Kabsch)."""
    a = src - src.mean(axis=0)
    b = dst - dst.mean(axis=0)
    u, _, wt = np.linalg.svd(a.T @ b)
    d = np.sign(np.linalg.det(wt.T @ u.T)) or 1.0
    return wt.T @ np.diag([1.0, 1.0, d]) @ u.T


def weld_ids(vertices: np.ndarray) -> np.ndarray:
    """Ids (V,) that are equal exactly for vertices at identical positions (for adjacency tests on
    meshes stored with split vertices)."""
    _, inverse = np.unique(np.asarray(vertices), axis=0, return_inverse=True)
    return inverse.reshape(-1)


def asset_quality(
    vertices: np.ndarray,
    faces: np.ndarray,
    rest_vertices: np.ndarray,
    target_points: np.ndarray,
    target_normals: np.ndarray | None = None,
    *,
    n_samples: int = 30_000,
    seed: int = 0,
    area_eps: float = 1e-6,
    check_rest: bool = False,
    name: str = "asset",
) -> dict[str, Any]:
    """Quality of a deformed mesh (vertices (V, 3), faces (F, 3); rest_vertices (V, 3): the template
    before deformation) against its target's surface samples (M, 3) (and normals (M, 3)).

    Returns (plain Python types):
    - chamfer_l1: OccNet Chamfer-L1 (``pipeline.metrics.chamfer_l1``) of ``n_samples`` area-uniform
      samples of the deformed mesh (seeded) against target_points; normal_consistency when normals given.
    - volume, rest_volume, volume_ratio: signed enclosed volumes (divergence theorem) and deformed/rest
      (NaN when the rest volume is ~0, i.e. an open or flat template).
    - collapsed_faces: faces whose area fell below ``area_eps`` x the mean rest face area;
      flipped_faces: faces (not collapsed) whose normal points against the rest normal after removing
      the best global rotation (a fold, not a rigid motion); degenerate_faces: faces either collapsed
      or flipped (a face can be both only in the count of collapsed ones: collapsed faces have no normal).
    - self_intersecting_pairs, self_intersects: pairs of intersecting triangles sharing no vertex
      (adjacency from welded REST positions; collapsed faces skipped); with ``check_rest`` also
      rest_self_intersects, to tell intersections the deformation made from the template's own.
    - n_vertices, n_faces.
    Raises InvalidMeshError naming ``name`` for non-finite or mismatched input.
    """
    v = np.asarray(vertices, dtype=np.float64)
    r = np.asarray(rest_vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or r.shape != v.shape:
        raise InvalidMeshError(
            name, f"deformed vertices {v.shape} and rest vertices {r.shape} must be (V, 3)"
        )
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or f.min() < 0 or f.max() >= len(v):
        raise InvalidMeshError(name, f"faces must be (F, 3) indices into {len(v)} vertices, got {f.shape}")
    if not (np.isfinite(v).all() and np.isfinite(r).all()):
        raise InvalidMeshError(name, "non-finite vertex coordinates (did the deformation diverge?)")
    samples, sample_normals = sample_surface(v, f, n_samples, seed, source=name)
    out: dict[str, Any] = {"chamfer_l1": chamfer_l1(samples, target_points)["chamfer_l1"]}
    if target_normals is not None:
        out["normal_consistency"] = normal_consistency(samples, sample_normals, target_points, target_normals)
    vol, rest_vol = float(enclosed_volume(v, f)), float(enclosed_volume(r, f))
    rest_area, rest_cross = _face_geometry(r, f)
    area, cross = _face_geometry(v, f)
    collapsed = area < area_eps * rest_area.mean()
    rot = _best_rotation(r, v)
    flipped = ~collapsed & (np.einsum("ij,ij->i", cross, rest_cross @ rot.T) < 0)
    scale = float(np.abs(r).max()) or 1.0
    out.update(
        {
            "volume": vol,
            "rest_volume": rest_vol,
            # |rest volume| below 1e-12 x scale^3: nothing enclosed, the ratio would mean nothing.
            "volume_ratio": vol / rest_vol if abs(rest_vol) > 1e-12 * scale**3 else math.nan,
            "collapsed_faces": int(collapsed.sum()),
            "flipped_faces": int(flipped.sum()),
            "degenerate_faces": int((collapsed | flipped).sum()),
        }
    )
    welded = weld_ids(r)
    pairs = self_intersecting_pairs(v, f, vertex_ids=welded, skip_faces=collapsed)
    out["self_intersecting_pairs"] = int(len(pairs))
    out["self_intersects"] = bool(len(pairs))
    if check_rest:
        rest_collapsed = rest_area <= 0
        out["rest_self_intersects"] = bool(
            len(
                self_intersecting_pairs(
                    r, f, vertex_ids=welded, skip_faces=rest_collapsed, stop_at_first=True
                )
            )
        )
    out["n_vertices"] = int(len(v))
    out["n_faces"] = int(len(f))
    return out


# ---------------------------------------------------------------------------------------------------
# Library index

LIBRARY_COLUMNS = {
    "asset_id": str,
    "template": str,
    "target": str,
    "chamfer_l1": float,
    "volume_ratio": float,
    "degenerate_faces": int,
    "self_intersects": bool,
    "n_vertices": int,
    "file_ply": str,
    "file_glb": str,
}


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
    keys of the rows. Returns the files written."""
    path = Path(path)
    rows = [{k: _plain(v) for k, v in row.items()} for row in rows]
    cols = _columns(rows)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n", extrasaction="raise")
    writer.writeheader()
    for row in rows:
        writer.writerow({c: row.get(c, "") for c in cols})
    csv_path = path if path.suffix == ".csv" else path.with_suffix(".csv")
    _atomic_write(csv_path, buf.getvalue().encode("utf-8"))
    written = [csv_path]
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return written
    arrow_types = {str: pa.string(), float: pa.float64(), int: pa.int64(), bool: pa.bool_()}
    fields = [pa.field(c, arrow_types[LIBRARY_COLUMNS[c]]) for c in LIBRARY_COLUMNS]
    data = {c: [row.get(c) for row in rows] for c in cols}
    table = pa.table(
        {c: pa.array(data[c], type=f.type) for c, f in zip(LIBRARY_COLUMNS, fields, strict=True)}
    )
    for c in cols[len(LIBRARY_COLUMNS) :]:
        table = table.append_column(c, pa.array(data[c]))
    pq_path = csv_path.with_suffix(".parquet")
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    _atomic_write(pq_path, sink.getvalue().to_pybytes())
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


def read_library_index(path: str | os.PathLike) -> list[dict[str, Any]]:
    """Read a library index written by ``write_library_index`` (CSV, or Parquet by suffix) -> one dict
    per asset, values typed as LIBRARY_COLUMNS says (extra CSV columns as int, float, bool or str)."""
    path = Path(path)
    if path.suffix == ".parquet":
        import pyarrow.parquet as pq

        return pq.read_table(path).to_pylist()
    with open(path, newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        missing = [c for c in LIBRARY_COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{path}: not a library index, missing columns {missing}")
        return [{k: _parse_cell(v, LIBRARY_COLUMNS.get(k)) for k, v in row.items()} for row in reader]
