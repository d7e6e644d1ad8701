"""Correspondence error against ground truth: exact answers for the true map, a shuffled map and rigid copies."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline import correspondence_error as E


def test_the_true_map_has_zero_error():
    t = np.random.default_rng(0).normal(size=(50, 3))
    np.testing.assert_array_equal(E.map_errors(t, np.arange(50)), 0.0)


def test_a_reversed_map_on_a_line_has_the_expected_error():
    n = 11
    t = np.stack([np.arange(n, dtype=float), np.zeros(n), np.zeros(n)], axis=1)  # diagonal = 10
    e = E.map_errors(t, np.arange(n)[::-1])
    np.testing.assert_allclose(e, np.abs(np.arange(n) - np.arange(n)[::-1]) / 10.0)
    s = E.summarise(e, thresholds=(0.0, 0.2, 1.0))
    assert s["mean_error"] == pytest.approx(np.mean(np.abs(np.arange(n) - (n - 1 - np.arange(n)))) / 10.0)
    assert s["within"] == {"0.0": pytest.approx(1 / 11), "0.2": pytest.approx(3 / 11), "1.0": 1.0}
    assert s["n"] == n


def test_rigid_and_warped_copies_are_matched_exactly_in_their_common_canonical_space():
    rng = np.random.default_rng(1)
    rest = rng.uniform(-0.5, 0.5, size=(400, 3))
    # shape B: the rest shape turned 90 degrees and bent by a smooth warp; its canonical coordinates are the
    # rest positions themselves (a perfect deformation space), so the canonical map is the true one.
    turn = Rotation.from_rotvec([0, np.pi / 2, 0]).as_matrix()
    b = rest @ turn.T
    b = b + 0.1 * np.sin(3.0 * b[:, [1, 2, 0]])
    canon, base = E.pair_errors(rest, b, rest, rest)
    np.testing.assert_array_equal(canon, 0.0)
    assert base.mean() > 0.1  # matching by position in the original space is far off


def test_bad_maps_are_refused():
    t = np.zeros((3, 3)) + np.arange(3)[:, None]
    with pytest.raises(ValueError, match="3 matches"):
        E.map_errors(t, np.arange(2))
    with pytest.raises(ValueError, match="index"):
        E.map_errors(t, np.array([0, 1, 3]))
    with pytest.raises(ValueError, match="same number"):
        E.pair_errors(t, t[:2], t, t)


def test_cumulative_curve_is_monotone_and_ends_at_one():
    e = np.random.default_rng(2).uniform(0, 0.2, size=1000)
    c = E.cumulative_curve(e)
    assert c["threshold"][0] == 0.0 and c["threshold"][-1] == pytest.approx(0.25)
    assert np.all(np.diff(c["share"]) >= 0) and c["share"][-1] == 1.0
    assert E.summarise([e[:500], e[500:]])["n"] == 1000
