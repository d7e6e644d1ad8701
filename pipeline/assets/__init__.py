"""The deformed asset library, by concern: the annotated files (PLY, GLB and their colours), the quality
checks of a deformed mesh, the library index (CSV + Parquet), and the template's mesh prepared for
deformation (remeshed)."""

from pipeline.assets.files import (
    COLOR_HI,
    COLOR_LO,
    AnnotatedMesh,
    canonical_colors,
    load_asset_trimesh,
    read_asset_glb,
    read_asset_ply,
    write_asset_glb,
    write_asset_ply,
)
from pipeline.assets.library import LIBRARY_COLUMNS, read_library_index, write_library_index
from pipeline.assets.quality import (
    asset_quality,
    closed_surface,
    self_intersecting_pairs,
    smallest_local_squeeze,
    surface_quality,
    template_state,
    triangles_intersect,
    verdict,
    weld_ids,
)
from pipeline.assets.template import (
    TEMPLATE_MESHES,
    PreparedTemplate,
    SourceMesh,
    prepare_template,
    template_key,
)

__all__ = [
    "TEMPLATE_MESHES",
    "PreparedTemplate",
    "SourceMesh",
    "prepare_template",
    "template_key",
    "COLOR_HI",
    "COLOR_LO",
    "LIBRARY_COLUMNS",
    "AnnotatedMesh",
    "asset_quality",
    "canonical_colors",
    "closed_surface",
    "load_asset_trimesh",
    "read_asset_glb",
    "read_asset_ply",
    "read_library_index",
    "self_intersecting_pairs",
    "smallest_local_squeeze",
    "surface_quality",
    "template_state",
    "triangles_intersect",
    "verdict",
    "weld_ids",
    "write_asset_glb",
    "write_asset_ply",
    "write_library_index",
]
