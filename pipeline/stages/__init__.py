"""The pipeline's stages, one module each: a typed config (the catalog section of the stage's name), one
pure function that does the stage's work on arrays and typed records, and the glue that lists its work
with cache keys, reads its inputs and writes its records (`base` holds what they share). See
docs/ARCHITECTURE.md."""
