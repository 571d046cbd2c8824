"""Mesh loading, the ordered cleaning steps, and boundary detection."""

from __future__ import annotations

import io
from dataclasses import asdict, dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from sparseshape.errors import InvalidMeshError

SUPPORTED_FORMATS = ("off", "obj", "ply", "stl", "glb", "gltf")

# Coordinates beyond this magnitude overflow squared lengths and areas in float64; they are treated like NaN.
COORDINATE_LIMIT = 1e100

# What `clean_mesh` step 7 keeps: the largest connected component (the paper's assumption of one large component),
# or every component (a query whose holes split it; `sparseshape.pieces`).
KEEP_CHOICES = ("largest", "pieces")


@dataclass(frozen=True)
class CleaningReport:
    """What each cleaning step removed, in the order the steps run (see `clean_mesh`)."""

    input_vertices: int
    input_faces: int
    non_finite_vertices: int = 0
    duplicate_vertices_merged: int = 0
    degenerate_faces: int = 0
    duplicate_faces: int = 0
    unreferenced_vertices: int = 0
    components_removed: int = 0
    faces_in_removed_components: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


@dataclass(frozen=True, eq=False)
class Mesh:
    """A cleaned triangle mesh: one connected component (``clean_mesh(keep="largest")``, the default) or several
    (``keep="pieces"``; see `sparseshape.pieces`).

    Attributes
    ----------
    vertices : ndarray of shape (n_vertices, 3), float64
    faces : ndarray of shape (n_faces, 3), int64
        Indices into `vertices`, every vertex referenced.
    report : CleaningReport
        What cleaning removed from the input.
    """

    vertices: np.ndarray
    faces: np.ndarray
    report: CleaningReport

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @cached_property
    def face_areas(self) -> np.ndarray:
        """ndarray of shape (n_faces,): area of each triangle."""
        return triangle_areas(self.vertices, self.faces)

    @property
    def area(self) -> float:
        """Total surface area."""
        return float(self.face_areas.sum())

    @cached_property
    def boundary_vertices(self) -> np.ndarray:
        """Bool ndarray of shape (n_vertices,): vertices on an edge that has exactly one face."""
        return boundary_vertex_mask(self.faces, self.n_vertices)

    @cached_property
    def excluded_vertices(self) -> np.ndarray:
        """Bool ndarray of shape (n_vertices,): boundary vertices and their 1-ring (paper §3.3)."""
        return grow_mask(self.faces, self.boundary_vertices, rings=1)


def load_mesh(data: bytes | str | Path, format: str | None = None, *, keep: str = "largest") -> Mesh:
    """Read a triangle mesh and clean it.

    Parameters
    ----------
    data : bytes, str or Path
        The file's content, or a path to it.
    format : str, optional
        One of ``SUPPORTED_FORMATS``. Taken from the path's extension, or sniffed from the content, when omitted.
    keep : {"largest", "pieces"}
        `clean_mesh`'s step 7: the largest connected component (default), or every component.

    Returns
    -------
    Mesh
        The mesh after `clean_mesh`.

    Raises
    ------
    InvalidMeshError
        Unreadable, unknown format, empty, non-finite or degenerate input.
    ValueError
        `keep` is not one of ``KEEP_CHOICES``.
    """
    _check_keep(keep)
    if isinstance(data, (str, Path)):
        path = Path(data)
        if format is None:
            format = path.suffix.lstrip(".").lower() or None
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise InvalidMeshError(f"cannot read {path}: {exc.strerror}") from exc
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise InvalidMeshError(f"mesh data must be bytes or a path, got {type(data).__name__}")
    data = bytes(data)
    if not data.strip():
        raise InvalidMeshError("the file is empty")
    fmt = (format or sniff_format(data) or "").lower().lstrip(".")
    if fmt not in SUPPORTED_FORMATS:
        raise InvalidMeshError(
            f"unknown mesh format {format or '(could not detect)'!r}; supported: {', '.join(SUPPORTED_FORMATS)}"
        )
    vertices, faces = _parse(data, fmt)
    return clean_mesh(vertices, faces, keep=keep)


def sniff_format(data: bytes) -> str | None:
    """Guess a mesh format from the first bytes; None when nothing matches."""
    head = data[:512]
    stripped = head.lstrip()
    if head[:4] == b"glTF":
        return "glb"
    if stripped[:3] == b"ply":
        return "ply"
    if stripped[:3] in (b"OFF", b"COF", b"NOF") or stripped[:4] == b"4OFF":
        return "off"
    if stripped[:1] == b"{" and b'"asset"' in data[:4096]:
        return "gltf"
    if stripped[:5].lower() == b"solid" and b"facet" in data[:4096]:
        return "stl"
    if len(data) >= 84:
        n_triangles = int.from_bytes(data[80:84], "little")
        if len(data) == 84 + 50 * n_triangles:
            return "stl"
    text = head.decode("ascii", errors="replace")
    for line in text.splitlines():
        token = line.split(maxsplit=1)[0] if line.strip() else ""
        if token in ("v", "vn", "vt", "f", "o", "g", "mtllib", "usemtl"):
            return "obj"
    return None


def _parse(data: bytes, fmt: str) -> tuple[np.ndarray, np.ndarray]:
    import trimesh  # heavy import, only needed when parsing files

    try:
        loaded = trimesh.load(io.BytesIO(data), file_type=fmt, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for malformed files; all mean "unreadable"
        raise InvalidMeshError(f"could not parse the {fmt.upper()} file: {_short(exc)}") from exc
    vertices = np.asarray(getattr(loaded, "vertices", np.empty((0, 3))))
    faces = np.asarray(getattr(loaded, "faces", np.empty((0, 3))))
    if vertices.size == 0 or faces.size == 0:
        raise InvalidMeshError(f"the {fmt.upper()} file holds no triangles")
    return vertices, faces


def _short(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return text[:200]


def clean_mesh(vertices: np.ndarray, faces: np.ndarray, *, keep: str = "largest") -> Mesh:
    """Clean a triangle soup into one connected mesh (or, with ``keep="pieces"``, its connected pieces).

    The steps, in order (each a mask over vertices or faces):

    1. validate shapes and face indices (out-of-range or negative indices are an error, not a repair);
    2. drop non-finite vertices (NaN, Inf, or beyond ±``COORDINATE_LIMIT``) and the faces that use them;
    3. merge duplicate vertices (equal after rounding to 1e-9 of the bounding-box diagonal);
    4. drop degenerate faces (a repeated vertex, or zero area);
    5. drop duplicate faces (the same three vertices in any order);
    6. drop unreferenced vertices;
    7. ``keep="largest"`` (default): keep the largest connected component (by surface area; components joined
       through shared vertices), found with scipy's connected components rather than trimesh's ``split``, which
       keeps only watertight parts, and drop the vertices left unreferenced. ``keep="pieces"``: keep every
       component (nothing is removed in this step; `sparseshape.pieces` splits the mesh and decides which
       pieces are described).

    Steps 1-6 are the same for both, so their counts in the report are too; with ``"pieces"``,
    ``components_removed`` and ``faces_in_removed_components`` are 0.

    Parameters
    ----------
    vertices : array_like of shape (n_vertices, 3)
    faces : array_like of shape (n_faces, 3), integer
    keep : {"largest", "pieces"}

    Returns
    -------
    Mesh

    Raises
    ------
    InvalidMeshError
        Wrong shapes, bad indices, or nothing left after cleaning.
    ValueError
        `keep` is not one of ``KEEP_CHOICES``.
    """
    _check_keep(keep)
    vertices = np.asarray(vertices)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise InvalidMeshError(f"vertices must have shape (n, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise InvalidMeshError(f"faces must be triangles of shape (m, 3), got {faces.shape}")
    if not np.issubdtype(vertices.dtype, np.number):
        raise InvalidMeshError(f"vertex coordinates must be numbers, got dtype {vertices.dtype}")
    if faces.size and not np.issubdtype(faces.dtype, np.integer):
        if not np.all(np.isfinite(faces)) or not np.all(np.mod(faces, 1) == 0):
            raise InvalidMeshError("face indices must be integers")
    vertices = vertices.astype(np.float64)
    faces = faces.astype(np.int64)
    n_input_vertices, n_input_faces = len(vertices), len(faces)
    if n_input_vertices == 0 or n_input_faces == 0:
        raise InvalidMeshError(f"the mesh is empty ({n_input_vertices} vertices, {n_input_faces} faces)")
    if faces.min() < 0 or faces.max() >= n_input_vertices:
        bad = faces.min() if faces.min() < 0 else faces.max()
        raise InvalidMeshError(f"face index {bad} is out of range for {n_input_vertices} vertices")

    # 2. non-finite vertices
    finite = np.all(np.isfinite(vertices), axis=1) & np.all(np.abs(vertices) < COORDINATE_LIMIT, axis=1)
    non_finite = int((~finite).sum())
    faces = faces[finite[faces].all(axis=1)]
    _require(len(faces) > 0, "every face uses a vertex with non-finite coordinates")

    # 3. merge duplicate vertices
    used = vertices[finite]
    diagonal = float(np.linalg.norm(used.max(axis=0) - used.min(axis=0)))
    _require(diagonal > 0, "all vertices are at the same point")
    quantum = diagonal * 1e-9
    origin = used.min(axis=0)
    keys = np.round(np.where(finite[:, None], vertices - origin, 0.0) / quantum).astype(np.int64)
    keys[~finite] = np.iinfo(np.int64).min  # never merge a dropped vertex into a kept one
    _, first_index, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    merged = int(finite.sum()) - int(np.unique(inverse[finite]).size)
    vertices = vertices[first_index]
    faces = inverse[faces]

    # 4. degenerate faces
    repeated = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2])
    areas = triangle_areas(vertices, faces)
    nondegenerate = ~repeated & (areas > (quantum * quantum))
    degenerate = int((~nondegenerate).sum())
    faces = faces[nondegenerate]
    _require(len(faces) > 0, "all faces are degenerate (zero area or repeated vertices)")

    # 5. duplicate faces
    _, unique_face_index = np.unique(np.sort(faces, axis=1), axis=0, return_index=True)
    duplicate_faces = len(faces) - len(unique_face_index)
    faces = faces[np.sort(unique_face_index)]

    # 6. unreferenced vertices
    vertices, faces, unreferenced = _drop_unreferenced(vertices, faces)

    # 7. largest connected component, or every one
    components_removed = faces_removed = 0
    if keep == "largest":
        faces, components_removed, faces_removed = _largest_component(vertices, faces)
        vertices, faces, _ = _drop_unreferenced(vertices, faces)

    report = CleaningReport(
        input_vertices=n_input_vertices,
        input_faces=n_input_faces,
        non_finite_vertices=non_finite,
        duplicate_vertices_merged=merged,
        degenerate_faces=degenerate,
        duplicate_faces=duplicate_faces,
        unreferenced_vertices=unreferenced,
        components_removed=components_removed,
        faces_in_removed_components=faces_removed,
    )
    return Mesh(vertices=vertices, faces=faces, report=report)


def _check_keep(keep: str) -> None:
    if keep not in KEEP_CHOICES:
        raise ValueError(f"keep must be one of {KEEP_CHOICES}, got {keep!r}")


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise InvalidMeshError(message)


def _drop_unreferenced(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    referenced = np.zeros(len(vertices), dtype=bool)
    referenced[faces.ravel()] = True
    new_index = np.cumsum(referenced) - 1
    return vertices[referenced], new_index[faces], int((~referenced).sum())


def _largest_component(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, int, int]:
    n_components, labels = vertex_components(faces, len(vertices))
    if n_components == 1:
        return faces, 0, 0
    face_labels = labels[faces[:, 0]]
    component_area = np.bincount(face_labels, weights=triangle_areas(vertices, faces), minlength=n_components)
    keep = face_labels == int(np.argmax(component_area))
    # components of isolated vertices were already dropped as unreferenced, so every component has faces
    return faces[keep], n_components - 1, int((~keep).sum())


def vertex_components(faces: np.ndarray, n_vertices: int) -> tuple[int, np.ndarray]:
    """Connected components joined through shared vertices: their count and each vertex's label ``(n_vertices,)``
    (scipy's numbering; an unreferenced vertex is a component of its own)."""
    n_components, labels = connected_components(vertex_adjacency(faces, n_vertices), directed=False)
    return int(n_components), labels


def triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """ndarray of shape (n_faces,): area of each triangle."""
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def vertex_adjacency(faces: np.ndarray, n_vertices: int) -> sp.csr_matrix:
    """Symmetric sparse (n_vertices, n_vertices) matrix with a non-zero for each mesh edge."""
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    ones = np.ones(len(edges), dtype=np.int8)
    adjacency = sp.coo_matrix((ones, (edges[:, 0], edges[:, 1])), shape=(n_vertices, n_vertices))
    return (adjacency + adjacency.T).tocsr()


def boundary_edges(faces: np.ndarray) -> np.ndarray:
    """ndarray of shape (n_boundary_edges, 2): edges (sorted vertex pairs) that belong to exactly one face."""
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1).astype(np.int64)
    if len(edges) == 0:
        return edges.reshape(0, 2)
    # one int64 key per edge: np.unique on keys is several times faster than on rows (axis=0), same order
    n = int(edges.max()) + 1
    keys, counts = np.unique(edges[:, 0] * n + edges[:, 1], return_counts=True)
    single = keys[counts == 1]
    return np.column_stack([single // n, single % n])


def boundary_vertex_mask(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Bool ndarray of shape (n_vertices,): vertices on a boundary edge."""
    mask = np.zeros(n_vertices, dtype=bool)
    mask[boundary_edges(faces).ravel()] = True
    return mask


def grow_mask(faces: np.ndarray, mask: np.ndarray, rings: int = 1) -> np.ndarray:
    """Grow a vertex mask by `rings` edge-rings (``rings=0`` returns a copy)."""
    if rings < 0:
        raise ValueError(f"rings must be >= 0, got {rings}")
    grown = np.asarray(mask, dtype=bool).copy()
    if rings == 0 or not grown.any():
        return grown
    adjacency = vertex_adjacency(faces, len(grown))
    for _ in range(rings):
        grown = grown | (adjacency @ grown.astype(np.int8) > 0)
    return grown
