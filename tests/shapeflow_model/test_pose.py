"""Pose interpolation on the built-in figure: volume conservation is structural, frames are consistent."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.errors import TrainingError
from pipeline.shapes.figure import built_in_pose_pair
from shapeflow_model import (
    ConfigError,
    PoseConfig,
    enclosed_volume,
    interpolate,
    linear_interpolation,
    summarise_sequence,
    train_pose_flow,
    volume_table,
)
from shapeflow_model._impl.pose import check_frames, key_latents

SHORT = dict(steps=8, vertices_per_step=128, edges_per_step=128, device="cpu")


@pytest.fixture(scope="module")
def figure():
    a, b, faces = built_in_pose_pair(1000)
    return np.stack([a, b]).astype(np.float32), faces


@pytest.fixture(scope="module")
def trained(figure):
    frames, faces = figure
    out = {}
    for variant in ("unconstrained", "divergence_free"):
        result = train_pose_flow(frames, faces, PoseConfig.preset(variant, **SHORT))
        # The trained frames: 5 per segment on the training grid (1 RK4 step between frames).
        seq = interpolate(result, frames, frames_per_segment=5, steps_per_frame=1)
        out[variant] = (result, seq, summarise_sequence(seq, frames, faces))
    return out


def test_divergence_free_flow_keeps_the_volume_within_one_percent(figure, trained):
    frames, faces = figure
    result, seq, summary = trained["divergence_free"]
    assert result.steps_done == 8 and result.losses[-1] < result.losses[0]
    # The flow really moves the figure (the check is not vacuous) ...
    moved = np.linalg.norm(seq.forward[-1] - frames[0], axis=-1).mean()
    assert moved > 0.005
    # ... and each flow map keeps its source frame's volume (|div h| = 0 up to the RK4 error).
    assert 0.99 < summary["one_sided_min"] <= summary["one_sided_max"] < 1.01
    vol0 = enclosed_volume(frames[0], faces)
    ratios = np.asarray(enclosed_volume(seq.forward, faces)) / vol0
    np.testing.assert_allclose(ratios, 1.0, atol=0.01)


def test_divergence_free_beats_unconstrained_on_volume(trained):
    def worst(variant):
        s = trained[variant][2]
        return max(abs(s["one_sided_min"] - 1.0), abs(s["one_sided_max"] - 1.0))

    assert worst("divergence_free") < worst("unconstrained")
    assert worst("divergence_free") < 0.1 * worst("unconstrained")


def test_frames_are_the_deformer_pair_at_the_frame_latents(figure, trained):
    frames, _ = figure
    result, seq, _ = trained["unconstrained"]
    model = result.model
    z = torch.as_tensor(key_latents(2))
    x0 = torch.as_tensor(((frames[:1] - result.center) * result.scale).astype(np.float32))
    with torch.no_grad():
        # Same ODE and grid (4 RK4 steps over [0, 1]) as the flow's own direct-mode pair, in the flow's frame.
        whole = model.pair(x0, z[:1], z[1:]).numpy()[0] / result.scale + result.center
    np.testing.assert_allclose(seq.forward[-1], whole, atol=1e-5)
    np.testing.assert_allclose(seq.forward[0], frames[0], atol=1e-6)  # a = 0 is the key frame itself
    np.testing.assert_allclose(seq.backward[-1], frames[1], atol=1e-6)
    np.testing.assert_allclose(seq.blended, 0.5 * (seq.forward + seq.backward), atol=1e-6)
    assert seq.params.tolist() == [0.0, 0.25, 0.5, 0.75, 1.0]


def test_chunked_interpolation_is_exact(figure, trained):
    frames, _ = figure
    result, seq, _ = trained["divergence_free"]
    again = interpolate(result, frames, frames_per_segment=5, steps_per_frame=1, chunk=100)
    np.testing.assert_allclose(again.blended, seq.blended, atol=1e-6)


def test_linear_interpolation_hits_the_key_frames_and_loses_volume(figure):
    frames, faces = figure
    three = np.stack([frames[0], frames[1], frames[0]])
    params, verts = linear_interpolation(three, 5)
    assert params.tolist() == [0, 0.25, 0.5, 0.75, 1, 1.25, 1.5, 1.75, 2]
    np.testing.assert_allclose(verts[[0, 4, 8]], three)
    s = summarise_sequence(None, three, faces, (params, verts))
    assert s["ratios"][0] == pytest.approx(1.0) and s["min"] < 0.95  # the arms' swing shrinks the body


def test_bad_inputs_and_configs_are_refused(figure):
    frames, faces = figure
    with pytest.raises(TrainingError, match="T >= 2"):
        check_frames(frames[:1], faces)
    with pytest.raises(TrainingError, match="faces"):
        check_frames(frames, faces + len(frames[0]))
    with pytest.raises(ConfigError, match="valid keys"):
        PoseConfig.from_dict({"stepz": 3})
    with pytest.raises(ConfigError, match="divergence-free"):
        PoseConfig(divergence_free=True, activation="relu")
    assert PoseConfig.preset("divergence_free_edge").edge_loss_weight == 2.0
    assert PoseConfig().widths == (256, 128, 64, 32, 16)
    with pytest.raises(ConfigError, match="frame_extent"):
        PoseConfig(frame_extent=0.0)


def test_volume_table_puts_the_paper_beside_ours():
    table = volume_table({"divergence_free": {"min": 0.999, "max": 1.0, "seconds": 12.0}})
    row = table.splitlines()[2]
    assert "| divergence_free | 0.9990 | 1.0000 | 0.9963 | 1.0003 |" in row and row.endswith("| 12 |")
