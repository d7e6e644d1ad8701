# Shape catalogs of the ShapeFlow pipeline, and where every artifact goes.
# Read by pipeline/catalog.py only. Paths are relative to data_root, which is relative to this file;
# no source or artifact may lie outside data_root.
data_root: data

# Stage folders; {catalog} is replaced by the catalog's name.
layout:
  raw: 01_raw/{catalog}              # put the mesh files of a `directory` catalog here
  store: 02_store/{catalog}.zarr     # preprocessed shapes, canonical coordinates, correspondence maps
  models: 03_models/{catalog}        # checkpoints and latent tables
  assets: 04_assets/{catalog}        # deformed asset library (PLY/GLB + index)
  reports: 05_reports/{catalog}      # per-run reports and metric tables

catalogs:
  demo:
    description: Built-in procedural chairs (four-legged and pedestal, solid and slatted backs, with or without arms).
    source: {kind: procedural, family: chair, count: 40, seed: 0}
    preprocess:
      simplify_ratio: 0.1
      n_surface: 16384
      n_occupancy: 100000
    train:
      preset: light            # the CPU default; `paper` for the paper's sizes on a GPU
      train: {steps: 3000}     # about 6 minutes on 2 cores (README: the demo end to end)
    correspond: {n_templates: 3, sms_pairs: 200}
    assets: {top_k: 3}

  demo_tables:
    description: Built-in procedural tables.
    source: {kind: procedural, family: table, count: 24, seed: 0}

  demo_figures:
    description: >-
      Built-in articulated figures sharing one connectivity (known dense correspondence): varied body
      proportions and poses, a quarter of them turned about the vertical, 14 body parts per vertex.
    source: {kind: procedural, family: figure, count: 40, seed: 0}
    preprocess:
      normalise: area          # pose-robust: one body keeps one size and centre whatever its pose
      simplify_ratio: 0.25     # 6,270 input faces -> about 1,570
    train:
      preset: light
      train: {steps: 3000}     # correspondence needs the longer run: 800 steps left the error at 0.60 x nearest neighbour
    correspond: {n_templates: 3, sms_pairs: 200, error_pairs: 200}
    assets: {top_k: 2}

  # A folder of your own meshes (OBJ, OFF, PLY, STL, GLB). Labels, when present, sit beside each mesh as
  # NAME.seg (one integer label per face) or NAME.json ({label_name: [vertex ids]}).
  # my_chairs:
  #   source: {kind: directory, path: 01_raw/my_chairs, glob: "**/*", labels: auto}
  #   label_names: [seat, back, leg, arm]
  #   preprocess:
  #     label_overlap: first        # a vertex under two parts keeps the first (or: last, error)
  #     align: true                 # up axis and facing made consistent (default); false: only a warning
  #     up_axis: y                  # facing is refined by turns about it
  #     normalise: bbox             # bbox (each shape's box) | catalog (one scale) | area (pose-robust)
  #   limits: {max_seconds: 600, max_memory_gb: 8}  # what one item may take; past it, it fails alone
