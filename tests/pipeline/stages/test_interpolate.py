"""The interpolate stage's outputs (linear interpolation of the built-in figure: no training)."""

from __future__ import annotations

import json

from pipeline.layout import PoseFiles
from pipeline.stages import interpolate


def test_linear_interpolation_writes_frames_table_plot_and_record(tmp_path):
    frames, faces, described = interpolate.key_frames(None, 1000)
    out = PoseFiles(tmp_path / "pose")
    rows, files = interpolate.linear_rows(out, frames, faces, 5)
    assert len(files["linear"]) == 5 and rows["linear"]["min"] < 1.0
    table = interpolate.write_outputs(out, described, 5, rows, files, {}, [])
    assert out.table.read_text() == table and "linear" in table
    assert out.notes.read_text().startswith("Volume ratio min..max")
    assert out.plot.read_bytes().startswith(b"\x89PNG")
    assert json.loads(out.record.read_text())["frames_per_segment"] == 5
    assert sorted(p.name for p in out.folder.iterdir()) == [
        "linear",
        "notes.md",
        "volume.json",
        "volume.md",
        "volume_ratio.png",
    ]


def test_cpu_defaults_fill_what_the_command_left_unset():
    given = {"steps": 50, "vertices_per_step": 0, "edges_per_step": None, "max_seconds": None}
    on_cpu = interpolate.training_overrides(given, cuda=False)
    assert on_cpu == {**interpolate.CPU_DEFAULTS, "steps": 50, "vertices_per_step": 0}
    assert interpolate.training_overrides(given, cuda=True) == {"steps": 50, "vertices_per_step": 0}


def test_the_headline_is_the_one_sided_ratio_beside_the_averaged_frames():
    rows = {
        "linear": {"min": 0.8677, "max": 1.0},
        "divergence_free": {"min": 0.993, "max": 0.9938, "one_sided_min": 0.9985, "one_sided_max": 1.0005},
    }
    linear, flow = interpolate.headline(rows)
    assert "0.8677..1.0000" in linear
    assert flow.index("per map (one-sided) 0.9985..1.0005") < flow.index("averaged frames 0.9930..0.9938")
