"""What an untrusted mesh file is and what it may declare: its format, its header's sizes, the service's limits.

``check_mesh_file`` is the one entry point for an upload: the format from the extension and the content (archives
and contradictions refused, ``detect_format``), then the sizes the file declares (``check_declared_sizes``).

Every mesh format but OBJ states its sizes up front (OFF/PLY headers, binary STL's triangle count, glTF's
accessors and buffers). A hostile file can declare far more than it holds -- a GLB claiming a 4 GB buffer,
a PLY claiming 10^9 vertices -- and a parser that trusts the header allocates for the claim. These checks read
only headers and the glTF JSON, compare the claims with the limits and with the bytes actually present, and
raise ``PayloadTooLarge`` (413), ``UnsupportedFormat`` (415) or ``InvalidInput`` (422) with the numbers in the
message. The exact counts are checked again after parsing (``check_counts``, from
``app.services.compute.validate_mesh``). The core keeps what ``load_mesh`` needs itself (``SUPPORTED_FORMATS``,
``sniff_format`` in ``sparseshape.mesh``).
"""

from __future__ import annotations

import json
import os
import re
import struct
from dataclasses import dataclass
from typing import Any

from app.errors import InvalidInput, PayloadTooLarge, UnsupportedFormat

# Magic numbers of containers we never open: the service takes mesh files, not archives to unpack.
ARCHIVE_MAGIC = {
    b"PK\x03\x04": "ZIP",
    b"PK\x05\x06": "ZIP",
    b"\x1f\x8b": "gzip",
    b"BZh": "bzip2",
    b"\xfd7zXZ\x00": "xz",
    b"7z\xbc\xaf\x27\x1c": "7z",
    b"\x28\xb5\x2f\xfd": "zstd",
    b"Rar!": "RAR",
}
# glTF extensions that mean "the geometry is compressed": trimesh cannot read them, and decoding is where a
# small file becomes a huge mesh.
COMPRESSION_EXTENSIONS = frozenset(
    {"KHR_draco_mesh_compression", "EXT_meshopt_compression", "KHR_meshopt_compression"}
)
_GLB_JSON, _GLB_BIN = 0x4E4F534A, 0x004E4942
_COMPONENT_BYTES = {5120: 1, 5121: 1, 5122: 2, 5123: 2, 5125: 4, 5126: 4}
_TYPE_COMPONENTS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_MAX_GLTF_JSON = 16 * 1024 * 1024
_MAX_GLTF_NODES = 10_000
# Formats a file announces by a signature at its start; a different extension is then a mistake or a trick.
_SIGNED_FORMATS = frozenset({"glb", "ply", "off", "gltf"})
_TEXT_FORMATS = frozenset({"off", "obj", "gltf"})


@dataclass(frozen=True)
class MeshLimits:
    """The most vertices and faces a file may declare, and a parsed mesh may have; and ``vertex_budget``, the most
    vertices a query is described with (``SPARSESHAPE_VERTEX_BUDGET``, `sparseshape.budget`; 0: no budget). A
    mesh over ``max_vertices`` is refused, one between the two is simplified."""

    max_vertices: int
    max_faces: int
    vertex_budget: int = 0


def json_depth(text: str) -> int:
    """The deepest nesting of ``[``/``{`` in a JSON text, brackets inside strings ignored (no recursion)."""
    depth = deepest = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth -= 1
    return deepest


def archive_kind(data: bytes) -> str | None:
    """The archive/compression format ``data`` starts with, if any."""
    for magic, name in ARCHIVE_MAGIC.items():
        if data.startswith(magic):
            return name
    return None


def check_mesh_file(filename: str, data: bytes, limits: MeshLimits) -> str:
    """The format of an uploaded file whose declared sizes fit ``limits``; raises before any parser allocates."""
    fmt = detect_format(filename, data)
    check_declared_sizes(data, fmt, limits)
    return fmt


def detect_format(filename: str, data: bytes) -> str:
    """The mesh format from the extension and the content; ``UnsupportedFormat`` if unknown or at odds."""
    from sparseshape.mesh import SUPPORTED_FORMATS, sniff_format

    archive = archive_kind(data)
    if archive:
        raise UnsupportedFormat(
            f"the file is a {archive} archive; upload the mesh file itself ({', '.join(SUPPORTED_FORMATS)})"
        )
    extension = os.path.splitext(filename)[1].lstrip(".").lower()
    sniffed = sniff_format(data)
    if extension in SUPPORTED_FORMATS:
        if sniffed in _SIGNED_FORMATS and sniffed != extension:
            raise UnsupportedFormat(
                f"the content is {sniffed.upper()} but the file name says '.{extension}'; rename it or fix it"
            )
        if extension in _TEXT_FORMATS and b"\x00" in data[:4096]:
            raise InvalidInput(f"the file is named '.{extension}' (a text format) but holds binary data")
        return extension
    if sniffed in SUPPORTED_FORMATS:
        return sniffed
    shown = f"'.{extension}'" if extension else "(no extension, content not recognised)"
    raise UnsupportedFormat(f"unsupported mesh format {shown}; supported: {', '.join(SUPPORTED_FORMATS)}")


def check_declared_sizes(data: bytes, fmt: str, limits: MeshLimits) -> None:
    """Raise when the file's own header declares more than the limits allow or than the file holds."""
    checker = _CHECKERS.get(fmt)
    if checker is not None:
        checker(data, limits)


def check_counts(n_vertices: int, n_faces: int, limits: MeshLimits, *, stage: str) -> None:
    """``PayloadTooLarge`` past ``limits``; ``stage`` says where the counts come from (header, parsing)."""
    if n_vertices > limits.max_vertices:
        raise PayloadTooLarge(
            f"the mesh has {n_vertices} vertices {stage}; the limit is {limits.max_vertices}"
        )
    if n_faces > limits.max_faces:
        raise PayloadTooLarge(f"the mesh has {n_faces} faces {stage}; the limit is {limits.max_faces}")


def _claim_fits(count: int, min_bytes_each: int, available: int, what: str) -> None:
    if count * min_bytes_each > available:
        raise InvalidInput(
            f"the file declares {count} {what} but holds only {available} bytes (truncated or corrupt)"
        )


# ---- OFF -------------------------------------------------------------------------------------------------


def _check_off(data: bytes, limits: MeshLimits) -> None:
    tokens: list[bytes] = []
    for line in data[:65536].splitlines():
        line = line.split(b"#", 1)[0].strip()
        if not line:
            continue
        tokens.extend(line.split())
        if len(tokens) >= 4:
            break
    if tokens and tokens[0].upper().endswith(b"OFF"):
        tokens = tokens[1:]
    if len(tokens) < 2:
        return  # let the parser explain what is wrong
    try:
        n_vertices, n_faces = int(tokens[0]), int(tokens[1])
    except ValueError:
        raise InvalidInput(f"the OFF header's counts are not integers: {tokens[:3]!r}") from None
    if n_vertices < 0 or n_faces < 0:
        raise InvalidInput(f"the OFF header declares negative counts ({n_vertices}, {n_faces})")
    check_counts(n_vertices, n_faces, limits, stage="declared in the OFF header")
    _claim_fits(n_vertices, 6, len(data), "vertices")  # "0 0 0\n" is the shortest vertex line
    _claim_fits(n_faces, 8, len(data), "faces")  # "3 0 1 2\n"


# ---- PLY -------------------------------------------------------------------------------------------------

_PLY_ELEMENT = re.compile(rb"^element\s+(\S+)\s+(-?\d+)\s*$")


def _check_ply(data: bytes, limits: MeshLimits) -> None:
    end = data.find(b"end_header")
    if end < 0:
        if len(data) > 65536:
            raise InvalidInput("the PLY header has no end_header within the first 64 KiB")
        raise InvalidInput("the PLY file is truncated: no end_header")
    counts: dict[bytes, int] = {}
    for line in data[:end].splitlines():
        match = _PLY_ELEMENT.match(line.strip())
        if match:
            counts[match.group(1)] = int(match.group(2))
    n_vertices, n_faces = counts.get(b"vertex", 0), counts.get(b"face", 0)
    if n_vertices < 0 or n_faces < 0:
        raise InvalidInput(f"the PLY header declares negative counts ({n_vertices}, {n_faces})")
    check_counts(n_vertices, n_faces, limits, stage="declared in the PLY header")
    body = len(data) - end
    _claim_fits(n_vertices, 3, body, "vertices")
    _claim_fits(n_faces, 4, body, "faces")


# ---- STL -------------------------------------------------------------------------------------------------


def _check_stl(data: bytes, limits: MeshLimits) -> None:
    if data.lstrip()[:5].lower() == b"solid" and b"facet" in data[:4096]:
        n_faces = data.count(b"facet normal")
    elif len(data) >= 84:
        n_faces = int.from_bytes(data[80:84], "little")
        expected = 84 + 50 * n_faces
        if len(data) < expected:
            raise InvalidInput(
                f"the binary STL declares {n_faces} triangles ({expected} bytes) but holds {len(data)} bytes"
            )
    else:
        raise InvalidInput(f"the STL file is truncated ({len(data)} bytes; a binary STL needs at least 84)")
    # STL repeats each corner, so the vertex limit applies after merging (in validate_mesh)
    check_counts(0, n_faces, limits, stage="declared in the STL file")


# ---- glTF / GLB ------------------------------------------------------------------------------------------


def _check_glb(data: bytes, limits: MeshLimits) -> None:
    if len(data) < 20:
        raise InvalidInput(f"the GLB file is truncated ({len(data)} bytes; the header alone is 20)")
    magic, version, length = struct.unpack_from("<4sII", data, 0)
    if magic != b"glTF":
        raise InvalidInput("the GLB file does not start with the 'glTF' magic")
    if version != 2:
        raise UnsupportedFormat(f"GLB version {version} is not supported (only 2)")
    if length != len(data):
        raise InvalidInput(f"the GLB header declares {length} bytes but the file has {len(data)}")
    json_length, json_type = struct.unpack_from("<II", data, 12)
    if json_type != _GLB_JSON or 20 + json_length > len(data):
        raise InvalidInput(f"the GLB JSON chunk ({json_length} bytes) does not fit in the file")
    if json_length > _MAX_GLTF_JSON:
        raise PayloadTooLarge(f"the GLB JSON chunk is {json_length} bytes; the limit is {_MAX_GLTF_JSON}")
    binary = 0
    offset = 20 + json_length + (-json_length % 4)
    if offset + 8 <= len(data):
        bin_length, bin_type = struct.unpack_from("<II", data, offset)
        if bin_type == _GLB_BIN:
            if offset + 8 + bin_length > len(data):
                raise InvalidInput(
                    f"the GLB binary chunk declares {bin_length} bytes but only "
                    f"{len(data) - offset - 8} follow"
                )
            binary = bin_length
    _check_gltf_document(_gltf_json(data[20 : 20 + json_length]), limits, glb_binary=binary)


def _check_gltf(data: bytes, limits: MeshLimits) -> None:
    if len(data) > _MAX_GLTF_JSON * 8:  # data: URIs inflate 4/3; anything larger is not a plausible upload
        raise PayloadTooLarge(f"the glTF file is {len(data)} bytes; the limit is {_MAX_GLTF_JSON * 8}")
    _check_gltf_document(_gltf_json(data), limits, glb_binary=None)


def _gltf_json(raw: bytes) -> dict[str, Any]:
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise InvalidInput("the glTF JSON is not UTF-8") from None
    if json_depth(text) > 64:
        raise InvalidInput("the glTF JSON is nested more than 64 levels deep")
    try:
        document = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise InvalidInput(f"the glTF JSON is invalid: {exc}") from None
    if not isinstance(document, dict):
        raise InvalidInput("the glTF JSON is not an object")
    return document


def _list(document: dict[str, Any], key: str) -> list[Any]:
    value = document.get(key, [])
    if not isinstance(value, list):
        raise InvalidInput(f"glTF '{key}' must be a list")
    return value


def _int(value: Any, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise InvalidInput(f"glTF {what} must be a non-negative integer, got {value!r}")
    return value


def _check_gltf_document(document: dict[str, Any], limits: MeshLimits, *, glb_binary: int | None) -> None:
    required = document.get("extensionsRequired") or []
    compressed = sorted(COMPRESSION_EXTENSIONS.intersection(required if isinstance(required, list) else []))
    if compressed:
        raise UnsupportedFormat(f"compressed glTF geometry ({', '.join(compressed)}) is not supported")
    buffer_sizes = []
    for i, buffer in enumerate(_list(document, "buffers")):
        if not isinstance(buffer, dict):
            raise InvalidInput(f"glTF buffer {i} is not an object")
        declared = _int(buffer.get("byteLength", 0), f"buffers[{i}].byteLength")
        uri = buffer.get("uri")
        if uri is None:
            if glb_binary is None or i != 0:
                raise InvalidInput(f"glTF buffer {i} has no uri and is not the GLB binary chunk")
            available = glb_binary
        elif isinstance(uri, str) and uri.startswith("data:"):
            available = (len(uri) - uri.find(",") - 1) * 3 // 4
        else:  # a path or URL: the server never opens files or URLs named by a client
            raise InvalidInput(f"glTF buffer {i} refers to an external resource; embed it (GLB or data: URI)")
        if declared > available:
            raise InvalidInput(f"glTF buffer {i} declares {declared} bytes but only {available} are present")
        buffer_sizes.append(declared)
    for i, image in enumerate(_list(document, "images")):
        uri = image.get("uri") if isinstance(image, dict) else None
        if isinstance(uri, str) and not uri.startswith("data:"):
            raise InvalidInput(f"glTF image {i} refers to an external resource")
    views = _list(document, "bufferViews")
    for i, view in enumerate(views):
        if not isinstance(view, dict):
            raise InvalidInput(f"glTF bufferView {i} is not an object")
        buffer = _int(view.get("buffer", -1), f"bufferViews[{i}].buffer")
        end = _int(view.get("byteOffset", 0), "byteOffset") + _int(view.get("byteLength", 0), "byteLength")
        if buffer >= len(buffer_sizes) or end > buffer_sizes[buffer]:
            raise InvalidInput(f"glTF bufferView {i} reaches past the end of its buffer")
    accessors = _list(document, "accessors")
    for i, accessor in enumerate(accessors):
        if not isinstance(accessor, dict):
            raise InvalidInput(f"glTF accessor {i} is not an object")
        count = _int(accessor.get("count", 0), f"accessors[{i}].count")
        size = _COMPONENT_BYTES.get(accessor.get("componentType") or 0, 4)
        size *= _TYPE_COMPONENTS.get(str(accessor.get("type")), 1)
        view = accessor.get("bufferView")
        if view is not None:
            view = _int(view, f"accessors[{i}].bufferView")
            if view >= len(views):
                raise InvalidInput(f"glTF accessor {i} names a missing bufferView")
            _claim_fits(count, size, _int(views[view].get("byteLength", 0), "byteLength"), "accessor items")
        elif count > limits.max_vertices * 3:  # a sparse/implicit accessor would be zero-filled at this size
            raise PayloadTooLarge(f"glTF accessor {i} declares {count} items without data")
    _check_gltf_totals(document, accessors, limits)


def _check_gltf_totals(document: dict[str, Any], accessors: list[Any], limits: MeshLimits) -> None:
    """Vertices and faces summed over every node instance (loading flattens the scene, instances included)."""
    per_mesh: list[tuple[int, int]] = []
    for mesh in _list(document, "meshes"):
        vertices = faces = 0
        for primitive in (mesh.get("primitives") or []) if isinstance(mesh, dict) else []:
            if not isinstance(primitive, dict):
                continue
            attributes = primitive.get("attributes") or {}
            position = attributes.get("POSITION") if isinstance(attributes, dict) else None
            n = _accessor_count(accessors, position)
            vertices += n
            indices = primitive.get("indices")
            faces += (_accessor_count(accessors, indices) if indices is not None else n) // 3
        per_mesh.append((vertices, faces))
    nodes = _list(document, "nodes")
    if len(nodes) > _MAX_GLTF_NODES:
        raise PayloadTooLarge(f"the glTF scene has {len(nodes)} nodes; the limit is {_MAX_GLTF_NODES}")
    instanced = [n.get("mesh") for n in nodes if isinstance(n, dict) and n.get("mesh") is not None]
    if not instanced:  # no scene graph: every mesh once
        instanced = list(range(len(per_mesh)))
    total_vertices = total_faces = 0
    for mesh_index in instanced:
        if not isinstance(mesh_index, int) or not 0 <= mesh_index < len(per_mesh):
            raise InvalidInput(f"a glTF node names mesh {mesh_index!r}, which does not exist")
        total_vertices += per_mesh[mesh_index][0]
        total_faces += per_mesh[mesh_index][1]
    check_counts(total_vertices, total_faces, limits, stage="declared in the glTF scene")


def _accessor_count(accessors: list[Any], index: Any) -> int:
    if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < len(accessors):
        raise InvalidInput(f"a glTF primitive names accessor {index!r}, which does not exist")
    return _int(accessors[index].get("count", 0), "accessor count")


# ---- OBJ -------------------------------------------------------------------------------------------------


def _check_obj(data: bytes, limits: MeshLimits) -> None:
    # no header: count the vertex and face lines (C-speed byte counts; polygons triangulate to more faces,
    # which the exact check after parsing catches)
    n_vertices = data.count(b"\nv ") + data.startswith(b"v ")
    n_faces = data.count(b"\nf ") + data.startswith(b"f ")
    check_counts(n_vertices, n_faces, limits, stage="in the OBJ file")


_CHECKERS = {
    "off": _check_off,
    "ply": _check_ply,
    "stl": _check_stl,
    "glb": _check_glb,
    "gltf": _check_gltf,
    "obj": _check_obj,
}
