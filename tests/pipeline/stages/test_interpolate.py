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
    assert out.plot.read_bytes().startswith(b"\x89PNG")
    assert json.loads(out.record.read_text())["frames_per_segment"] == 5
    assert sorted(p.name for p in out.folder.iterdir()) == ["linear", "notes.md", "volume.json", "volume.md",
                                                           "volume_ratio.png"]  # fmt: skip
