"""Reconstruction by retrieval + deformation on a tiny trained space of ellipsoids."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from pipeline.errors import TrainingError
from shapeflow_model import (
    ConfigError,
    FlowConfig,
    ReconstructConfig,
    Template,
    chamfer,
    deform_points,
    embed_observations,
    load_model,
    nearest_by_chamfer,
    nearest_to_latent,
    noisy_observation,
    reconstruct,
    train_deformation_space,
)
from shapeflow_model._impl.reconstruction import Embedding
from tests.shapeflow_model.conftest import small_train


def ellipsoid_mesh(a: float) -> tuple[np.ndarray, np.ndarray]:
    sphere = trimesh.creation.icosphere(subdivisions=1)
    return (sphere.vertices * np.array([a, 0.25, 0.5 - a])).astype(np.float32), np.asarray(sphere.faces)


def surface(vertices: np.ndarray, faces: np.ndarray, n: int, seed: int) -> np.ndarray:
    pts, _ = trimesh.sample.sample_surface(trimesh.Trimesh(vertices, faces, process=False), n, seed=seed)
    return pts.astype(np.float32)


@pytest.fixture(scope="module")
def space(tmp_path_factory):
    """A small space over 8 ellipsoids trading the x axis for z, and its templates."""
    meshes = {f"e{k}": ellipsoid_mesh(a) for k, a in enumerate(np.linspace(0.1, 0.4, 8))}
    points = {sid: surface(v, f, 256, k) for k, (sid, (v, f)) in enumerate(meshes.items())}
    cfg = small_train(steps=60, batch_pairs=4, points_per_shape=64, val_fraction=0.0, checkpoint_every=60, lr_net=3e-3)
    flow = FlowConfig(latent_size=4, widths=(16, 16), solver="rk4", steps=2)
    result = train_deformation_space(points, cfg, flow, tmp_path_factory.mktemp("space"), resume=False)
    model, latents, _ = load_model(result.best_checkpoint, "cpu")
    templates = {sid: Template(v, f, points[sid]) for sid, (v, f) in meshes.items()}
    observations = {
        name: noisy_observation(surface(*ellipsoid_mesh(a), 2000, 99), 100, 0.005, seed=k)
        for k, (name, a) in enumerate((("thin", 0.17), ("wide", 0.33)))
    }
    return model, latents, points, templates, observations


def _state(model):
    return {k: v.clone() for k, v in model.state_dict().items()}


def test_candidates_are_ranked_best_first_with_valid_meshes(space):
    model, latents, points, templates, observations = space
    before = _state(model)
    cfg = ReconstructConfig(top_k=3, embed_iterations=5, finetune_iterations=3, points_per_shape=64)
    recs = reconstruct(model, latents, points, templates, observations, cfg)
    assert list(recs) == ["thin", "wide"]
    for rec in recs.values():
        assert rec.fine_tuned and len(rec.finetune_losses) == 3 and rec.latent_finetuned.shape == (4,)
        lat = {s: v.numpy() for s, v in latents.items()}
        assert rec.retrieved == nearest_to_latent(lat, rec.latent, 3)
        assert sorted(c.template_id for c in rec.candidates) == sorted(rec.retrieved)
        fits = [c.fit for c in rec.candidates]
        assert fits == sorted(fits) and rec.best is rec.candidates[0]
        for cand in rec.candidates:
            tpl = templates[cand.template_id]
            np.testing.assert_array_equal(cand.faces, tpl.faces)  # connectivity kept, indices valid
            assert cand.vertices.shape == tpl.vertices.shape and np.isfinite(cand.vertices).all()
            assert cand.faces.min() >= 0 and cand.faces.max() < len(cand.vertices)
        assert rec.seconds > 0
    after = _state(model)
    assert all(torch.equal(before[k], after[k]) for k in before)  # fine-tuning worked on a copy


def test_fits_and_vertices_match_an_independent_deformation(space):
    model, latents, points, templates, observations = space
    cfg = ReconstructConfig(top_k=2, embed_iterations=5, finetune_iterations=0, rank_points=10_000)
    emb = embed_observations(model, latents, points, observations, cfg)
    recs = reconstruct(model, latents, points, templates, observations, cfg, embedding=emb)
    for oid, rec in recs.items():
        np.testing.assert_array_equal(rec.latent, emb.latents[oid])
        for cand in rec.candidates:
            tpl = templates[cand.template_id]
            verts = deform_points(model, latents, tpl.vertices, cand.template_id, rec.latent)
            np.testing.assert_allclose(cand.vertices, verts, atol=1e-5)
            samples = deform_points(model, latents, tpl.points, cand.template_id, rec.latent)
            fit = chamfer(torch.as_tensor(samples)[None], torch.as_tensor(observations[oid])[None], "l1")
            assert cand.fit == pytest.approx(float(fit), rel=1e-4)


def test_fit_retrieval_keeps_the_best_fitting_templates_of_all(space):
    model, latents, points, templates, observations = space
    base = ReconstructConfig(top_k=3, embed_iterations=5, finetune_iterations=0, rank_points=10_000)
    emb = embed_observations(model, latents, points, observations, base)
    every = reconstruct(model, latents, points, templates, observations, base.replace(top_k=8), embedding=emb)
    fit = reconstruct(model, latents, points, templates, observations, base.replace(retrieval="fit"), embedding=emb)
    for oid, rec in fit.items():
        best3 = every[oid].candidates[:3]
        assert rec.retrieved == [c.template_id for c in best3] == [c.template_id for c in rec.candidates]
        assert [c.fit for c in rec.candidates] == pytest.approx([c.fit for c in best3], rel=1e-5)


def test_an_embedding_missing_an_observation_is_refused(space):
    model, latents, points, templates, observations = space
    with pytest.raises(TrainingError, match="wide"):
        reconstruct(
            model,
            latents,
            points,
            templates,
            observations,
            ReconstructConfig(finetune_iterations=0),
            embedding=Embedding({"thin": np.zeros(4, np.float32)}, 0.0, 0.0),
        )


def test_nearest_by_chamfer_finds_the_shape_itself():
    pts = {f"s{k}": np.random.default_rng(k).normal(size=(500, 3)).astype(np.float32) * (1 + k) for k in range(4)}
    found = nearest_by_chamfer({"copy_of_s2": pts["s2"]}, pts, n_points=500)
    assert found["copy_of_s2"][0] == "s2" and found["copy_of_s2"][1] < 1e-5


def test_noisy_observation_draws_surface_points_plus_gaussian_noise():
    pts = np.random.default_rng(0).uniform(size=(5000, 3))
    clean = noisy_observation(pts, 300, 0.0, seed=1)
    assert clean.shape == (300, 3) and len(np.unique(clean, axis=0)) == 300
    assert np.isin(clean.view([("", clean.dtype)] * 3), pts.astype(np.float32).view([("", np.float32)] * 3)).all()
    noisy = noisy_observation(pts, 20_000, 0.05, seed=1)
    again = noisy_observation(pts, 20_000, 0.0, seed=1)
    assert np.std(noisy - again) == pytest.approx(0.05, rel=0.03)


def test_config_presets_and_unknown_keys():
    assert ReconstructConfig.preset("no_finetune").finetune_iterations == 0
    assert ReconstructConfig.from_dict(ReconstructConfig().to_dict()) == ReconstructConfig()
    with pytest.raises(ConfigError, match="valid keys"):
        ReconstructConfig.from_dict({"topk": 3})
    with pytest.raises(ConfigError, match="top_k"):
        ReconstructConfig(top_k=0)
    with pytest.raises(ConfigError, match="'latent', 'fit'"):
        ReconstructConfig(retrieval="nearest")
