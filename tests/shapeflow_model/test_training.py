"""Hub-and-spoke training: it learns, resumes exactly, guards its checkpoints, embeds new shapes."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

import shapeflow_model._impl.training as training
from pipeline.errors import CheckpointError, TrainingError
from shapeflow_model import (
    FlowConfig,
    TrainConfig,
    chamfer,
    deform_points,
    embed_shapes,
    load_model,
    read_checkpoint,
    train_deformation_space,
)
from shapeflow_model._impl.checkpoint import save_checkpoint
from tests.shapeflow_model.conftest import family, small_train

# One torch thread for tiny networks (the shared fixture in tests/conftest.py).
pytestmark = pytest.mark.usefixtures("torch_one_thread")


TINY_FLOW = FlowConfig(latent_size=4, widths=(8,), solver="rk4", steps=2)


def tiny_train(**kw) -> TrainConfig:
    return small_train(**{"steps": 6, "batch_pairs": 2, "checkpoint_every": 3, "val_fraction": 0.4, **kw})


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    shapes = family()
    cfg = TrainConfig(
        steps=120,
        batch_pairs=6,
        points_per_shape=128,
        checkpoint_every=60,
        val_every=40,
        val_fraction=0.2,
        val_pairs=4,
        val_fit_steps=30,
        val_points=256,
        val_fit_points=128,
        lr_net=3e-3,
        device="cpu",
    )
    flow = FlowConfig(latent_size=8, widths=(32, 32), solver="rk4", steps=3)
    out = tmp_path_factory.mktemp("trained")
    calls = []
    result = train_deformation_space(
        shapes, cfg, flow, out, resume=False, progress=lambda s, loss, v: calls.append((s, loss, v))
    )
    return shapes, result, calls


def test_training_beats_identity_on_held_out_shapes(trained):
    shapes, result, calls = trained
    assert len(result.val_ids) == 2 and not set(result.val_ids) & set(result.train_ids)
    assert result.steps_done == 120 and len(result.loss_history) == 120
    assert np.mean(result.loss_history[-20:]) < 0.6 * np.mean(result.loss_history[:20])
    best = min(result.val_history, key=lambda v: v["chamfer"])
    assert result.best == best
    assert best["ratio"] < 0.5, result.val_history  # well below the identity map on held-out pairs
    info = load_model(result.best_checkpoint, "cpu")[2]
    assert info.step == best["step"] and info.val_ids == result.val_ids
    # progress callback: every step, validation figures at validation steps
    assert [c[0] for c in calls] == list(range(1, 121))
    assert [c[0] for c in calls if c[2] is not None] == [40, 80, 120]


def test_load_model_and_deform_points(trained):
    shapes, result, _ = trained
    model, latents, info = load_model(result.last_checkpoint, "cpu")
    assert set(latents) == set(shapes) and info.step == 120
    for sid in result.train_ids:
        np.testing.assert_array_equal(latents[sid].numpy(), result.latents[sid])
    sid = result.train_ids[0]
    pts = shapes[sid]
    canon = deform_points(model, latents, pts, sid, None)
    assert np.abs(canon - pts).max() > 1e-3
    np.testing.assert_allclose(deform_points(model, latents, canon, None, sid), pts, atol=1e-4)


def test_embedding_a_training_shape_beats_its_initial_latent(trained):
    shapes, result, _ = trained
    model, latents, _ = load_model(result.last_checkpoint, "cpu")
    refs = {s: latents[s] for s in result.train_ids}
    target = result.train_ids[2]
    emb = embed_shapes(
        model,
        refs,
        {s: shapes[s] for s in result.train_ids},
        {target: shapes[target]},
        iterations=30,
        points_per_shape=128,
        seed=1,
    )
    assert len(emb.losses) == 30 and emb.final[target] < 0.5 * emb.losses[0]
    # The fitted latent deforms the shape onto the others better than the hub-like initial code does.
    other = result.train_ids[-1]
    x = torch.as_tensor(shapes[target])[None]
    y = torch.as_tensor(shapes[other])[None]
    with torch.no_grad():
        fit = chamfer(model.pair(x, emb.latents[target][None], latents[other][None]), y)
        init = chamfer(model.pair(x, torch.full((1, 8), 1e-4), latents[other][None]), y)
    assert float(fit) < float(init)


def test_resume_reproduces_the_uninterrupted_run(tmp_path):
    shapes = family(5, 64)
    full = train_deformation_space(shapes, tiny_train(), TINY_FLOW, tmp_path / "full", resume=False)
    part = train_deformation_space(shapes, tiny_train(steps=3), TINY_FLOW, tmp_path / "split")
    assert part.steps_done == 3 and read_checkpoint(tmp_path / "split" / "last.pt")["step"] == 3
    rest = train_deformation_space(shapes, tiny_train(), TINY_FLOW, tmp_path / "split", resume=True)
    assert rest.resumed_from == 3
    assert rest.loss_history == full.loss_history  # exactly, all six steps
    for sid in full.train_ids:
        np.testing.assert_array_equal(rest.latents[sid], full.latents[sid])
    full_val = {v["step"]: (v["chamfer"], v["identity"]) for v in full.val_history}
    rest_val = {v["step"]: (v["chamfer"], v["identity"]) for v in rest.val_history}
    for step in (2, 4, 6):
        assert rest_val[step] == full_val[step]
    # Asking for the same number of steps again trains nothing and changes nothing.
    again = train_deformation_space(shapes, tiny_train(), TINY_FLOW, tmp_path / "split")
    assert again.loss_history == full.loss_history and again.resumed_from == 6


def test_corrupt_checkpoints_are_refused(tmp_path):
    shapes = family(5, 64)
    out = tmp_path / "run"
    train_deformation_space(shapes, tiny_train(steps=3), TINY_FLOW, out)
    good = (out / "last.pt").read_bytes()
    (out / "last.pt").write_bytes(good[: len(good) // 2])
    with pytest.raises(CheckpointError, match="last.pt"):
        train_deformation_space(shapes, tiny_train(), TINY_FLOW, out)
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_model(out / "last.pt", "cpu")
    (out / "last.pt").write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError):
        load_model(out / "last.pt", "cpu")
    # A readable file with weights of the wrong shape: refused before anything is loaded.
    (out / "last.pt").write_bytes(good)
    data = torch.load(out / "last.pt", weights_only=True)
    data["model"]["field.net.w_o"] = torch.zeros(5, 3)
    save_checkpoint(out / "bad.pt", {k: v for k, v in data.items() if k not in ("format", "torch_version")})
    with pytest.raises(CheckpointError, match="wrong shape"):
        load_model(out / "bad.pt", "cpu")
    torch.save({"something": 1}, out / "foreign.pt")
    with pytest.raises(CheckpointError, match="not a ShapeFlow checkpoint"):
        load_model(out / "foreign.pt", "cpu")
    with pytest.raises(CheckpointError, match="not found"):
        load_model(out / "missing.pt", "cpu")


def test_mismatched_configuration_or_shapes_refused(tmp_path):
    shapes = family(5, 64)
    out = tmp_path / "run"
    train_deformation_space(shapes, tiny_train(steps=3), TINY_FLOW, out)
    with pytest.raises(CheckpointError, match="widths"):
        train_deformation_space(shapes, tiny_train(), TINY_FLOW.replace(widths=(16,)), out)
    with pytest.raises(CheckpointError, match="lr_net"):
        train_deformation_space(shapes, tiny_train(lr_net=5e-3), TINY_FLOW, out)
    more = {**shapes, "extra": shapes["e0"] * 1.1}
    with pytest.raises(CheckpointError, match="other shapes"):
        train_deformation_space(more, tiny_train(), TINY_FLOW, out)
    # resume=False starts over in the same folder
    fresh = train_deformation_space(more, tiny_train(steps=2), TINY_FLOW, out, resume=False)
    assert fresh.resumed_from is None and fresh.steps_done == 2


def test_non_finite_loss_raises_and_keeps_last_good_checkpoint(tmp_path, monkeypatch):
    shapes = family(4, 64)
    calls = {"n": 0}
    real = training.chamfer

    def flaky(a, b, kind="squared"):
        calls["n"] += 1
        out = real(a, b, kind)
        return out * float("nan") if calls["n"] >= 5 else out

    monkeypatch.setattr(training, "chamfer", flaky)
    out = tmp_path / "run"
    with pytest.raises(TrainingError, match="non-finite loss .* step 5"):
        train_deformation_space(shapes, tiny_train(steps=8, checkpoint_every=2, val_fraction=0.0), TINY_FLOW, out)
    data = read_checkpoint(out / "last.pt")
    assert data["step"] == 4 and len(data["loss_history"]) == 4
    assert all(torch.isfinite(v).all() for v in data["model"].values())


def test_bad_inputs_name_the_shape(tmp_path):
    shapes = family(4, 32)
    shapes["e2"] = shapes["e2"].copy()
    shapes["e2"][3, 1] = np.nan
    with pytest.raises(TrainingError, match="e2"):
        train_deformation_space(shapes, tiny_train(), TINY_FLOW, tmp_path)
    with pytest.raises(TrainingError, match="e1"):
        train_deformation_space({"e0": shapes["e0"], "e1": np.zeros((4, 2))}, tiny_train(), TINY_FLOW, tmp_path)
    with pytest.raises(TrainingError, match="at least 2"):
        train_deformation_space({"e0": shapes["e0"]}, tiny_train(), TINY_FLOW, tmp_path)


def test_edge_loss_and_symmetric_duplication(tmp_path):
    meshes, shapes = {}, {}
    for k, a in enumerate((0.2, 0.3, 0.4)):
        m = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        v = (m.vertices * np.array([a, 0.25, 0.5 - a])).astype(np.float32)
        meshes[f"s{k}"] = (v, m.faces)
        shapes[f"s{k}"] = v
    cfg = tiny_train(steps=2, val_fraction=0.0, edge_loss_weight=2.0, edges_per_shape=16, symmetric_duplication=True)
    flow = TINY_FLOW.replace(symmetry_plane="yz")
    res = train_deformation_space(shapes, cfg, flow, tmp_path / "a", meshes=meshes)
    assert res.steps_done == 2 and np.isfinite(res.loss_history).all()
    assert res.best_checkpoint.is_file()  # nothing held out: the final state stands in as best
    with pytest.raises(TrainingError, match="meshes"):
        train_deformation_space(shapes, cfg, flow, tmp_path / "b")
    with pytest.raises(TrainingError, match="symmetry_plane"):
        train_deformation_space(shapes, cfg, TINY_FLOW, tmp_path / "c", meshes=meshes)


def test_nearest_init_starts_from_the_matching_training_latent(trained):
    shapes, result, _ = trained
    model, latents, _ = load_model(result.last_checkpoint, "cpu")
    refs = {s: latents[s] for s in result.train_ids}
    target = result.train_ids[4]
    emb = embed_shapes(model, refs, shapes, {"copy": shapes[target]}, iterations=0, init="nearest", score=False)
    torch.testing.assert_close(emb.latents["copy"], latents[target], atol=1e-3, rtol=0)
    with pytest.raises(ValueError, match="nearest"):
        embed_shapes(model, refs, shapes, {"copy": shapes[target]}, iterations=0, init="zeros")


@pytest.mark.parametrize(
    "flow",
    [
        TINY_FLOW.replace(pair_mode="direct", activation="silu"),
        TINY_FLOW.replace(solver="dopri5", adjoint=True, rtol=1e-3, atol=1e-3),
        TINY_FLOW.replace(divergence_free=True, symmetry_plane="xy", activation="softplus"),
    ],
    ids=["direct", "dopri5-adjoint", "curl-symmetric"],
)
def test_training_variants_run_and_resume(tmp_path, flow):
    shapes = family(5, 48)
    first = train_deformation_space(shapes, tiny_train(steps=2, val_every=0), flow, tmp_path)
    more = train_deformation_space(shapes, tiny_train(steps=3, val_every=0), flow, tmp_path)
    assert more.resumed_from == 2 and more.loss_history[:2] == first.loss_history
    assert np.isfinite(more.loss_history).all() and more.best is not None
