"""The training recipe's knobs: learning-rate schedule, latent prior (resumable, as the rest of training)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from shapeflow_model import ConfigError, TrainConfig, read_checkpoint, train_deformation_space
from tests.shapeflow_model.conftest import family
from tests.shapeflow_model.test_training import TINY_FLOW, tiny_train


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_lr_factor_constant_warmup_and_cosine():
    assert all(TrainConfig(steps=10).lr_factor(s) == 1.0 for s in range(10))
    warm = TrainConfig(steps=10, warmup_steps=4)
    assert [warm.lr_factor(s) for s in range(6)] == [0.25, 0.5, 0.75, 1.0, 1.0, 1.0]
    cos = TrainConfig(steps=104, warmup_steps=4, lr_schedule="cosine", lr_final_factor=0.1)
    f = [cos.lr_factor(s) for s in range(104)]
    assert f[3] == 1.0 and f[4] == 1.0  # end of the warm-up, start of the cosine
    assert all(a >= b for a, b in zip(f[3:], f[4:], strict=False))  # non-increasing after the warm-up
    assert math.isclose(f[54], 0.1 + 0.9 * 0.5, rel_tol=1e-12)  # half way
    assert math.isclose(cos.lr_factor(104), 0.1) and math.isclose(cos.lr_factor(10**6), 0.1)


def test_recipe_fields_are_checked():
    with pytest.raises(ConfigError, match="valid are"):
        TrainConfig(lr_schedule="step")
    with pytest.raises(ConfigError, match="lr_final_factor"):
        TrainConfig(lr_final_factor=1.5)
    for name in ("warmup_steps", "latent_reg"):
        with pytest.raises(ConfigError, match=name):
            TrainConfig(**{name: -1})


def test_schedule_sets_the_optimizer_rates(tmp_path):
    cfg = tiny_train(steps=6, lr_schedule="cosine", warmup_steps=2, lr_final_factor=0.2, val_fraction=0.0)
    train_deformation_space(family(5, 48), cfg, TINY_FLOW, tmp_path)
    groups = read_checkpoint(tmp_path / "last.pt")["optimizer"]["param_groups"]
    factor = cfg.lr_factor(cfg.steps - 1)  # the rate of the last update
    assert math.isclose(groups[0]["lr"], cfg.lr_net * factor) and math.isclose(groups[1]["lr"], cfg.lr_latents * factor)


def test_resume_with_schedule_and_latent_prior_reproduces_the_run(tmp_path):
    shapes = family(5, 64)
    kw = dict(lr_schedule="cosine", warmup_steps=2, latent_reg=0.1)
    full = train_deformation_space(shapes, tiny_train(**kw), TINY_FLOW, tmp_path / "full", resume=False)
    train_deformation_space(shapes, tiny_train(steps=3, **kw), TINY_FLOW, tmp_path / "split")
    rest = train_deformation_space(shapes, tiny_train(**kw), TINY_FLOW, tmp_path / "split", resume=True)
    assert rest.resumed_from == 3 and rest.loss_history == full.loss_history
    for sid in full.train_ids:
        np.testing.assert_array_equal(rest.latents[sid], full.latents[sid])


def test_latent_prior_keeps_the_codes_compact(tmp_path):
    shapes = family(6, 64)
    kw = dict(steps=30, val_fraction=0.0, lr_latents=3e-2, latent_init_std=0.5)
    free = train_deformation_space(shapes, tiny_train(**kw), TINY_FLOW, tmp_path / "free")
    prior = train_deformation_space(shapes, tiny_train(latent_reg=1.0, **kw), TINY_FLOW, tmp_path / "prior")

    def mean_norm(res):
        return float(np.mean([np.linalg.norm(res.latents[s]) for s in res.train_ids]))

    assert mean_norm(prior) < 0.9 * mean_norm(free)


def _hub_displacement(res, shapes) -> float:
    from shapeflow_model import deform_many, load_model

    model, latents, _ = load_model(res.best_checkpoint, "cpu")
    ids = res.train_ids
    hub = deform_many(model, [shapes[s] for s in ids], [latents[s].numpy() for s in ids], "to_hub")
    return float(np.mean([np.linalg.norm(h - shapes[s], axis=1).mean() for h, s in zip(hub, ids, strict=True)]))


@pytest.mark.parametrize("pair_mode", ["hub", "direct"])
def test_hub_prior_pulls_the_hub_to_the_shapes_and_leaves_the_data_loss_alone(tmp_path, pair_mode):
    shapes = family(6, 64)
    flow = TINY_FLOW.replace(pair_mode=pair_mode)
    kw = dict(steps=40, val_fraction=0.0, lr_net=3e-2, lr_latents=3e-2, latent_init_std=0.5)
    free = train_deformation_space(shapes, tiny_train(**kw), flow, tmp_path / "free")
    pulled = train_deformation_space(shapes, tiny_train(hub_displacement_weight=10.0, **kw), flow, tmp_path / "hub")
    # Same samples and initial state: the first recorded (data) loss is the same number, the prior is apart.
    assert pulled.loss_history[0] == free.loss_history[0]
    assert _hub_displacement(pulled, shapes) < 0.5 * _hub_displacement(free, shapes)
    with pytest.raises(ConfigError, match="hub_displacement_weight"):
        TrainConfig(hub_displacement_weight=-0.1)
