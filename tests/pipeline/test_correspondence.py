"""Canonical-space correspondence, label transfer, the Semantic Matching Score and template choice."""

import itertools

import numpy as np
import pytest

from pipeline import correspondence as C
from pipeline.errors import InvalidMeshError


def _brute_nn(src, dst):
    d = np.linalg.norm(src[:, None, :] - dst[None, :, :], axis=2)
    return d.argmin(axis=1), d.min(axis=1)


def _labelled_blob(n, seed=0):
    """Points in [-1, 1]^3 labelled by side: 0 left (x < -0.2), 1 right (x > 0.2), 2 middle."""
    p = np.random.default_rng(seed).uniform(-1, 1, size=(n, 3))
    labels = np.where(p[:, 0] < -0.2, 0, np.where(p[:, 0] > 0.2, 1, 2))
    return p, labels


def test_correspondence_with_itself_is_the_identity():
    p = np.random.default_rng(0).normal(size=(5000, 3))
    index, distance = C.nearest_correspondence(p, p, chunk=777)
    assert index.dtype == np.int64 and distance.dtype == np.float32
    np.testing.assert_array_equal(index, np.arange(len(p)))
    np.testing.assert_array_equal(distance, 0.0)


def test_maps_are_valid_nearest_indices_for_random_sets():
    rng = np.random.default_rng(1)
    src, dst = rng.uniform(-0.5, 0.5, (700, 3)), rng.uniform(-0.5, 0.5, (300, 3))
    index, distance = C.nearest_correspondence(src, dst, chunk=64)
    assert index.shape == (700,) and index.min() >= 0 and index.max() < 300
    ref_idx, ref_dist = _brute_nn(src, dst)
    np.testing.assert_array_equal(index, ref_idx)
    np.testing.assert_allclose(distance, ref_dist, rtol=1e-6)
    # A prebuilt tree (reused across many queries) gives the same map.
    tree = C.build_tree(dst, "dst")
    i2, d2 = C.nearest_correspondence(src, tree=tree)
    np.testing.assert_array_equal(i2, index)
    np.testing.assert_array_equal(d2, distance)
    with pytest.raises(ValueError, match="tree holds 300"):
        C.nearest_correspondence(src, dst[:10], tree=tree)


def test_known_permutation_is_recovered():
    rng = np.random.default_rng(2)
    src = rng.uniform(-0.5, 0.5, (2000, 3))
    perm = rng.permutation(len(src))
    dst = src[perm] + rng.normal(scale=1e-6, size=src.shape)  # dst[j] ~ src[perm[j]]
    index, distance = C.nearest_correspondence(src, dst)
    np.testing.assert_array_equal(index, np.argsort(perm))
    assert distance.max() < 1e-5


def test_bad_points_name_the_pair():
    p = np.zeros((4, 3))
    q = p.copy()
    q[2, 1] = np.nan
    with pytest.raises(InvalidMeshError, match="chair_1->chair_2 \\(target\\)"):
        C.nearest_correspondence(p, q, name="chair_1->chair_2")
    with pytest.raises(InvalidMeshError, match="no points"):
        C.nearest_correspondence(np.zeros((0, 3)), p)
    with pytest.raises(ValueError, match="\\(N, 3\\)"):
        C.nearest_correspondence(np.zeros((4, 2)), p)


def test_transfer_labels_and_distance_threshold():
    dst_labels = np.array([5, 6, -1, 7])
    index = np.array([3, 0, 0, 2, 1])
    np.testing.assert_array_equal(C.transfer_labels(index, dst_labels), [7, 5, 5, -1, 6])
    distance = np.array([0.01, 0.5, np.nan, 0.0, 0.1], dtype=np.float32)
    out = C.transfer_labels(index, dst_labels, distance, max_distance=0.1)
    np.testing.assert_array_equal(out, [7, -1, -1, -1, 6])  # 0.5 too far, NaN untrusted, -1 passes
    with pytest.raises(ValueError, match="needs the match distances"):
        C.transfer_labels(index, dst_labels, max_distance=0.1)
    with pytest.raises(ValueError, match="out of range"):
        C.transfer_labels(np.array([4]), dst_labels)


def test_sms_of_two_copies_is_one():
    p, labels = _labelled_blob(3000)
    assert C.semantic_matching_score(labels, p, labels.copy(), p.copy()) == 1.0
    # Through transfer: the labels carried over from the copy are the shape's own.
    idx, _ = C.nearest_correspondence(p, p.copy())
    np.testing.assert_array_equal(C.transfer_labels(idx, labels), labels)


def test_sms_against_a_mirrored_copy_with_swapped_labels():
    p, labels = _labelled_blob(1500, seed=3)
    mirrored = p * np.array([-1.0, 1.0, 1.0])
    swapped = np.where(labels == 2, 2, 1 - labels)  # left and right exchange names, the middle keeps its
    # (a) A canonicalisation that identifies each mirrored point with its original: psi is the identity,
    # so only the middle part (whose name did not change) agrees, in both directions.
    s = C.semantic_matching_score(labels, p, swapped, p.copy())
    assert s == pytest.approx(np.mean(labels == 2), abs=1e-15)
    # (b) Matching the mirrored coordinates themselves: the expected score, computed by brute force.
    ij, _ = _brute_nn(p, mirrored)
    ji, _ = _brute_nn(mirrored, p)
    expected = 0.5 * (np.mean(labels == swapped[ij]) + np.mean(swapped == labels[ji]))
    assert C.semantic_matching_score(labels, p, swapped, mirrored) == pytest.approx(expected, abs=1e-15)
    assert 0.8 < expected < 1.0  # the mirrored copy, labelled by side, is mostly matched side to side


def test_sms_excludes_unlabelled_points():
    # Shape i: 4 points on a line, shape j: the same points; labels chosen by hand.
    x = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]])
    li = np.array([0, 0, 1, -1])
    lj = np.array([0, 1, 1, 1])
    # i -> j (identity): labelled points 0, 1, 2 of i; agreements at 0 and 2 -> 2/3.
    # j -> i: all of j labelled; agreements at 0 and 2; point 3 lands on an unlabelled one: a miss -> 2/4.
    s_ij, s_ji = C.semantic_matching_terms(li, x, lj, x)
    assert (s_ij, s_ji) == (pytest.approx(2 / 3), 0.5)
    assert C.semantic_matching_score(li, x, lj, x) == pytest.approx(0.5 * (2 / 3 + 0.5))
    with pytest.raises(ValueError, match="without any labelled point"):
        C.semantic_matching_score(np.full(4, -1), x, lj, x)


def test_random_pairs_are_distinct_and_complete_when_few():
    pairs = C.random_pairs(5, 100, seed=0)
    assert sorted(map(tuple, pairs)) == list(itertools.combinations(range(5), 2))
    many = C.random_pairs(10_000, 500, seed=1)
    assert len({tuple(p) for p in many}) == 500 and np.all(many[:, 0] < many[:, 1]) and many.max() < 10_000
    np.testing.assert_array_equal(many, C.random_pairs(10_000, 500, seed=1))
    assert C.random_pairs(1, 10, 0).shape == (0, 2)


def test_pair_enumeration_matches_itertools():
    for n in (2, 3, 17, 300):
        ref = np.array(list(itertools.combinations(range(n), 2)))
        i, j = C._pair_from_linear(np.arange(len(ref)), n)
        np.testing.assert_array_equal(np.stack([i, j], 1), ref)


def test_sms_table_on_copies():
    rng = np.random.default_rng(4)
    base, labels = _labelled_blob(800, seed=4)
    shapes = {}
    for k in range(5):
        # Each copy is stretched and shifted in its original frame (the baseline gets it wrong) but
        # canonicalises to the same points (as a perfect deformer would).
        stretch = np.array([1.0 + 0.6 * k, 1.0, 1.0 - 0.1 * k])
        shapes[f"s{k}"] = (base * stretch + rng.normal(scale=0.05, size=3), base.copy(), labels)
    shapes["unlabelled"] = (base, base, np.full(len(base), -1))
    table = C.sms_table(shapes, n_pairs=6, seed=0)
    assert table["canonical"] == {"mean": 1.0, "std": 0.0, "n": 6}
    assert table["baseline"]["n"] == 6 and table["baseline"]["mean"] < 0.95
    assert table["skipped"] == ["unlabelled"]
    pairs = [(r["i"], r["j"]) for r in table["pairs"]]
    assert len(set(pairs)) == 6 and all(i < j for i, j in pairs)
    assert C.sms_table(shapes, n_pairs=6, seed=0) == table  # deterministic
    assert C.sms_table(shapes, n_pairs=100, seed=0)["canonical"]["n"] == 10  # all pairs of 5 shapes
    # On subsets (one per shape, the same in both spaces) copies no longer share points: nearly 1.
    sub = C.sms_table(shapes, n_pairs=6, seed=0, n_points=400)
    assert 0.9 < sub["canonical"]["mean"] < 1.0 and sub["baseline"]["mean"] < sub["canonical"]["mean"]
    assert sub == C.sms_table(shapes, n_pairs=6, seed=0, n_points=400)
    md = C.sms_markdown(table)
    assert "| ShapeFlow, canonical space | 1.000 | 0.000 | 6 | 0.816 |" in md
    assert md.count("\n") == 4
