"""Research experiments on the ShapeFlow pipeline (the measurements in bench/ are the benchmarks).

Each experiment is a module, run from the repository root as `python -m experiments.NAME --help`:

- `ablate_train`: the training recipe, one change at a time (held-out ratio, SMS gain, reconstruction)
- `sms_ceiling`: where the demo chairs' Semantic Matching Score is lost
- `asset_intersections`: why deformed assets self-intersect
- `pose`: the paper's pose interpolation, through `shapeflow interpolate`
- `reconstruction`: the paper's Table 1 task, through `shapeflow run` and `shapeflow reconstruct --heldout`

Their tables go to experiments/results/NAME.md; docs/ shows them (`python bench/update_docs.py`).
What they cache (collections, checkpoints, catalogs, runs) lies under one work folder, `--work DIR`
(default `data/experiments` under the repository), never in the system's temporary folder.
"""
