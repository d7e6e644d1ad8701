"""Built-in shape collections (procedural generators)."""

from pipeline.shapes.procedural import FAMILIES, GENERATOR_VERSION, LABEL_NAMES, generate_shape

__all__ = ["FAMILIES", "GENERATOR_VERSION", "LABEL_NAMES", "generate_shape"]
