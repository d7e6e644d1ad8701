"""Procedural shapes: parametric chairs and tables, in the spirit of CAD model families, and the family of
articulated figures (`pipeline.shapes.figure_family`: one connectivity, known dense correspondence).

Each shape is a set of labelled solid parts (boxes, cylinders) placed by continuous parameters
(proportions, tilt, thickness) and discrete ones (leg style, back style, arms, stretchers) drawn
from ``np.random.default_rng([seed, index, family code])``. The parts overlap where they meet
and are unioned by manifold3d into ONE closed, consistently wound 2-manifold; manifold3d keeps
for every output triangle the id of the part it came from, which gives the part label.

Axes: y is up, the floor is y = 0, a chair faces +z (its back is at -z); units are metres.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import manifold3d as m3
import numpy as np

from pipeline.errors import CatalogError
from pipeline.mesh_io import RawShape
from pipeline.shapes.figure import PART_NAMES

__all__ = ["FAMILIES", "LABEL_NAMES", "GENERATOR_VERSION", "generate_shape", "generator_version", "label_id"]

# Bump whenever the output for some (family, index, seed) changes: it is part of cache keys.
GENERATOR_VERSION = "2"
FIGURE_VERSION = "1"  # the figure family's own (pipeline.shapes.figure_family)

LABEL_NAMES: dict[str, list[str]] = {
    "chair": ["seat", "back", "leg", "arm"],
    "table": ["top", "leg", "support"],
    "figure": list(PART_NAMES),
}

# Segments around a cylinder: legs and columns, and the larger round parts.
_SEG_SMALL = 16
_SEG_LARGE = 24
# Parts reach this far into the part they attach to, so that the union has no coplanar contact.
_EMBED = 0.012
# Target edge length of the final mesh: splits the long faces of boxes and cylinders so that
# simplification, label transfer and deformation have vertices to work with.
_REFINE_LENGTH = 0.06


def label_id(family: str, name: str) -> int:
    """Integer id of a part label of a family (its position in LABEL_NAMES[family])."""
    return LABEL_NAMES[family].index(name)


@dataclass
class _Part:
    solid: m3.Manifold
    label: str


def _box(size, center, rot_x_deg: float = 0.0, pivot=None, rot_y_deg: float = 0.0) -> m3.Manifold:
    """Axis-aligned box of ``size`` centred at ``center``, optionally rotated about the x axis
    through ``pivot`` (for tilted backs) or about the y axis through the origin (star bases)."""
    solid = m3.Manifold.cube(list(map(float, size)), True).translate(list(map(float, center)))
    if rot_x_deg:
        p = np.asarray(pivot, dtype=float)
        solid = solid.translate(list(-p)).rotate([float(rot_x_deg), 0.0, 0.0]).translate(list(p))
    if rot_y_deg:
        solid = solid.rotate([0.0, float(rot_y_deg), 0.0])
    return solid


def _ycylinder(radius: float, y0: float, y1: float, x: float = 0.0, z: float = 0.0, segments=_SEG_SMALL):
    """Vertical cylinder from height y0 to y1 with its axis at (x, z)."""
    # rotate([-90, 0, 0]) sends +z to +y.
    return (
        m3.Manifold.cylinder(float(y1 - y0), float(radius), -1.0, segments)
        .rotate([-90.0, 0.0, 0.0])
        .translate([float(x), float(y0), float(z)])
    )


def _vertical_member(style: str, thickness: float, y0: float, y1: float, x: float, z: float):
    if style == "round":
        return _ycylinder(thickness / 2, y0, y1, x, z)
    return _box([thickness, y1 - y0, thickness], [x, (y0 + y1) / 2, z])


def _rails(xs: float, zs: float, height: float, thickness: float, label: str) -> list[_Part]:
    """Left and right rails between the legs, then one cross rail: two loops through the seat or top."""
    rails = [_Part(_box([thickness, thickness, 2 * zs], [sx * xs, height, 0]), label) for sx in (-1, 1)]
    return rails + [_Part(_box([2 * xs, thickness, thickness], [0, height + 0.5 * thickness, 0]), label)]


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


# --------------------------------------------------------------------------------------------
# Chairs
# --------------------------------------------------------------------------------------------


def _chair(rng: np.random.Generator) -> tuple[list[_Part], dict]:
    p: dict = {}
    p["seat_width"] = w = _u(rng, 0.40, 0.58)
    p["seat_depth"] = d = _u(rng, 0.38, 0.52)
    p["seat_thickness"] = t = _u(rng, 0.03, 0.07)
    p["seat_height"] = h = _u(rng, 0.40, 0.50)  # top of the seat
    p["leg_style"] = str(rng.choice(["four", "pedestal"]))
    p["back_style"] = str(rng.choice(["solid", "slatted"]))
    p["has_arms"] = bool(rng.random() < 0.35)
    p["back_height"] = _u(rng, 0.32, 0.52)  # above the seat top
    p["back_tilt_deg"] = tilt = _u(rng, 0.0, 15.0)
    p["back_thickness"] = bt = _u(rng, 0.025, 0.05)
    parts: list[_Part] = [_Part(_box([w, t, d], [0, h - t / 2, 0]), "seat")]
    parts += _chair_legs(rng, p, h - t)
    # Back, built upright with its foot sunk into the seat, then tilted about the seat's rear edge.
    z_back = -d / 2 + bt / 2 + 0.004
    pivot = [0.0, h, z_back]
    for solid in _chair_back(rng, p, z_back):
        solid = solid.translate([-c for c in pivot]).rotate([-tilt, 0.0, 0.0]).translate(pivot)
        parts.append(_Part(solid, "back"))
    if p["has_arms"]:
        parts += _chair_arms(rng, p, z_back)
    return parts, p


def _chair_legs(rng: np.random.Generator, p: dict, seat_bottom: float) -> list[_Part]:
    """Four legs (square or round, maybe with stretchers), or a pedestal: a column on a star base."""
    w, d = p["seat_width"], p["seat_depth"]
    parts: list[_Part] = []
    if p["leg_style"] == "four":
        p["leg_profile"] = prof = str(rng.choice(["square", "round"]))
        p["leg_thickness"] = lt = _u(rng, 0.03, 0.055)
        p["leg_inset"] = inset = _u(rng, 0.015, 0.05)
        p["stretchers"] = bool(rng.random() < 0.4)
        xs = w / 2 - inset - lt / 2
        zs = d / 2 - inset - lt / 2
        for sx in (-1, 1):
            for sz in (-1, 1):
                leg = _vertical_member(prof, lt, 0.0, seat_bottom + _EMBED, sx * xs, sz * zs)
                parts.append(_Part(leg, "leg"))
        if p["stretchers"]:
            p["stretcher_height"] = sh = _u(rng, 0.10, 0.22)
            parts += _rails(xs, zs, sh, 0.6 * lt, "leg")
    else:
        p["column_radius"] = cr = _u(rng, 0.025, 0.045)
        p["base_arms"] = n_arms = int(rng.choice([4, 5]))
        p["base_radius"] = br = _u(rng, 0.22, 0.32)
        p["base_height"] = bht = _u(rng, 0.03, 0.05)
        arm_w = _u(rng, 0.035, 0.055)
        p["base_arm_width"] = arm_w
        parts.append(_Part(_ycylinder(cr, bht / 2, seat_bottom + _EMBED), "leg"))
        hub = _ycylinder(cr * 1.6, 0.0, bht * 1.4, segments=_SEG_SMALL)
        parts.append(_Part(hub, "leg"))
        offset = _u(rng, 0.0, 360.0 / n_arms)
        for k in range(n_arms):
            arm = _box([arm_w, bht, br], [0, bht / 2, br / 2], rot_y_deg=offset + k * 360.0 / n_arms)
            parts.append(_Part(arm, "leg"))
        # A mounting plate under the seat.
        parts.append(_Part(_box([0.6 * w, 0.02, 0.6 * d], [0, seat_bottom - 0.01 + _EMBED / 2, 0]), "leg"))

    return parts


def _chair_back(rng: np.random.Generator, p: dict, z_back: float) -> list[m3.Manifold]:
    """The back upright (before its tilt): one solid panel, or posts, a top rail and slats."""
    w, h, bh, bt = p["seat_width"], p["seat_height"], p["back_height"], p["back_thickness"]
    y_foot = h - p["seat_thickness"] + 0.006
    back_parts: list[m3.Manifold] = []
    if p["back_style"] == "solid":
        p["back_width"] = bw = w * _u(rng, 0.8, 0.98)
        back_parts.append(_box([bw, h + bh - y_foot, bt], [0, (y_foot + h + bh) / 2, z_back]))
    else:
        p["back_width"] = bw = w - 0.008
        p["post_width"] = pw = _u(rng, 0.03, 0.05)
        p["rail_height"] = rh = _u(rng, 0.05, 0.10)
        p["slat_direction"] = sd = str(rng.choice(["vertical", "horizontal"]))
        p["slat_count"] = ns = int(rng.integers(1, 5))
        top = h + bh
        for sx in (-1, 1):
            back_parts.append(_box([pw, top - y_foot, bt], [sx * (bw / 2 - pw / 2), (y_foot + top) / 2, z_back]))
        back_parts.append(_box([bw, rh, bt], [0, top - rh / 2, z_back]))
        inner_w = bw - 2 * pw
        inner_h = bh - rh
        sw = _u(rng, 0.02, 0.04)
        p["slat_width"] = sw
        slat_t = 0.7 * bt
        if sd == "vertical":
            # Slats from the seat to the rail, spread evenly between the posts.
            for k in range(ns):
                x = -inner_w / 2 + (k + 1) * inner_w / (ns + 1)
                y0, y1 = h - _EMBED, top - rh + _EMBED
                back_parts.append(_box([sw, y1 - y0, slat_t], [x, (y0 + y1) / 2, z_back]))
        else:
            for k in range(ns):
                y = h + (k + 1) * inner_h / (ns + 1)
                back_parts.append(_box([inner_w + 2 * _EMBED, sw, slat_t], [0, y, z_back]))
    return back_parts


def _chair_arms(rng: np.random.Generator, p: dict, z_back: float) -> list[_Part]:
    """A rest from a front post into the back, on each side: one more loop per arm."""
    w, d, h, bw, tilt = p["seat_width"], p["seat_depth"], p["seat_height"], p["back_width"], p["back_tilt_deg"]
    parts: list[_Part] = []
    p["arm_height"] = ah = _u(rng, 0.17, 0.25)  # above the seat top
    p["arm_width"] = aw = _u(rng, 0.035, 0.06)
    at = 0.03
    # Where the (tilted) back's mid-plane is at the arm's height.
    z_rear = z_back - ah * math.tan(math.radians(tilt))
    z_front = d / 2 - _u(rng, 0.0, 0.04)
    # Over the seat's edge, but reaching at least 12 mm into a (narrower) solid back.
    x_arm = min(w / 2 - aw / 2 - 0.006, bw / 2 + aw / 2 - 0.012)
    for sx in (-1, 1):
        rest = _box([aw, at, z_front - z_rear], [sx * x_arm, h + ah, (z_front + z_rear) / 2])
        post = _box([0.7 * aw, ah + _EMBED, 0.7 * aw], [sx * x_arm, h + ah / 2 - _EMBED / 2, z_front - 0.6 * aw])
        parts.append(_Part(rest, "arm"))
        parts.append(_Part(post, "arm"))
    return parts


# --------------------------------------------------------------------------------------------
# Tables
# --------------------------------------------------------------------------------------------


def _table(rng: np.random.Generator) -> tuple[list[_Part], dict]:
    p: dict = {}
    p["top_shape"] = shape = str(rng.choice(["rect", "round"]))
    p["height"] = h = _u(rng, 0.65, 0.78)
    p["top_thickness"] = tt = _u(rng, 0.025, 0.06)
    p["leg_style"] = str(rng.choice(["four", "pedestal"]))
    if shape == "rect":
        p["length"] = length = _u(rng, 0.8, 1.6)
        p["width"] = width = _u(rng, 0.5, 0.9)
        top = _box([length, tt, width], [0, h - tt / 2, 0])
        half_x, half_z = length / 2, width / 2
    else:
        p["radius"] = r = _u(rng, 0.35, 0.6)
        top = _ycylinder(r, h - tt, h, segments=_SEG_LARGE * 2)
        half_x = half_z = r / math.sqrt(2)
    parts = [_Part(top, "top")]
    under = h - tt

    if p["leg_style"] == "four":
        p["leg_profile"] = prof = str(rng.choice(["square", "round"]))
        p["leg_thickness"] = lt = _u(rng, 0.035, 0.07)
        p["leg_inset"] = inset = _u(rng, 0.02, 0.08)
        xs, zs = half_x - inset - lt / 2, half_z - inset - lt / 2
        for sx in (-1, 1):
            for sz in (-1, 1):
                parts.append(_Part(_vertical_member(prof, lt, 0.0, under + _EMBED, sx * xs, sz * zs), "leg"))
        p["support"] = sup = str(rng.choice(["none", "apron", "shelf", "stretchers"], p=[0.3, 0.25, 0.2, 0.25]))
        if sup == "apron":
            # Boards under the top between the legs, fused to the top (no loop).
            ah = _u(rng, 0.06, 0.12)
            at = 0.6 * lt
            y = under - ah / 2 + _EMBED / 2
            for sz in (-1, 1):
                parts.append(_Part(_box([2 * xs, ah + _EMBED, at], [0, y, sz * zs]), "support"))
            for sx in (-1, 1):
                parts.append(_Part(_box([at, ah + _EMBED, 2 * zs], [sx * xs, y, 0]), "support"))
        elif sup == "shelf":
            p["shelf_height"] = sh = _u(rng, 0.12, 0.3)
            parts.append(_Part(_box([2 * xs + lt * 0.5, 0.025, 2 * zs + lt * 0.5], [0, sh, 0]), "support"))
        elif sup == "stretchers":
            p["stretcher_height"] = sh = _u(rng, 0.1, 0.25)
            parts += _rails(xs, zs, sh, 0.5 * lt, "support")
    else:
        p["column_radius"] = cr = _u(rng, 0.04, 0.08)
        p["base_style"] = base = str(rng.choice(["disk", "cross"]))
        p["base_size"] = bs = _u(rng, 0.22, 0.35)
        bh = _u(rng, 0.025, 0.05)
        p["base_height"] = bh
        parts.append(_Part(_ycylinder(cr, bh / 2, under + _EMBED), "leg"))
        if base == "disk":
            parts.append(_Part(_ycylinder(bs, 0.0, bh, segments=_SEG_LARGE * 2), "leg"))
        else:
            fw = _u(rng, 0.05, 0.08)
            for k in range(2):
                parts.append(_Part(_box([2 * bs, bh, fw], [0, bh / 2, 0], rot_y_deg=45.0 + 90.0 * k), "leg"))
        # A cap under the top spreads the column.
        parts.append(_Part(_ycylinder(cr * 2.2, under - 0.02, under + _EMBED), "leg"))
    return parts, p


# --------------------------------------------------------------------------------------------
# Public surface
# --------------------------------------------------------------------------------------------

_FAMILY_CODES = {"chair": 1, "table": 2}

FAMILIES: dict[str, Callable[[np.random.Generator], tuple[list[_Part], dict]]] = {
    "chair": _chair,
    "table": _table,
}


def _union_with_labels(parts: list[_Part], family: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    originals = [part.solid.as_original() for part in parts]
    id_to_label = {
        solid.original_id(): label_id(family, part.label) for solid, part in zip(originals, parts, strict=True)
    }
    union = m3.Manifold.batch_boolean(originals, m3.OpType.Add)
    if union.status() != m3.Error.NoError:
        raise RuntimeError(f"manifold3d union failed: {union.status()}")
    union = union.refine_to_length(_REFINE_LENGTH)
    mesh = union.to_mesh()
    n_tri = len(mesh.tri_verts)
    labels = np.full(n_tri, -1, dtype=np.int32)
    run_index = np.asarray(mesh.run_index, dtype=np.int64) // 3
    for r, orig in enumerate(np.asarray(mesh.run_original_id)):
        labels[run_index[r] : run_index[r + 1]] = id_to_label[int(orig)]
    vertices = np.asarray(mesh.vert_properties[:, :3], dtype=np.float64)
    faces = np.asarray(mesh.tri_verts, dtype=np.int64)
    return vertices, faces, labels, int(union.genus())


def generator_version(family: str) -> str:
    """The version of a family's generator (part of its shapes' cache keys)."""
    return FIGURE_VERSION if family == "figure" else GENERATOR_VERSION


def generate_shape(family: str, index: int, seed: int = 0) -> RawShape:
    """Shape number ``index`` of a procedural family, deterministic in (family, index, seed).

    Returns a RawShape whose mesh is one closed manifold with a part label (ids into
    LABEL_NAMES[family]) on every face and the generating parameters in ``metadata``. The members of the
    `figure` family share one connectivity (vertex v of one is vertex v of every other).
    """
    if family not in LABEL_NAMES:
        raise CatalogError(f"unknown procedural family {family!r}; valid families: {sorted(LABEL_NAMES)}")
    if int(index) < 0 or int(seed) < 0:
        raise CatalogError(f"procedural {family}: index and seed must be >= 0 (got {index}, {seed})")
    metadata = {
        "family": family,
        "index": int(index),
        "seed": int(seed),
        "generator_version": generator_version(family),
        "label_names": list(LABEL_NAMES[family]),
    }
    if family == "figure":
        from pipeline.shapes.figure_family import figure_member

        member = figure_member(index, seed)
        metadata |= {"genus": 0, "n_parts": len(PART_NAMES), "params": member.params}
        vertices, faces, labels = member.vertices, member.faces, member.face_labels
        return RawShape(f"procedural:figure/{int(index)}?seed={int(seed)}", vertices, faces, labels, metadata)
    rng = np.random.default_rng([int(seed), int(index), _FAMILY_CODES[family]])
    parts, params = FAMILIES[family](rng)
    vertices, faces, labels, genus = _union_with_labels(parts, family)
    metadata |= {
        "genus": genus,
        "n_parts": len(parts),
        "params": {k: (round(v, 6) if isinstance(v, float) else v) for k, v in params.items()},
    }
    return RawShape(
        source=f"procedural:{family}/{int(index)}?seed={int(seed)}",
        vertices=vertices,
        faces=faces,
        face_labels=labels,
        metadata=metadata,
    )
