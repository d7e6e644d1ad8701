"""A procedural family of articulated figures with known dense correspondence (catalog `demo_figures`).

Every member is the ONE rest mesh of `pipeline.shapes.figure` (one connectivity: vertex v of one figure is
vertex v of every other), given its own body proportions and pose, and on some members a turn about the
vertical: what real collections of posed, registered scans look like.

- Proportions: each bone is stretched along its axis (length) and across it (girth) about its joint, and
  its children are carried to the new joint positions; the stretch goes through the skinning weights, so
  the surface stays smooth across joints (`reshape_figure`). Left and right get the same factors.
- Pose: random joint rotations in natural ranges (arms from down to raised, forward swings, bent elbows,
  steps, bent knees, a nod and a turn of the head), each side drawn on its own (`random_pose`).
- A turn about the vertical (y) on a share of the members, by any angle, and an overall size.

Labels are the 14 body parts of `figure.PART_NAMES` (per vertex; per face by the majority of its vertices).
Deterministic in (index, seed).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.shapes.figure import PART_NAMES, Figure, Skeleton, _elbow_axis, make_figure, pose_figure

__all__ = ["FAMILY_FACES", "PART_NAMES", "FigureMember", "figure_member", "random_pose", "reshape_figure"]

#: Faces of the family's rest mesh (about half as many vertices).
FAMILY_FACES = 6000
#: Share of the members turned about the vertical, by an angle drawn uniformly in [-180, 180) degrees.
TURNED_SHARE = 0.25
_LENGTH_RANGE = (0.85, 1.15)
_GIRTH_RANGE = (0.8, 1.25)
_SIZE_RANGE = (0.9, 1.1)


def _bone_directions(skeleton: Skeleton) -> np.ndarray:
    """Unit axis of every bone in the rest pose: towards its first child's joint, else its parent's axis."""
    heads, parents = skeleton.heads, skeleton.parents
    out = np.zeros((len(heads), 3))
    for b in range(len(heads)):
        children = [c for c, p in enumerate(parents) if p == b]
        d = heads[children[0]] - heads[b] if children else heads[b] - heads[parents[b]]
        out[b] = d / np.linalg.norm(d)
    return out


def reshape_figure(figure: Figure, lengths: Mapping[str, float], girths: Mapping[str, float]) -> Figure:
    """The figure with other proportions: bone b stretched by lengths[b] along its axis and girths[b]
    across it, about its joint (missing bones: 1); children follow to the moved joints. Same faces,
    weights and labels; the skeleton's joints move with the body, so the result can be posed."""
    sk = figure.skeleton
    dirs = _bone_directions(sk)
    n = len(sk.bones)
    stretch = np.empty((n, 3, 3))
    new_heads = np.empty((n, 3))
    for b, bone in enumerate(sk.bones):
        length, girth = float(lengths.get(bone, 1.0)), float(girths.get(bone, 1.0))
        stretch[b] = girth * np.eye(3) + (length - girth) * np.outer(dirs[b], dirs[b])
        p = sk.parents[b]
        # the joint is carried by the parent's stretch (parents come first)
        new_heads[b] = sk.heads[b] if p < 0 else stretch[p] @ (sk.heads[b] - sk.heads[p]) + new_heads[p]
    trans = new_heads - np.einsum("bij,bj->bi", stretch, sk.heads)
    m = np.einsum("vb,bij->vij", figure.weights, stretch)
    vertices = np.einsum("vij,vj->vi", m, figure.rest_vertices) + figure.weights @ trans
    skeleton = Skeleton(sk.bones, sk.joints, sk.parents, new_heads)
    return Figure(vertices, figure.faces, skeleton, figure.weights, figure.labels, figure.parts)


def _deg(rng: np.random.Generator, lo: float, hi: float) -> float:
    return math.radians(float(rng.uniform(lo, hi)))


def random_pose(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Joint rotations (rotation vectors, radians) in natural ranges; each side drawn on its own."""
    pose: dict[str, np.ndarray] = {"neck": np.array([_deg(rng, -15, 20), _deg(rng, -30, 30), 0.0])}
    for side, s in (("l", 1.0), ("r", -1.0)):
        # arm: from down along the body (-50) to raised above the shoulder (+55), swung forward up to 40
        raise_, swing = _deg(rng, -50, 55), _deg(rng, -15, 40)
        pose[f"shoulder_{side}"] = np.array([0.0, -s * swing, s * raise_])
        pose[f"elbow_{side}"] = _deg(rng, 0, 100) * _elbow_axis(side)
        # leg: a step forward (-45) or back (+25), spread outwards up to 20, knee bent up to 80
        pose[f"hip_{side}"] = np.array([_deg(rng, -45, 25), 0.0, s * _deg(rng, -5, 20)])
        pose[f"knee_{side}"] = np.array([_deg(rng, 0, 80), 0.0, 0.0])
    return pose


class FigureMember:
    """One member: vertices (V, 3), the shared faces (F, 3), per-vertex part labels (V,), its parameters."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, parts: np.ndarray, params: dict) -> None:
        self.vertices, self.faces, self.parts, self.params = vertices, faces, parts, params

    @property
    def face_labels(self) -> np.ndarray:
        """Each face's part: the one most of its vertices belong to (all three differ: its first vertex's)."""
        a, b, c = (self.parts[self.faces[:, k]] for k in range(3))
        return np.where(b == c, b, a).astype(np.int32)


def figure_member(index: int, seed: int = 0) -> FigureMember:
    """Member `index` of the family (see the module doc), deterministic in (index, seed)."""
    rest = make_figure(FAMILY_FACES)
    rng = np.random.default_rng([int(seed), int(index), 0xF16])
    sides = {"upper_arm", "forearm", "thigh", "shin"}
    lengths, girths = {}, {}
    for bone in rest.skeleton.bones:
        kind = bone.rsplit("_", 1)[0] if bone.rsplit("_", 1)[0] in sides else bone
        if kind not in lengths:
            lengths[kind] = float(rng.uniform(*_LENGTH_RANGE))
            girths[kind] = float(rng.uniform(*_GIRTH_RANGE))
    per_bone = {b: b.rsplit("_", 1)[0] if b.rsplit("_", 1)[0] in sides else b for b in rest.skeleton.bones}
    shaped = reshape_figure(
        rest, {b: lengths[k] for b, k in per_bone.items()}, {b: girths[k] for b, k in per_bone.items()}
    )
    pose = random_pose(rng)
    size = float(rng.uniform(*_SIZE_RANGE))
    turn = float(rng.uniform(-180.0, 180.0)) if rng.uniform() < TURNED_SHARE else 0.0
    offset = rng.uniform(-0.2, 0.2, size=3)
    vertices = pose_figure(shaped, pose) * size
    vertices = vertices @ Rotation.from_euler("y", turn, degrees=True).as_matrix().T + offset
    params = {
        "lengths": {k: round(v, 4) for k, v in lengths.items()},
        "girths": {k: round(v, 4) for k, v in girths.items()},
        "pose_deg": {j: [round(math.degrees(x), 2) for x in r] for j, r in pose.items()},
        "size": round(size, 4),
        "turn_deg": round(turn, 3),
        "offset": [round(float(x), 4) for x in offset],
    }
    return FigureMember(vertices, np.array(rest.faces), np.array(rest.parts), params)
