"""Latent-table queries: templates nearest the hub and nearest neighbours of a code, with deterministic ties."""

import numpy as np
import pytest

from shapeflow_model import ShapeFlowError, choose_templates, nearest_in_latent, nearest_to_latent


def _latents():
    return {
        "a": np.array([3.0, 0.0]),
        "b": np.array([0.0, 1.0]),
        "c": np.array([-1.0, 0.0]),  # same norm as b: the tie goes to "b"
        "d": np.array([0.1, 0.1]),
        "e": np.array([2.9, 0.5]),
    }


def test_choose_templates_nearest_the_hub():
    assert choose_templates(_latents(), 3) == ["d", "b", "c"]
    assert choose_templates(_latents(), 10) == ["d", "b", "c", "e", "a"]
    shuffled = dict(reversed(list(_latents().items())))
    assert choose_templates(shuffled, 3) == ["d", "b", "c"]  # independent of dict order
    with pytest.raises(ValueError):
        choose_templates(_latents(), 0)


def test_nearest_in_latent():
    lat = _latents()
    # Distances from a=(3,0): e 0.51, d 2.91, b 3.16, c 4.
    assert nearest_in_latent(lat, "a", 2) == ["e", "d"]
    assert nearest_in_latent(lat, "a", 2, exclude_self=False) == ["a", "e"]
    assert nearest_in_latent(lat, "d", 10) == ["b", "c", "e", "a"]
    assert nearest_to_latent(lat, np.zeros(2), 3) == ["d", "b", "c"]  # b and c tie at 1: by id
    assert nearest_to_latent(lat, np.zeros(2), 3, exclude=["b"]) == ["d", "c", "e"]
    with pytest.raises(ShapeFlowError, match="'zz' has no latent"):
        nearest_in_latent(lat, "zz", 2)
    with pytest.raises(ShapeFlowError, match="different sizes"):
        choose_templates({**lat, "f": np.zeros(3)}, 1)
