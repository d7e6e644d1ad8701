"""Prefect flow `reconstruct`: complete meshes from sparse point clouds with the catalog's trained space.

The stage is `pipeline.stages.reconstruct` (inputs, the embedding and fine-tuning, scoring, outputs). The
reconstruction runs in the flow's process (one batched embedding, then per-observation fine-tuning on
copies of the network); with ground truth the meshes are scored on Dask through the stage runner. The
outputs are built aside and swapped in as a whole; a rerun with the same model, inputs and settings does
nothing.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from prefect import flow, task
from prefect.cache_policies import NO_CACHE
from tqdm import tqdm

from flows import observe
from flows.registry import load_catalog
from flows.runner import run_stage
from pipeline.catalog import Catalog
from pipeline.errors import CatalogError, StoreError
from pipeline.files import replace_dir, temporary_name
from pipeline.layout import ReconstructionFiles
from pipeline.records import ModelManifest, preprocessed
from pipeline.stages import reconstruct
from pipeline.stages.reconstruct import Inputs, ReconstructSettings


def check(
    catalog: Catalog,
    input_dir=None,
    heldout=None,
    fine_tune=None,
    top_k=None,
    retrieval=None,
    n_points=None,
    noise=None,
    out_dir=None,
    **_: Any,
) -> ReconstructSettings:
    """The settings: the catalog's `reconstruct:` section with the command's overrides (applied once)."""
    if input_dir and heldout:
        raise CatalogError("reconstruct: give either a folder of point clouds or a held-out catalog, not both")
    if out_dir:
        reconstruct.check_out_folder(Path(out_dir))
    finetune = 0 if fine_tune is False else None
    return catalog.config("reconstruct").with_overrides(
        f"catalog {catalog.name!r}.reconstruct",
        top_k=top_k,
        retrieval=retrieval,
        n_points=n_points,
        noise=noise,
        finetune_iterations=finetune,
    )


OVERRIDES = ("fine_tune", "top_k", "retrieval", "n_points", "noise")


def prepare(catalog: Catalog, options: dict[str, Any]) -> dict[str, Any]:
    """The flow's parameters: the resolved settings in place of the overrides."""
    settings = check(catalog, **options)
    return {k: v for k, v in options.items() if k not in OVERRIDES} | {"settings": settings}


def _inputs(catalog: Catalog, catalog_file: str, model: ModelManifest, input_dir, heldout, settings, normalize):
    if input_dir:
        return reconstruct.load_point_folder(input_dir, normalize)
    source = load_catalog(catalog_file, heldout) if heldout else catalog
    shapes = preprocessed(source.store_path, source.name)
    ids = list(shapes.ready) if heldout else model.ids("validation")
    if not ids:
        raise StoreError(
            f"catalog {catalog.name!r}: the model holds no shape out of training; "
            "pass a folder of point clouds or a held-out catalog"
        )
    kind = f"held-out catalog {heldout!r}" if heldout else f"the model's {len(ids)} held-out shapes of {catalog.name!r}"
    return reconstruct.inputs_from_store(source.store_path, source.name, ids, shapes.keys, settings.observation, kind)


@task(name="reconstruct-observations", cache_policy=NO_CACHE)
def reconstruct_task(
    catalog: Catalog, model: ModelManifest, inputs: Inputs, rec_cfg, exclude: set[str], show_progress: bool
):
    bar = tqdm(total=len(inputs.observations), desc="fine-tune", unit="shape", disable=not show_progress)
    try:
        return reconstruct.reconstruct_all(
            catalog.store_path,
            model,
            inputs.observations,
            rec_cfg,
            inputs.gt_store is not None,
            lambda _, done, total: bar.update(done - bar.n),
            exclude,
        )
    finally:
        bar.close()


@flow(name="reconstruct")
def reconstruct_flow(
    catalog_name: str,
    catalog_file: str = "data_catalog.yaml",
    settings: ReconstructSettings | None = None,
    input_dir: str | None = None,
    heldout: str | None = None,
    normalize: bool = True,
    force: bool = False,
    out_dir: str | None = None,
    show_progress: bool = True,
) -> dict[str, Any]:
    """Reconstruct point clouds (a folder, a held-out catalog, or the model's held-out shapes) with the
    catalog's trained space and `settings` (resolved by `prepare`; None: the catalog's section); write
    meshes and the metrics table into `out_dir` (default: the catalog's reports/reconstruction), an
    earlier run there kept beside it. Returns a summary."""
    started = time.perf_counter()
    catalog = load_catalog(catalog_file, catalog_name)
    settings = settings or check(catalog, input_dir, heldout, out_dir=out_dir)
    model = ModelManifest.current(catalog.store_path, catalog.name)
    files = ReconstructionFiles(Path(out_dir).absolute()) if out_dir else catalog.layout.reconstruction
    inputs = _inputs(catalog, catalog_file, model, input_dir, heldout, settings, normalize)
    key = reconstruct.run_key(model, inputs, settings, normalize)
    if not force and (cached := reconstruct.cached_summary(files, key)) is not None:
        note = {"note": "up to date: nothing to do", "did_work": False}
        return cached | note | {"seconds": time.perf_counter() - started}
    result = reconstruct.NO_RESULT
    if inputs.observations:
        # the model's own held-out shapes are members of the space: they are not retrieved for themselves
        exclude = set(inputs.observations) if inputs.gt_store == catalog.store_path else set()
        result = reconstruct_task(catalog, model, inputs, settings.model, exclude, show_progress)
    files.folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = ReconstructionFiles(temporary_name(files.folder))
    per_obs = reconstruct.write_meshes(tmp, inputs, result)
    per_method = {}
    if inputs.gt_store is not None and inputs.observations:
        items = reconstruct.scoring_items(inputs, result, key)
        run = run_stage(reconstruct.SCORING, catalog, items, inputs.gt_store, True, show_progress=show_progress)
        per_method = reconstruct.add_scores(per_obs, inputs, result, run.outcomes)
    summary = {
        "catalog": catalog.name,
        "input": inputs.kind,
        "observations": len(inputs.observations),
        "folder": str(files.folder),
        "methods": reconstruct.method_means(per_method),
        "seconds_per_shape": reconstruct.write_tables(tmp, inputs, result, per_method, settings),
        "embed_seconds": result["embed_seconds"],
        "failed": inputs.failures,
    }
    summary["earlier_kept"] = str(kept) if (kept := reconstruct.keep_earlier(files)) else None
    reconstruct.write_record(tmp, key, model, settings, normalize if input_dir else None, per_obs, inputs, summary)
    replace_dir(tmp.folder, files.folder)
    return observe.publish(
        "reconstruct", summary | {"did_work": True, "seconds": time.perf_counter() - started}, describe
    )


def describe(summary: dict[str, Any]) -> str:
    name = summary["catalog"]
    if summary.get("note"):
        lines = [f"reconstruct {name}: {summary['note']}"]
    else:
        lines = [
            f"reconstruct {name}: {summary['observations']} observation(s) from {summary['input']}, "
            f"{len(summary['failed'])} failed ({summary['seconds']:.0f} s)"
        ]
        lines += [f"  {m}: {secs:.1f} s per shape" for m, secs in summary.get("seconds_per_shape", {}).items()]
        for m, r in summary.get("methods", {}).items():
            nc = r["normal_consistency"]
            lines.append(f"  {m}: Chamfer-L1 x10 {r['chamfer_l1_x10']:.4f}, IoU {r['iou']:.4f}, NC {nc:.4f}")
        lines += [f"  FAILED {f['file']}: {f['reason']}" for f in summary["failed"]]
    lines += [f"  the earlier run's outputs kept in {summary['earlier_kept']}"] if summary.get("earlier_kept") else []
    return "\n".join([*lines, f"  meshes and metrics: {summary['folder']}"])
