"""The client sends raw bytes under a name without an extension (``sparseshape_client.UNNAMED_QUERY``); the API
then tells the format from the content, for every format the client's ``search(bytes)`` may be given."""

from __future__ import annotations

import pytest
import trimesh

from app.mesh_files import detect_format
from sparseshape_client import UNNAMED_QUERY


@pytest.mark.parametrize("fmt", ["off", "obj", "ply", "stl", "glb"])
def test_the_unnamed_query_name_lets_the_api_sniff_every_format(fmt):
    exported = trimesh.creation.icosphere(subdivisions=2).export(file_type=fmt)
    data = exported.encode() if isinstance(exported, str) else exported
    assert "." not in UNNAMED_QUERY
    assert detect_format(UNNAMED_QUERY, data) == fmt
