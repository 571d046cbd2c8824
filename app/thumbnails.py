"""Headless PNG thumbnails of meshes: a fixed three-quarter view, Lambert-shaded, painted with matplotlib Agg.

The view matches the web page's default camera (y up, from the front right and slightly above), so a
thumbnail and the 3D viewer show a shape the same way round. No pyplot: each call builds its own ``Figure``
and Agg canvas, so it is safe in worker processes and threads.
"""

from __future__ import annotations

import io

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PolyCollection
from matplotlib.figure import Figure

# Above this many faces the mesh is simplified by vertex clustering before drawing: painting cost is linear
# in faces, and a 256 px picture cannot show more detail than this anyway.
MAX_DRAWN_FACES = 20000

# Base colour (the page's indigo accent) and light, in view coordinates (x right, y up, z to the viewer).
BASE_COLOR = np.array([0.39, 0.40, 0.95])
LIGHT_DIRECTION = np.array([-0.35, 0.55, 0.76])
AMBIENT = 0.28

# The three-quarter view: turn about y by AZIMUTH, then tilt about x by ELEVATION (degrees).
AZIMUTH = 35.0
ELEVATION = 22.0


def render_thumbnail(vertices: np.ndarray, faces: np.ndarray, size: int = 256) -> bytes:
    """Render a shaded picture of a triangle mesh as PNG bytes.

    Parameters
    ----------
    vertices : ndarray of shape (n_vertices, 3)
        Vertex positions, y assumed up. Any finite scale and offset: the mesh is centred and fitted.
    faces : ndarray of shape (n_faces, 3)
        Vertex indices of each triangle, each in ``[0, n_vertices)``.
    size : int
        Width and height of the square picture in pixels (16 to 2048).

    Returns
    -------
    bytes
        A PNG image, ``size`` x ``size``, RGBA with a transparent background.

    Notes
    -----
    Triangles are sorted back to front (painter's algorithm) and shaded with ``abs(n . l)`` so open meshes
    (partial scans) look right from either side. Meshes above ``MAX_DRAWN_FACES`` faces are simplified by
    vertex clustering.
    """
    vertices, faces = _validate(vertices, faces, size)
    vertices, faces = _simplify(vertices, faces, MAX_DRAWN_FACES)
    view = _to_view(vertices)

    triangles = view[faces]  # (m, 3, 3)
    normals = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    lengths = np.linalg.norm(normals, axis=1)
    keep = lengths > 0
    facing = _front_facing(triangles, normals, faces, len(view))
    if facing is not None and (keep & facing).any():
        keep &= facing
    triangles, normals = triangles[keep], normals[keep] / lengths[keep, None]

    order = np.argsort(triangles[:, :, 2].mean(axis=1))  # far (small z) first
    triangles, normals = triangles[order], normals[order]
    light = LIGHT_DIRECTION / np.linalg.norm(LIGHT_DIRECTION)
    intensity = AMBIENT + (1 - AMBIENT) * np.abs(normals @ light)
    # A touch of depth cueing so overlapping parts separate.
    depth = triangles[:, :, 2].mean(axis=1)
    span = float(np.ptp(depth)) if depth.size else 0.0
    cue = 0.85 + 0.15 * ((depth - depth.min()) / span if span > 0 else np.ones_like(depth))
    colors = np.clip(BASE_COLOR[None, :] * (intensity * cue)[:, None] + 0.08 * intensity[:, None] ** 8, 0, 1)
    return _paint(triangles[:, :, :2], colors, size)


def _front_facing(
    triangles: np.ndarray, normals: np.ndarray, faces: np.ndarray, n_vertices: int
) -> np.ndarray | None:
    """Faces turned towards the viewer when the mesh is closed and consistently wound, else None.

    Culling the far side keeps the painter's sort from letting long thin back triangles (a capsule's sides)
    show through; open meshes (partial scans) are drawn from both sides, so nothing is culled for them.
    """
    edges = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2).astype(np.int64)
    forward = edges[:, 0] * n_vertices + edges[:, 1]
    if len(np.unique(forward)) != len(forward):
        return None  # an edge used twice in the same direction: winding not consistent
    backward = edges[:, 1] * n_vertices + edges[:, 0]
    if not np.isin(forward, backward).all():
        return None  # a boundary edge: open surface
    signed_volume = np.einsum("ij,ij->i", triangles[:, 0], np.cross(triangles[:, 1], triangles[:, 2])).sum()
    return np.asarray(normals[:, 2] * np.sign(signed_volume) > 0)


def _validate(vertices: np.ndarray, faces: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) == 0:
        raise ValueError(f"`vertices` should have shape (n_vertices, 3), shape is {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise ValueError(f"`faces` should have shape (n_faces, 3), shape is {faces.shape}")
    if not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"`faces` should hold integer indices, dtype is {faces.dtype}")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ValueError(
            f"`faces` indices should lie in [0, {len(vertices)}), range is [{faces.min()}, {faces.max()}]"
        )
    if not np.isfinite(vertices).all():
        raise ValueError("`vertices` should be finite, found NaN or infinity")
    if not 16 <= int(size) <= 2048:
        raise ValueError(f"`size` should lie in [16, 2048], is {size}")
    return vertices, faces.astype(np.int64)


def _to_view(vertices: np.ndarray) -> np.ndarray:
    """Centre on the bounding box, scale to unit radius, rotate into view coordinates (z to the viewer)."""
    centre = (vertices.min(axis=0) + vertices.max(axis=0)) / 2
    centred = vertices - centre
    radius = np.linalg.norm(centred, axis=1).max()
    centred = centred / (radius if radius > 0 else 1.0)
    a, e = np.radians(AZIMUTH), np.radians(ELEVATION)
    turn = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    tilt = np.array([[1, 0, 0], [0, np.cos(e), -np.sin(e)], [0, np.sin(e), np.cos(e)]])
    # Row vectors: v' = v @ R.T with R = tilt @ turn^T (the camera orbits to the right and up).
    rotation = tilt @ turn.T
    return centred @ rotation.T


def _simplify(vertices: np.ndarray, faces: np.ndarray, max_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering on a grid, coarsened until at most ``max_faces`` non-degenerate faces remain."""
    if len(faces) <= max_faces:
        return vertices, faces
    extent = np.ptp(vertices, axis=0).max() or 1.0
    # Start near the resolution that gives about max_faces faces on a closed surface (faces ~ 4 * cells^2).
    cells = max(8, int(np.sqrt(max_faces / 4)))
    lowest = vertices.min(axis=0)
    while True:
        cell = np.floor((vertices - lowest) / extent * cells).astype(np.int64)
        keys = (cell[:, 0] * (cells + 1) + cell[:, 1]) * (cells + 1) + cell[:, 2]
        _, cluster, counts = np.unique(keys, return_inverse=True, return_counts=True)
        cluster = cluster.reshape(-1)
        merged = (
            np.stack(
                [np.bincount(cluster, weights=vertices[:, k], minlength=len(counts)) for k in range(3)],
                axis=1,
            )
            / counts[:, None]
        )
        new_faces = cluster[faces]
        ok = (
            (new_faces[:, 0] != new_faces[:, 1])
            & (new_faces[:, 1] != new_faces[:, 2])
            & (new_faces[:, 0] != new_faces[:, 2])
        )
        new_faces = new_faces[ok]
        if len(new_faces) <= max_faces or cells <= 8:
            return (merged, new_faces) if len(new_faces) else (vertices, faces[:max_faces])
        cells = int(cells * 0.8)


def _paint(polygons: np.ndarray, colors: np.ndarray, size: int) -> bytes:
    dpi = 100
    figure = Figure(figsize=(size / dpi, size / dpi), dpi=dpi)
    FigureCanvasAgg(figure)
    figure.patch.set_alpha(0.0)
    axes = figure.add_axes((0, 0, 1, 1))
    axes.set_axis_off()
    axes.set_xlim(-1.04, 1.04)
    axes.set_ylim(-1.04, 1.04)
    axes.set_aspect("equal")
    # Edges in the face colour hide the hairline seams antialiasing leaves between neighbouring triangles.
    collection = PolyCollection(
        list(polygons), facecolors=colors, edgecolors=colors, linewidths=0.35, antialiaseds=True
    )
    axes.add_collection(collection)
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=dpi, transparent=True)
    return buffer.getvalue()
