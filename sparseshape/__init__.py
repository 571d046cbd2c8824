"""sparseshape: full and partial 3D shape similarity through sparse reconstruction of I-HKS descriptors.

Pure numeric core (numpy, scipy, trimesh, robust-laplacian, numba). No web, database or environment access.
"""

from sparseshape.errors import InvalidMeshError, ShapeError, SpectrumError
from sparseshape.mesh import CleaningReport, Mesh, load_mesh
from sparseshape.pipeline import PRESETS, Params, ShapeDescription, describe, describe_query
from sparseshape.similarity import distance, reconstruction_errors, score_many

__all__ = [
    "PRESETS",
    "CleaningReport",
    "InvalidMeshError",
    "Mesh",
    "Params",
    "ShapeDescription",
    "ShapeError",
    "SpectrumError",
    "describe",
    "describe_query",
    "distance",
    "load_mesh",
    "reconstruction_errors",
    "score_many",
]
__version__ = "0.1.0"
