"""The built-in articulated figure for the pose-interpolation experiment (the paper's human animation).

A humanoid (torso, head, two arms, two legs) made as one smooth watertight surface: the zero level set
of a smooth union of capsule distance functions, meshed by manifold3d's marching tetrahedra (manifold
by construction). It is posed by linear-blend skinning over a small skeleton (neck, shoulders, elbows,
hips, knees), so every pose shares the rest mesh's faces exactly: dense correspondence is known.

Axes: y up, x to the figure's left (the paper's symmetry plane is yz), z forward. A pose maps joint
names to rotation vectors (axis x angle, radians) about the joint, in the rest-pose axes, composed
down the chain (a child turns with its parent).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from pipeline.errors import InvalidMeshError
from pipeline.readers import read_mesh

# Bones, parents first: (bone, joint at its head that a pose rotates, parent bone).
_BONES = (
    ("torso", "root", None),
    ("head", "neck", "torso"),
    ("upper_arm_l", "shoulder_l", "torso"),
    ("forearm_l", "elbow_l", "upper_arm_l"),
    ("upper_arm_r", "shoulder_r", "torso"),
    ("forearm_r", "elbow_r", "upper_arm_r"),
    ("thigh_l", "hip_l", "torso"),
    ("shin_l", "knee_l", "thigh_l"),
    ("thigh_r", "hip_r", "torso"),
    ("shin_r", "knee_r", "thigh_r"),
)
JOINTS = tuple(j for _, j, _ in _BONES)
# Body parts (per-vertex labels): the bones, with the hands and feet apart from the forearms and shins.
PART_NAMES = (
    "torso",
    "head",
    "upper_arm_l",
    "forearm_l",
    "hand_l",
    "upper_arm_r",
    "forearm_r",
    "hand_r",
    "thigh_l",
    "shin_l",
    "foot_l",
    "thigh_r",
    "shin_r",
    "foot_r",
)

# Rest pose: arms 25 degrees below horizontal and legs 5 degrees apart, so that no limb is near another
# and Euclidean-nearest labels never leak across the body.
_ARM_DROP = math.radians(25.0)
_LEG_SPREAD = math.radians(5.0)
# Smooth-union blend radius (length units): rounds the armpits, neck and crotch.
_BLEND = 0.02
# Torso depth is its width divided by this (the capsule distance is evaluated with z stretched).
_TORSO_FLATTEN = 1.4


@dataclass(frozen=True, eq=False)
class Skeleton:
    """A kinematic tree; bone b rotates about joint position ``heads[b]`` and follows ``parents[b]``."""

    bones: tuple[str, ...]  # bone names, every parent before its children
    joints: tuple[str, ...]  # name of the joint at the head of each bone (the keys of a pose)
    parents: tuple[int, ...]  # parent bone index, -1 for the root
    heads: np.ndarray  # (B, 3) joint positions in the rest pose


@dataclass(frozen=True, eq=False)
class Figure:
    """A skinned rest-pose mesh: watertight, manifold, outward-wound."""

    rest_vertices: np.ndarray  # (V, 3) float64, rest pose, length units (height ~1)
    faces: np.ndarray  # (F, 3) int64, shared by every pose
    skeleton: Skeleton
    weights: np.ndarray  # (V, B) skinning weights, non-negative, rows sum to 1
    labels: np.ndarray  # (V,) int, the bone each vertex is nearest to (before smoothing)
    parts: np.ndarray  # (V,) int, the body part (PART_NAMES) each vertex is nearest to


@dataclass(frozen=True)
class _Capsule:
    a: tuple[float, float, float]
    b: tuple[float, float, float]
    r: float
    bone: str
    flatten: float = 1.0  # z is multiplied by this before the distance (an elliptic cross-section)
    part: str = ""  # its body part (PART_NAMES) when not the bone's own name (hands, feet)


def _proportions(seed: int) -> dict[str, float]:
    p = {
        "torso_r": 0.08,
        "torso_top": 0.22,
        "head_r": 0.08,
        "shoulder_x": 0.15,
        "shoulder_y": 0.24,
        "upper_arm": 0.16,
        "forearm": 0.15,
        "arm_r": 0.038,
        "forearm_r": 0.032,
        "hand_r": 0.04,
        "hip_x": 0.07,
        "hip_y": -0.02,
        "thigh": 0.22,
        "shin": 0.22,
        "thigh_r": 0.055,
        "shin_r": 0.042,
    }
    if seed:
        # Other seeds vary every proportion by up to +-10% (seed 0 is the canonical figure).
        rng = np.random.default_rng(seed)
        p = {k: v * float(rng.uniform(0.9, 1.1)) for k, v in p.items()}
    return p


def _layout(seed: int) -> tuple[list[_Capsule], dict[str, np.ndarray]]:
    """Capsules of the rest pose and the joint positions."""
    p = _proportions(seed)
    caps: list[_Capsule] = []
    joints: dict[str, np.ndarray] = {"root": np.array([0.0, 0.0, 0.0])}
    for x in (-0.04, 0.04):
        caps.append(_Capsule((x, 0.0, 0.0), (x, p["torso_top"], 0.0), p["torso_r"], "torso", _TORSO_FLATTEN))
    neck_base = p["torso_top"] + 0.04
    joints["neck"] = np.array([0.0, neck_base, 0.0])
    head_c = neck_base + 0.06 + p["head_r"] * 0.9
    caps.append(_Capsule((0.0, neck_base, 0.0), (0.0, head_c, 0.0), 0.035, "head"))
    caps.append(_Capsule((0.0, head_c, 0.0), (0.0, head_c + 0.01, 0.0), p["head_r"], "head"))

    def limb(start, d, bones: tuple[str, str], radii: tuple[str, str], joint_names: tuple[str, str]):
        """Two capsules (bones, their lengths in `p`) from `start` along unit direction `d`; returns the end."""
        mid = start + p[bones[0]] * d
        end = mid + p[bones[1]] * d
        joints[joint_names[0]], joints[joint_names[1]] = start, mid
        caps.append(_Capsule(tuple(start), tuple(mid), p[radii[0]], f"{bones[0]}_{side}"))
        caps.append(_Capsule(tuple(mid), tuple(end), p[radii[1]], f"{bones[1]}_{side}"))
        return end

    for side, s in (("l", 1.0), ("r", -1.0)):
        d = np.array([s * math.cos(_ARM_DROP), -math.sin(_ARM_DROP), 0.0])
        sh = np.array([s * p["shoulder_x"], p["shoulder_y"], 0.0])
        wr = limb(sh, d, ("upper_arm", "forearm"), ("arm_r", "forearm_r"), (f"shoulder_{side}", f"elbow_{side}"))
        hand = wr + 0.03 * d
        caps.append(_Capsule(tuple(hand), tuple(hand + 0.01 * d), p["hand_r"], f"forearm_{side}", part=f"hand_{side}"))
        d = np.array([s * math.sin(_LEG_SPREAD), -math.cos(_LEG_SPREAD), 0.0])
        hip = np.array([s * p["hip_x"], p["hip_y"], 0.0])
        an = limb(hip, d, ("thigh", "shin"), ("thigh_r", "shin_r"), (f"hip_{side}", f"knee_{side}"))
        heel = an + np.array([0.0, -0.035, -0.01])
        toe = heel + np.array([0.0, -0.005, 0.09])
        caps.append(_Capsule(tuple(heel), tuple(toe), 0.03, f"shin_{side}", part=f"foot_{side}"))
    return caps, joints


def _capsule_distances(caps: list[_Capsule], pts: np.ndarray) -> np.ndarray:
    """Signed distance (negative inside) of points (N, 3) to each capsule -> (N, C)."""
    out = np.empty((len(pts), len(caps)))
    for k, c in enumerate(caps):
        scale = np.array([1.0, 1.0, c.flatten])
        a, b, q = np.array(c.a) * scale, np.array(c.b) * scale, pts * scale
        ab = b - a
        t = np.clip((q - a) @ ab / max(ab @ ab, 1e-12), 0.0, 1.0)
        out[:, k] = np.linalg.norm(q - (a + t[:, None] * ab), axis=1) - c.r
    return out


def _smooth_union(d: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum over the last axis (exact min where pieces are > k apart)."""
    acc = d[..., 0]
    for j in range(1, d.shape[-1]):
        b = d[..., j]
        h = np.maximum(k - np.abs(acc - b), 0.0) / k
        acc = np.minimum(acc, b) - h * h * k * 0.25
    return acc


def _level_set(caps: list[_Capsule], edge: float) -> tuple[np.ndarray, np.ndarray]:
    """Mesh the smooth union of capsules with manifold3d's level set at roughly ``edge`` edge length."""
    import manifold3d

    lo = np.min([np.minimum(c.a, c.b) - c.r for c in caps], axis=0) - 2 * edge
    hi = np.max([np.maximum(c.a, c.b) + c.r for c in caps], axis=0) + 2 * edge
    # manifold3d calls back once per grid point from Python: the distance is sampled once with numpy
    # on a grid twice as fine as the mesh and interpolated trilinearly in the callback (~7x cheaper).
    h = edge / 2.0
    axes = [lo[i] + h * np.arange(int(np.ceil((hi[i] - lo[i]) / h)) + 2) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    sdf = -_smooth_union(_capsule_distances(caps, grid), _BLEND)  # manifold3d: positive inside
    nx, ny, nz = (len(a) for a in axes)
    flat = sdf.tolist()
    x0, y0, z0 = (float(v) for v in lo)
    sy, sx = nz, ny * nz

    def f(x: float, y: float, z: float) -> float:
        fx, fy, fz = (x - x0) / h, (y - y0) / h, (z - z0) / h
        i, j, k = int(fx), int(fy), int(fz)
        if i < 0 or j < 0 or k < 0 or i >= nx - 1 or j >= ny - 1 or k >= nz - 1:
            return -1.0
        u, v, w = fx - i, fy - j, fz - k
        b = i * sx + j * sy + k
        c00 = flat[b] + (flat[b + 1] - flat[b]) * w
        c01 = flat[b + sy] + (flat[b + sy + 1] - flat[b + sy]) * w
        c10 = flat[b + sx] + (flat[b + sx + 1] - flat[b + sx]) * w
        c11 = flat[b + sx + sy] + (flat[b + sx + sy + 1] - flat[b + sx + sy]) * w
        c0 = c00 + (c01 - c00) * v
        c1 = c10 + (c11 - c10) * v
        return c0 + (c1 - c0) * u

    mesh = manifold3d.Manifold.level_set(f, [*lo, *hi], edge).to_mesh()
    return np.asarray(mesh.vert_properties[:, :3], dtype=np.float64), np.asarray(mesh.tri_verts, np.int64)


def _skinning_weights(
    vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray, n_bones: int, blend_width: float
) -> np.ndarray:
    """One-hot bone labels diffused over the mesh graph to a blend zone of about ``blend_width``.

    Diffusing along the surface (not through space) keeps weights from leaking between parts that are
    close in space but far apart on the body.
    """
    import scipy.sparse as sp

    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    n = len(vertices)
    adj = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n)).tocsr()
    adj = ((adj + adj.T) > 0).astype(np.float64)
    mean_nbr = sp.diags(1.0 / np.asarray(adj.sum(axis=1)).ravel()) @ adj
    edge_len = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1).mean()
    lam = 0.5
    # A lazy random walk of k steps spreads by about edge * sqrt(lam * k).
    steps = max(1, int(np.ceil((blend_width / edge_len) ** 2 / lam)))
    w = np.zeros((n, n_bones))
    w[np.arange(n), labels] = 1.0
    for _ in range(steps):
        w = (1.0 - lam) * w + lam * (mean_nbr @ w)
    return w / w.sum(axis=1, keepdims=True)


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.flags.writeable = False
    return a


@lru_cache(maxsize=8)
def make_figure(n_faces_target: int = 4000, seed: int = 0, blend_width: float = 0.04) -> Figure:
    """Build the rest-pose figure: a watertight manifold mesh of about ``n_faces_target`` faces
    (within ~15%), its skeleton and smooth skinning weights.

    ``seed`` 0 gives the canonical proportions; other seeds vary each proportion by up to +-10%.
    ``blend_width`` (length units; the figure is ~1 tall) sets how far skinning weights blend across a
    joint. Deterministic and cached: the returned arrays are read-only.
    """
    caps, joint_pos = _layout(seed)
    # Face count scales as 1 / edge^2: one coarse pass measures the constant.
    probe_edge = 0.04
    _, f0 = _level_set(caps, probe_edge)
    edge = probe_edge * math.sqrt(len(f0) / n_faces_target)
    vertices, faces = _level_set(caps, edge)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    if not (mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0):
        raise InvalidMeshError("built-in figure", "level set is not a closed outward-wound manifold")

    bones = tuple(b for b, _, _ in _BONES)
    index = {b: i for i, b in enumerate(bones)}
    skeleton = Skeleton(
        bones=bones,
        joints=JOINTS,
        parents=tuple(-1 if p is None else index[p] for _, _, p in _BONES),
        heads=_readonly(np.array([joint_pos[j] for j in JOINTS])),
    )
    cap_bone = np.array([index[c.bone] for c in caps])
    nearest = np.argmin(_capsule_distances(caps, vertices), axis=1)
    labels = cap_bone[nearest]
    parts = np.array([PART_NAMES.index(c.part or c.bone) for c in caps])[nearest]
    weights = _skinning_weights(vertices, faces, labels, len(bones), blend_width)
    return Figure(
        _readonly(vertices), _readonly(faces), skeleton, _readonly(weights), _readonly(labels), _readonly(parts)
    )


def _check_pose(pose: Mapping[str, object]) -> dict[str, np.ndarray]:
    unknown = sorted(set(pose) - set(JOINTS))
    if unknown:
        raise ValueError(f"unknown joint(s) {unknown}; valid joints: {', '.join(JOINTS)}")
    out = {}
    for j, r in pose.items():
        rv = np.asarray(r, dtype=np.float64)
        if rv.shape != (3,) or not np.isfinite(rv).all():
            raise ValueError(f"joint {j!r}: expected a finite rotation vector of shape (3,), got {r!r}")
        out[j] = rv
    return out


def bone_transforms(skeleton: Skeleton, pose: Mapping[str, object]) -> tuple[np.ndarray, np.ndarray]:
    """World transforms of every bone for a pose: rotations (B, 3, 3) and translations (B, 3), so that
    a rest point x on bone b goes to R[b] @ x + t[b]. Joints missing from ``pose`` stay at rest."""
    rv = _check_pose(pose)
    n = len(skeleton.bones)
    rot = np.empty((n, 3, 3))
    trans = np.empty((n, 3))
    for b in range(n):
        r_local = Rotation.from_rotvec(rv.get(skeleton.joints[b], np.zeros(3))).as_matrix()
        head = skeleton.heads[b]
        t_local = head - r_local @ head  # rotation about the joint, not the origin
        p = skeleton.parents[b]
        if p < 0:
            rot[b], trans[b] = r_local, t_local
        else:
            rot[b] = rot[p] @ r_local
            trans[b] = rot[p] @ t_local + trans[p]
    return rot, trans


def pose_figure(figure: Figure, pose: Mapping[str, object]) -> np.ndarray:
    """Linear-blend skinning of the rest mesh -> posed vertices (V, 3); faces stay ``figure.faces``.

    ``pose`` maps joint names (``JOINTS``) to rotation vectors (3,) in radians about the joint, in the
    rest-pose axes of the parent bone.
    """
    rot, trans = bone_transforms(figure.skeleton, pose)
    m_rot = np.einsum("vb,bij->vij", figure.weights, rot)
    m_trans = figure.weights @ trans
    return np.einsum("vij,vj->vi", m_rot, figure.rest_vertices) + m_trans


def _elbow_axis(side: str) -> np.ndarray:
    # Perpendicular to the rest arm and to z: a positive angle bends the forearm forward.
    s = 1.0 if side == "l" else -1.0
    d = np.array([s * math.cos(_ARM_DROP), -math.sin(_ARM_DROP), 0.0])
    return np.cross(d, [0.0, 0.0, 1.0]) / np.linalg.norm(np.cross(d, [0.0, 0.0, 1.0]))


def _deg(a: float) -> float:
    return math.radians(a)


# Standing with arms down, elbows relaxed.
POSE_A: dict[str, tuple[float, float, float]] = {
    "shoulder_l": (0.0, 0.0, _deg(-55)),
    "shoulder_r": (0.0, 0.0, _deg(55)),
    "elbow_l": tuple(_deg(15) * _elbow_axis("l")),
    "elbow_r": tuple(_deg(15) * _elbow_axis("r")),
}
# Arms raised above the horizontal with bent elbows, left leg stepping forward, head nodding.
POSE_B: dict[str, tuple[float, float, float]] = {
    "neck": (_deg(12), 0.0, 0.0),
    "shoulder_l": (0.0, 0.0, _deg(60)),
    "shoulder_r": (0.0, 0.0, _deg(-60)),
    "elbow_l": tuple(_deg(45) * _elbow_axis("l")),
    "elbow_r": tuple(_deg(45) * _elbow_axis("r")),
    "hip_l": (_deg(-45), 0.0, 0.0),
    "knee_l": (_deg(55), 0.0, 0.0),
    "hip_r": (_deg(20), 0.0, 0.0),
    "knee_r": (_deg(15), 0.0, 0.0),
}


def built_in_pose_pair(n_faces_target: int = 4000) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The built-in pair: (vertices_a (V, 3), vertices_b (V, 3), faces (F, 3)), deterministic.

    Pose A stands with arms down; pose B raises the arms (a ~115 degree swing of each arm between the
    two) and steps forward. Both share one normalisation: centred on their joint bounding box and
    scaled so that it fits in [-0.45, 0.45]^3 (uniform scale, so volume ratios are unchanged).
    """
    fig = make_figure(n_faces_target)
    va, vb = pose_figure(fig, POSE_A), pose_figure(fig, POSE_B)
    both = np.concatenate([va, vb])
    lo, hi = both.min(axis=0), both.max(axis=0)
    center, scale = (lo + hi) / 2.0, 0.9 / float((hi - lo).max())
    return (va - center) * scale, (vb - center) * scale, np.array(fig.faces)


def _load_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    # The readers keep the file's vertex order (merging or reordering would break correspondence).
    geom = read_mesh(path)
    if not np.isfinite(geom.vertices).all():
        raise InvalidMeshError(str(path), "mesh has non-finite vertex coordinates")
    return geom.vertices, geom.faces


def load_pose_sequence(paths: list[str | Path]) -> tuple[np.ndarray, np.ndarray]:
    """Load two or more meshes of one body in different poses -> (vertices (T, V, 3), faces (F, 3)).

    The meshes must share connectivity exactly (same faces array in the files' own vertex order);
    otherwise InvalidMeshError names the first file and the one that differs.
    """
    if len(paths) < 2:
        raise ValueError(f"need at least two meshes, got {len(paths)}")
    v0, f0 = _load_mesh(paths[0])
    frames = [v0]
    for p in paths[1:]:
        v, f = _load_mesh(p)
        if v.shape != v0.shape or f.shape != f0.shape or not np.array_equal(f, f0):
            detail = (
                f"{len(v)} vertices / {len(f)} faces vs {len(v0)} / {len(f0)}"
                if v.shape != v0.shape or f.shape != f0.shape
                else f"{int((f != f0).any(axis=1).sum())} faces differ"
            )
            raise InvalidMeshError(f"{p} (vs {paths[0]})", f"connectivity differs from the first mesh: {detail}")
        frames.append(v)
    return np.stack(frames), f0


def load_pose_pair(path_a: str | Path, path_b: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Load two meshes with the same connectivity -> (vertices_a, vertices_b, faces); see
    ``load_pose_sequence`` for the checks."""
    frames, faces = load_pose_sequence([path_a, path_b])
    return frames[0], frames[1], faces
