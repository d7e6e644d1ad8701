"""The geometry readers (issue 20, finding 5): one polygon of 100,000 vertices (a one-face OBJ fan) took the
whole 600-s item bound in the repair of its 99,998 slivers before it failed; it is refused as it is read."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.errors import InvalidMeshError
from pipeline.mesh_io import load_mesh_file
from pipeline.readers import MAX_POLYGON_VERTICES, read_mesh


def write_fan(path, n: int, extra: str = "") -> None:
    """A flat disc of `n` vertices on the unit circle, as one polygon (line n + 1)."""
    angles = np.linspace(0, 2 * np.pi, n, endpoint=False)
    lines = [f"v {np.cos(a):.6f} {np.sin(a):.6f} 0" for a in angles]
    path.write_text("\n".join([*lines, "f " + " ".join(str(i + 1) for i in range(n)), extra]) + "\n")


def test_a_polygon_of_100000_vertices_is_refused_naming_the_file_the_line_and_the_limit(tmp_path):
    path = tmp_path / "fan.obj"
    write_fan(path, 100_000)
    expected = f"{path}: line 100001: a polygon of 100000 vertices \\(more than {MAX_POLYGON_VERTICES}\\)"
    with pytest.raises(InvalidMeshError, match=expected) as caught:
        load_mesh_file(path)
    assert caught.value.source == str(path) and "triangulate" in caught.value.reason


def test_a_polygon_within_the_limit_is_fan_triangulated(tmp_path):
    path = tmp_path / "cap.obj"
    write_fan(path, MAX_POLYGON_VERTICES)
    geom = read_mesh(path)
    assert geom.faces.shape == (MAX_POLYGON_VERTICES - 2, 3) and (geom.faces[:, 0] == 0).all()
    assert set(geom.polygon_of_face.tolist()) == {0}
