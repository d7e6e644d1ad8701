"""Pure mesh geometry: measures and the inside test, repair to watertight, simplification, sampling.

Every function takes plain arrays (vertices (V, 3) float64, faces (F, 3) int64, optional per-face labels
(F,) int32 with -1 = unlabelled) and returns the same kind of arrays; nothing here reads files or knows
about stores, Prefect or Dask. By concern:

    measures   areas, normals, volume, topology, winding number / inside test, closest faces, label
               transfer between meshes, normalisation to the unit cube
    repair     validation and cleaning, the watertight ladder (keep, pymeshlab, winding-number remesh)
    simplify   quadric decimation that keeps the mesh closed
    remesh     isotropic remeshing to even faces (pymeshlab), refused when it opens or shrinks the mesh
    sampling   area-uniform surface samples, occupancy samples
"""

from pipeline.geometry.measures import (
    EXACT_WINDING_MAX_FACES,
    MeshTopology,
    closest_faces,
    face_areas,
    face_normals,
    inside_mesh,
    is_watertight_manifold,
    mesh_topology,
    mesh_volume,
    normalise_to_unit_cube,
    transfer_face_labels,
    winding_number,
)
from pipeline.geometry.remesh import RemeshResult, remesh_isotropic, remesh_library
from pipeline.geometry.repair import (
    MERGE_TOLERANCE,
    WATERTIGHT_METHODS,
    WatertightResult,
    clean_mesh,
    make_watertight,
    orient_outward,
)
from pipeline.geometry.sampling import OccupancySamples, SurfaceSamples, sample_occupancy, sample_surface
from pipeline.geometry.simplify import SimplifyResult, simplify_mesh

__all__ = [
    "EXACT_WINDING_MAX_FACES",
    "MERGE_TOLERANCE",
    "WATERTIGHT_METHODS",
    "MeshTopology",
    "OccupancySamples",
    "RemeshResult",
    "SimplifyResult",
    "SurfaceSamples",
    "WatertightResult",
    "clean_mesh",
    "closest_faces",
    "face_areas",
    "face_normals",
    "inside_mesh",
    "is_watertight_manifold",
    "make_watertight",
    "mesh_topology",
    "mesh_volume",
    "normalise_to_unit_cube",
    "orient_outward",
    "remesh_isotropic",
    "remesh_library",
    "sample_occupancy",
    "sample_surface",
    "simplify_mesh",
    "transfer_face_labels",
    "winding_number",
]
