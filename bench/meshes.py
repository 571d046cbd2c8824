"""Procedural benchmark meshes of chosen sizes (the shared real meshes are at most ~6k vertices)."""

from __future__ import annotations

import numpy as np
import trimesh


def bumpy_sphere(subdivisions: int = 5) -> trimesh.Trimesh:
    """An icosphere with smooth bumps: 10,242 vertices at 5 subdivisions, no symmetric degeneracies."""
    s = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = s.vertices
    radius = 1 + 0.2 * v[:, 0] * v[:, 1] + 0.15 * np.sin(3 * v[:, 2]) + 0.1 * v[:, 0]
    return trimesh.Trimesh(v * radius[:, None], s.faces, process=False)


def bumpy_torus(n_vertices: int = 15_000) -> trimesh.Trimesh:
    """A torus with a wavy tube, about `n_vertices` vertices (3:2 major/minor sections)."""
    minor = max(8, int(round(np.sqrt(n_vertices / 1.5))))
    major = max(8, int(round(n_vertices / minor)))
    t = trimesh.creation.torus(major_radius=1.0, minor_radius=0.35, major_sections=major, minor_sections=minor)
    v = t.vertices.copy()
    angle = np.arctan2(v[:, 1], v[:, 0])
    v[:, 2] *= 1 + 0.3 * np.sin(3 * angle)
    return trimesh.Trimesh(v, t.faces, process=False)


def mesh_of_size(n_vertices: int) -> trimesh.Trimesh:
    """A bumpy torus of about `n_vertices` vertices (any size)."""
    return bumpy_torus(n_vertices)
