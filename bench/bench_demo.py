"""The README's main job end to end on a fresh data root: `shapeflow run demo`, then the same rerun.

    .venv/bin/python bench/bench_demo.py

Copies the `demo` entry of data_catalog.yaml into a temporary catalog file whose data root is a fresh
temporary folder, runs the whole pipeline through the CLI (its own Prefect server on loopback, a 2-worker
LocalCluster), then reruns it unchanged, and writes bench/results/demo_TARGET.md (TARGET: the CPU's engine
target, avx2 or avx512: a figure measured on one CPU is about that CPU).
"""

from __future__ import annotations

import os
import platform
import tempfile
import time
from pathlib import Path

from benchlib import RESULTS, catalog_entry, catalog_file, run_catalog, write_table

from shapeflow_model import FlowConfig, fused

INFERENCE_STEPS = FlowConfig.preset("light").inference_steps  # the demo's canonicalisation grid


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        catalog = catalog_file(Path(tmp), "demo", catalog_entry("demo"))
        first, first_wall = run_catalog(catalog, "demo", Path(tmp) / "first.json")
        second, second_wall = run_catalog(catalog, "demo", Path(tmp) / "second.json")
    s = first["summaries"]
    best = s["train"].get("best") or {}
    sms = s["correspond"]["sms"]
    lines = [
        f"`python bench/bench_demo.py` ({fused.cpu_model()}, {platform.machine()}, {os.cpu_count()} cores, "
        f"engine target {fused.active_target().name}, SHAPEFLOW_FUSED={fused.mode()}, "
        f"{time.strftime('%Y-%m-%d')}): `shapeflow run demo` on a fresh data root, then rerun unchanged.",
        "",
        "| stage | seconds (first run) | what it did | rerun: did work |",
        "|---|---:|---|---|",
    ]
    did = {
        "preprocess": f"{s['preprocess']['processed']} shapes, {len(s['preprocess']['failed'])} failed",
        "train": f"{s['train'].get('steps')} steps, light preset",
        "canonicalize": f"{s['canonicalize']['processed']} shapes",
        "correspond": f"{s['correspond']['processed']} shapes x {len(s['correspond']['templates'])} templates",
        "assets": f"{s['assets']['processed']} assets",
        "report": "report.html",
    }
    for stage in first["stages"]:
        lines.append(
            f"| {stage} | {s[stage]['stage_seconds']:.1f} | {did[stage]} | "
            f"{'yes' if second['did_work'][stage] else 'no'} |"
        )
    lines += [
        f"| **whole command** (server start and cluster included) | **{first_wall:.0f}** | | "
        f"rerun: {second_wall:.0f} s |",
        "",
        f"- held-out validation Chamfer through the hub: **{best.get('ratio', float('nan')):.3f} x the identity "
        f"map's** ({best.get('chamfer', float('nan')):.5f} vs {best.get('identity', float('nan')):.5f}, "
        f"squared, at step {best.get('step')})",
        f"- round trip |Phi_0i(Phi_i0(x)) - x| (rk4 x {INFERENCE_STEPS} at inference): "
        f"mean {s['canonicalize']['round_trip_mean']:.1e}, "
        f"max {s['canonicalize']['round_trip_max']:.1e}",
        f"- Semantic Matching Score on {sms['canonical']['n']} random pairs: canonical space "
        f"**{sms['canonical']['mean']:.3f}** vs nearest neighbour in the original space "
        f"{sms['baseline']['mean']:.3f} (paper, ShapeNet chairs: 0.816 vs 0.779)",
        f"- assets: mean Chamfer-L1 to the target {s['assets']['mean_chamfer_l1']:.4f}, "
        f"{s['assets']['self_intersecting']} of {s['assets']['assets']} self-intersecting",
    ]
    write_table(RESULTS / f"demo_{fused.active_target().name}.md", lines)  # a figure about this CPU


if __name__ == "__main__":
    main()
