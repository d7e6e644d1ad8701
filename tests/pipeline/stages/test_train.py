"""The train stage: its decision (pure), training and embedding on a few shapes, the recorded model."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.errors import ConfigError, TrainingError
from pipeline.records import ModelManifest, ShapeInfo
from pipeline.stages import train

pytestmark = pytest.mark.usefixtures("torch_one_thread")


REUSABLE = train.ModelState(True)


def _model(**keys) -> ModelManifest:
    return ModelManifest(checkpoint="c", shapes={s: ShapeInfo(k, "train", "z") for s, k in keys.items()})


def test_plan_training_trains_reuses_or_embeds():
    keys = {"a": "1", "b": "2", "c": "3", "d": "4", "e": "5"}
    fresh = train.plan_training(list(keys), keys, None, train.ModelState(False, "no model"), False, 0.25)
    assert fresh.action == "train" and fresh.changed == list(keys)
    known = _model(a="1", b="2", c="3", d="4", e="5")
    assert train.plan_training(list(keys), keys, known, REUSABLE, False, 0.25).action == "none"
    assert train.plan_training(list(keys), keys, known, REUSABLE, True, 0.25).reason == "retrain requested"
    grown = train.plan_training([*keys, "f"], {**keys, "f": "6"}, known, REUSABLE, False, 0.25)
    assert grown.action == "embed" and grown.changed == ["f"]
    shrunk = train.plan_training(["a", "b", "c", "d"], keys, known, REUSABLE, False, 0.25)
    assert shrunk.action == "embed" and shrunk.removed == ["e"] and not shrunk.changed
    many_new = train.plan_training(list(keys), {**keys, "a": "x", "b": "y"}, known, REUSABLE, False, 0.25)
    assert many_new.action == "train" and many_new.reason == "40% of the catalog is new"


def test_settings_refuse_a_bad_override_when_the_catalog_is_read():
    with pytest.raises(ConfigError, match="stepz"):
        train.TrainSettings(train={"stepz": 3})
    with pytest.raises(ConfigError, match="unknown preset 'huge'"):
        train.TrainSettings(preset="huge")
    train_cfg, flow_cfg = train.TrainSettings(train={"steps": 7}).configs(steps=9)
    assert train_cfg.steps == 9 and flow_cfg.latent_size == 32


def test_world_size_and_gpus_default_to_one_process_and_must_fit():
    cfg = train.TrainSettings().configs()[0]  # 8 pairs per step
    assert train.TrainSettings().parallel(cfg) == (1, 0)  # one process, in this process: as without them
    assert train.TrainSettings(gpus=2).parallel(cfg) == (2, 2)  # a rank per GPU asked for
    assert train.TrainSettings(world_size=4).parallel(cfg, gpus=4) == (4, 4)
    assert train.TrainSettings(gpus=2).parallel(cfg, world_size=1) == (1, 2)
    with pytest.raises(ConfigError, match="batch_pairs 6 is not a multiple of world_size 4"):
        train.TrainSettings(world_size=4, train={"batch_pairs": 6})
    with pytest.raises(ConfigError, match="more than gpus 2"):
        train.TrainSettings(gpus=2).parallel(cfg, world_size=4)
    with pytest.raises(ConfigError, match="gpus must be >= 0"):
        train.TrainSettings(gpus=-1)
    with pytest.raises(ConfigError, match="world_size must be >= 1"):
        train.TrainSettings(world_size=0)
    # the model's key does not change with the world size: a run may resume with another
    assert train.config_key(*train.TrainSettings(world_size=2).configs()) == train.config_key(
        *train.TrainSettings().configs()
    )


def test_train_and_embed_in_memory(tmp_path, tiny_space):
    from flows.registry import load_catalog

    catalog = load_catalog(tiny_space / "data_catalog.yaml", "tiny")
    model = ModelManifest.current(catalog.store_path, "tiny")
    assert sorted(model.shapes) == [f"chair_{i:04d}" for i in range(4)] and model.ready == tuple(sorted(model.shapes))
    latents = model.latents()
    points = train.load_surface_points(catalog.store_path, ["chair_0000", "chair_0001"])
    new = train.embed_new(model.checkpoint, latents, points, {"late": points["chair_0001"] + 0.01}, iterations=3)
    assert set(new) == {"late"} and new["late"].shape == latents["chair_0000"].shape
    assert np.isfinite(new["late"]).all()


def test_edge_loss_trains_along_the_stored_meshes(tmp_path, tiny_space):
    from flows.registry import load_catalog
    from shapeflow_model import FlowConfig, TrainConfig

    catalog = load_catalog(tiny_space / "data_catalog.yaml", "tiny")
    ids = ["chair_0000", "chair_0001", "chair_0002"]
    points, meshes = train.load_training_inputs(catalog.store_path, ids, meshes=True)
    assert train.load_training_inputs(catalog.store_path, ids)[1] is None
    for sid in ids:
        vertices, faces = meshes[sid]
        assert vertices.ndim == 2 and vertices.shape[1] == 3 and faces.shape[1] == 3
        assert faces.min() >= 0 and faces.max() < len(vertices)
        np.testing.assert_array_equal(points[sid], train.load_surface_points(catalog.store_path, [sid])[sid])
    cfg = TrainConfig(
        steps=2, batch_pairs=1, points_per_shape=16, edge_loss_weight=0.5, edges_per_shape=8, val_fraction=0.0
    )
    flow = FlowConfig(latent_size=2, widths=(4,), steps=1)
    with pytest.raises(TrainingError, match="needs meshes"):
        train.train_space(points, cfg, flow, tmp_path / "without")
    result = train.train_space(points, cfg, flow, tmp_path / "with", meshes=meshes)
    assert result.steps_done == 2 and np.isfinite(result.loss_history).all()


@pytest.mark.slow
def test_the_readme_torchrun_commands_train_a_catalog(copy_space, tmp_path):
    """The README's two commands (export a catalog's points, torchrun on them), as printed, on 2 gloo ranks
    with a few light steps instead of 4 GPUs and the paper preset."""
    import json
    import os
    import re
    import shlex
    import subprocess
    import sys
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[3] / "README.md").read_text().splitlines()
    (export,) = [ln for ln in readme if ln.startswith('python -c "from flows.registry import load_catalog')]
    (torchrun,) = [ln for ln in readme if ln.startswith("torchrun --standalone")]
    catalog_file = str(tmp_path / "space" / "data_catalog.yaml")
    export = export.replace("'data_catalog.yaml', 'demo'", f"{catalog_file!r}, 'tiny'")
    steps = {"steps": 2, "batch_pairs": 2, "points_per_shape": 64, "val_fraction": 0.0, "device": "cpu"}
    torchrun = re.sub(r"--nproc-per-node \d+", "--nproc-per-node 2", torchrun).replace(
        "--preset paper", f"--preset light --train '{json.dumps(steps)}'"
    )
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    bin_dir = Path(sys.executable).parent
    for line in (export, torchrun):
        argv = shlex.split(line)
        argv[0] = str(bin_dir / argv[0])
        done = subprocess.run(argv, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    assert "trained 2 steps on 2 rank(s)" in done.stdout
    assert (tmp_path / "runs" / "demo" / "best.pt").is_file() and (tmp_path / "demo.npz").is_file()


def test_the_latent_table_is_named_by_the_checkpoint_bytes_not_its_path(tiny_space, tmp_path):
    """Issue 20's random draws: a damaged checkpoint or latent table is trained anew; the same weights came
    back, but the table was named by the checkpoint's absolute path, so in a data root that had been moved
    (or copied) the new table got another name and the first was left beside it."""
    import shutil
    from pathlib import Path

    from pipeline import store
    from pipeline.layout import CatalogLayout

    model = ModelManifest.read(tiny_space / "data" / "02_store" / "tiny.zarr")
    names = []
    for where in ("a", "b"):
        folder = tmp_path / where
        (folder / "models").mkdir(parents=True)
        checkpoint = shutil.copy(model.checkpoint, folder / "models" / "best.pt")
        layout = CatalogLayout(*(folder / f for f in ("raw", "store.zarr", "models", "assets", "reports")))
        store.init_store(layout.store)
        ids = sorted(model.shapes)
        recorded = train.record_model(
            layout,
            str(checkpoint),
            model.latents(),
            dict.fromkeys(ids, "train"),
            {sid: model.shapes[sid].preprocess_key for sid in ids},
            model.config_key,
            model.preset,
            model.history,
        )
        names.append(Path(recorded.latent_table).name)
    assert names[0] == names[1]


def test_a_run_s_configs_are_resolved_once():
    """Issue 21: the section, the preset and the command's options become one TrainRun (checked there); the
    flow receives it and resolves nothing again."""
    run = train.TrainSettings(train={"steps": 7}, gpus=2).resolve(preset="paper", steps=9)
    assert isinstance(run, train.TrainRun) and (run.preset, run.train.steps, run.world_size, run.gpus) == (
        "paper",
        9,
        2,
        2,
    )
    assert run.flow == train.TrainSettings().configs("paper")[1]
    with pytest.raises(ConfigError, match="steps"):
        train.TrainSettings().resolve(steps=0)
