"""Configs: strict from_dict, JSON round trip, presets, activation / solver validation."""

from __future__ import annotations

import json

import pytest

from pipeline.errors import ShapeFlowError
from shapeflow_model._impl.config import ACTIVATIONS, ConfigError, FlowConfig, TrainConfig
from shapeflow_model._impl.networks import activation


@pytest.mark.parametrize("cls", [FlowConfig, TrainConfig])
def test_json_round_trip_and_presets(cls):
    for name in ("light", "paper"):
        cfg = cls.preset(name)
        again = cls.from_dict(json.loads(json.dumps(cfg.to_dict())))
        assert again == cfg
    with pytest.raises(ConfigError, match="valid presets are"):
        cls.preset("huge")


@pytest.mark.parametrize("cls", [FlowConfig, TrainConfig])
def test_unknown_key_lists_valid_keys(cls):
    with pytest.raises(ConfigError) as err:
        cls.from_dict({"no_such_field": 1})
    assert "no_such_field" in str(err.value) and "valid keys" in str(err.value)
    assert isinstance(err.value, ShapeFlowError) and isinstance(err.value, ValueError)


def test_paper_and_light_sizes():
    paper = FlowConfig.preset("paper")
    assert paper.widths == (2048, 1024, 512, 256, 128) and paper.latent_size == 128
    assert paper.solver == "dopri5" and paper.rtol == paper.atol == 1e-4 and paper.symmetry_plane == "yz"
    light = FlowConfig.preset("light")
    assert light.widths == (64, 64, 64) and light.latent_size == 32 and light.solver == "rk4" and light.steps == 4
    t = TrainConfig.preset("light")
    assert (t.lr_net, t.lr_latents, t.batch_pairs, t.points_per_shape) == (1e-2, 3e-3, 8, 512)
    assert (t.lr_schedule, t.warmup_steps, t.hub_displacement_weight) == ("cosine", 100, 0.05)
    assert light.input_scale == 4.0 and FlowConfig.preset("paper").input_scale == 1.0
    assert light.inference_steps == 16 and FlowConfig.preset("paper").inference_steps is None
    p = TrainConfig.preset("paper")  # the paper's recipe: one constant rate, no priors
    assert (p.lr_net, p.lr_latents, p.lr_schedule, p.hub_displacement_weight) == (1e-3, 1e-3, "constant", 0.0)


def test_unknown_activation_lists_valid_names():
    with pytest.raises(ConfigError) as err:
        FlowConfig(activation="gelu")
    for name in ACTIVATIONS:
        assert name in str(err.value)
    with pytest.raises(ConfigError, match="valid names"):
        activation("swish")
    assert FlowConfig(activation="SiLU").activation == "silu"


@pytest.mark.parametrize("act", ["relu", "leakyrelu", "ReLU"])
def test_divergence_free_refuses_piecewise_linear(act):
    with pytest.raises(ConfigError, match="C\\^2"):
        FlowConfig(divergence_free=True, activation=act)


def test_other_values_are_checked():
    with pytest.raises(ConfigError, match="valid are"):
        FlowConfig(solver="rk45")
    with pytest.raises(ConfigError, match="inference_steps"):
        FlowConfig(inference_steps=0)
    with pytest.raises(ConfigError, match="symmetry_plane"):
        FlowConfig(symmetry_plane="x")
    with pytest.raises(ConfigError, match="pair_mode"):
        FlowConfig(pair_mode="spokes")
    with pytest.raises(ConfigError, match="chamfer"):
        TrainConfig(chamfer="l3")
    with pytest.raises(ConfigError, match="val_fraction"):
        TrainConfig(val_fraction=1.0)


def test_identity_dict_ignores_runtime_fields():
    a = TrainConfig(steps=10, device="cpu", checkpoint_every=5)
    b = TrainConfig(steps=99, device="auto", checkpoint_every=7, max_seconds=3.0)
    assert a.identity_dict() == b.identity_dict()
    assert a.identity_dict() != TrainConfig(lr_net=2e-3).identity_dict()


def test_one_strict_loader_reads_every_config():
    """Issue 21: FlowConfig, TrainConfig, EmbedConfig, PoseConfig, ReconstructConfig and every catalog section
    are read by the one loader (unknown keys refused with the valid ones, types checked, ints made floats)."""
    import pipeline.config
    import shapeflow_model
    from shapeflow_model import EmbedConfig, PoseConfig, ReconstructConfig, load_config

    assert pipeline.config.load_config is load_config is shapeflow_model._impl.config.load_config
    for cls in (FlowConfig, TrainConfig, EmbedConfig, PoseConfig, ReconstructConfig):
        with pytest.raises(ConfigError, match=rf"{cls.__name__}: unknown key\(s\) \['nope'\]; valid keys are"):
            cls.from_dict({"nope": 1})
    with pytest.raises(ConfigError, match="TrainConfig: steps must be an integer, got 'ten'"):
        TrainConfig.from_dict({"steps": "ten"})
    assert EmbedConfig.from_dict({"lr": 1}).lr == 1.0 and isinstance(EmbedConfig.from_dict({"lr": 1}).lr, float)
    assert FlowConfig.from_dict({"widths": [8, 8]}).widths == (8, 8)


def test_the_embedding_settings_travel_together():
    from shapeflow_model import EmbedConfig, ReconstructConfig

    train = TrainConfig.preset("light")
    val = train.embedding(seed=7)
    assert (val.iterations, val.lr, val.init_std, val.refs) == (
        train.val_fit_steps,
        train.embed_lr,
        1e-4,
        train.val_refs,
    )
    assert (val.points_per_shape, val.chamfer, val.seed, val.init) == (
        train.val_fit_points,
        train.chamfer,
        7,
        "nearest",
    )
    rec = ReconstructConfig(embed_iterations=5, embed_refs=3, ref_pool=9, seed=2).embedding()
    assert rec == EmbedConfig(iterations=5, refs=3, ref_pool=9, points_per_shape=512, seed=2)
    with pytest.raises(ConfigError, match="EmbedConfig.init: unknown init 'zeros'"):
        EmbedConfig(init="zeros")
