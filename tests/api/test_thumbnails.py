"""Thumbnails: a PNG of the requested size, something drawn, bad input refused."""

import io

import numpy as np
import pytest
import trimesh
from PIL import Image

from app.thumbnails import render_thumbnail


def _image(png: bytes) -> np.ndarray:
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGBA"))


@pytest.mark.parametrize("size", [64, 256])
def test_png_of_requested_size_with_shaded_content(size):
    mesh = trimesh.creation.torus(1.0, 0.35)
    pixels = _image(render_thumbnail(mesh.vertices, mesh.faces, size=size))
    assert pixels.shape == (size, size, 4)
    drawn = pixels[..., 3] > 0
    assert 0.1 < drawn.mean() < 0.9  # the shape fills part of the frame, not none and not all of it
    assert pixels[..., :3][drawn].std(axis=0).max() > 5  # shaded, not a flat silhouette
    assert not drawn[0].any() and not drawn[-1].any()  # centred with a margin, transparent corners


def test_same_input_same_bytes():
    mesh = trimesh.creation.capsule(height=2.0, radius=0.5)
    assert render_thumbnail(mesh.vertices, mesh.faces) == render_thumbnail(mesh.vertices, mesh.faces)


def test_open_mesh_and_tiny_scale_are_drawn():
    mesh = trimesh.creation.icosphere(subdivisions=3)
    half = mesh.faces[mesh.triangles_center[:, 0] > 0]  # a partial shape: one hemisphere, open boundary
    pixels = _image(render_thumbnail(mesh.vertices * 1e-4 + 5.0, half, size=128))
    assert (pixels[..., 3] > 0).mean() > 0.1


def test_large_meshes_are_drawn():
    # speed is a benchmark matter, not a test assertion; here only that big meshes still draw a full shape
    mesh = trimesh.creation.icosphere(subdivisions=6)  # 81,920 faces: simplified before painting
    small = trimesh.creation.torus(1.0, 0.3, major_sections=128, minor_sections=40)  # 10,240 faces
    for m in (small, mesh):
        pixels = _image(render_thumbnail(m.vertices, m.faces))
        assert (pixels[..., 3] > 0).mean() > 0.3


@pytest.mark.parametrize(
    ("vertices", "faces", "message"),
    [
        (np.zeros((4, 2)), np.array([[0, 1, 2]]), "vertices"),
        (np.zeros((4, 3)), np.array([[0, 1, 4]]), r"\[0, 4\)"),
        (np.zeros((4, 3)), np.array([[0.0, 1.0, 2.0]]), "integer"),
        (np.full((4, 3), np.nan), np.array([[0, 1, 2]]), "finite"),
        (np.zeros((4, 3)), np.zeros((0, 3), dtype=int), "faces"),
    ],
)
def test_bad_input_is_refused_with_the_value_in_the_message(vertices, faces, message):
    with pytest.raises(ValueError, match=message):
        render_thumbnail(vertices, faces)


def test_winding_does_not_matter():
    mesh = trimesh.creation.capsule(height=2.0, radius=0.5)
    inverted = mesh.copy()
    inverted.invert()  # inward-facing normals: the far side must still be the one culled
    a = _image(render_thumbnail(mesh.vertices, mesh.faces))[..., 3] > 0
    b = _image(render_thumbnail(inverted.vertices, inverted.faces))[..., 3] > 0
    assert (a != b).mean() < 0.01
