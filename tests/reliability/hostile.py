"""A corpus of malformed and hostile uploads, all generated here (nothing read from disk).

``CORPUS`` is a list of ``Case``: a name, the upload (file name, bytes, extra form fields), and what is
acceptable: ``"reject"`` (a 4xx at upload) or ``"any"`` (a 4xx, or accepted and then ``ready`` or
``failed`` with a reason -- for inputs a careful server may legitimately repair, such as a soup or a fan).
"""

from __future__ import annotations

import gzip
import io
import json
import struct
import zipfile
from dataclasses import dataclass, field

import numpy as np

from tests.conftest import mesh_bytes, procedural_mesh

MAX_UPLOAD = 8 * 1024 * 1024  # the hostile service's limit: big enough for the 10^6-vertex file to be parsed


@dataclass
class Case:
    name: str
    filename: str
    data: bytes
    expect: str = "reject"  # reject | any
    form: dict[str, str] = field(default_factory=dict)


def off(vertices, faces, header: str | None = None) -> bytes:
    lines = [header or f"OFF\n{len(vertices)} {len(faces)} 0"]
    lines += [" ".join(repr(float(c)) if not isinstance(c, str) else c for c in v) for v in vertices]
    lines += ["3 " + " ".join(str(i) for i in f) for f in faces]
    return ("\n".join(lines) + "\n").encode()


def sphere_arrays(variant: int = 0) -> tuple[np.ndarray, np.ndarray]:
    mesh = procedural_mesh("sphere", variant)
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def ply_binary(vertices: np.ndarray, faces: np.ndarray, declared_vertices: int | None = None) -> bytes:
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {declared_vertices if declared_vertices is not None else len(vertices)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode()
    body = np.asarray(vertices, dtype="<f4").tobytes()
    for f in faces:
        body += struct.pack("<B3i", 3, *map(int, f))
    return header + body


def stl_binary(triangles: np.ndarray, declared: int | None = None) -> bytes:
    count = declared if declared is not None else len(triangles)
    out = b"\0" * 80 + struct.pack("<I", count)
    for tri in triangles:
        out += struct.pack("<12fH", 0, 0, 0, *np.asarray(tri, dtype=float).ravel(), 0)
    return out


def glb(
    document: dict,
    binary: bytes = b"",
    *,
    declared_length: int | None = None,
    bin_length: int | None = None,
    version: int = 2,
) -> bytes:
    text = json.dumps(document).encode()
    text += b" " * (-len(text) % 4)
    chunks = struct.pack("<II", len(text), 0x4E4F534A) + text
    if binary or bin_length is not None:
        padded = binary + b"\0" * (-len(binary) % 4)
        chunks += struct.pack("<II", bin_length if bin_length is not None else len(padded), 0x004E4942) + padded
    total = 12 + len(chunks)
    return struct.pack("<4sII", b"glTF", version, declared_length if declared_length is not None else total) + chunks


def triangle_gltf(byte_length: int = 36 + 6, count: int = 3, nodes: int = 1, extra: dict | None = None) -> dict:
    document = {
        "asset": {"version": "2.0"},
        "buffers": [{"byteLength": byte_length}],
        "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": 36},
            {"buffer": 0, "byteOffset": 36, "byteLength": 6},
        ],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": count, "type": "VEC3"},
            {"bufferView": 1, "componentType": 5123, "count": 3, "type": "SCALAR"},
        ],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]}],
        "nodes": [{"mesh": 0} for _ in range(nodes)],
        "scenes": [{"nodes": list(range(nodes))}],
    }
    document.update(extra or {})
    return document


TRIANGLE_BIN = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype="<f4").tobytes() + np.array([0, 1, 2], "<u2").tobytes()


def _corpus() -> list[Case]:
    rng = np.random.default_rng(7)
    vertices, faces = sphere_arrays()
    good_off = mesh_bytes("sphere", 0)
    cases: list[Case] = []
    add = cases.append

    # ---- OFF
    add(Case("off truncated mid-vertices", "t.off", good_off[: len(good_off) // 3]))
    add(Case("off header only", "h.off", b"OFF\n"))
    add(Case("off wrong magic", "w.off", good_off.replace(b"OFF", b"OFX", 1)))
    add(Case("off all NaN coordinates", "nan.off", off([["nan"] * 3] * len(vertices), faces)))
    add(Case("off all Inf coordinates", "inf.off", off([["inf", "-inf", "inf"]] * len(vertices), faces)))
    add(Case("off 1e308 coordinates", "big.off", off(np.full_like(vertices, 1e308), faces)))
    nan_some = vertices.copy()
    nan_some[:5] = np.nan
    add(Case("off some NaN vertices (repairable)", "nan5.off", off(nan_some, faces), expect="any"))
    add(Case("off face index out of range", "oor.off", off(vertices, np.vstack([faces, [[0, 1, 10**6]]]))))
    add(Case("off negative face index", "neg.off", off(vertices, np.vstack([faces, [[0, -5, 1]]]))))
    add(Case("off zero faces", "zf.off", off(vertices, np.zeros((0, 3), int))))
    add(Case("off one vertex", "one.off", b"OFF\n1 1 0\n0 0 0\n3 0 0 0\n"))
    add(Case("off all vertices at one point", "pt.off", off(np.zeros((50, 3)), [[i, i + 1, i + 2] for i in range(48)])))
    dup = b"OFF\n1000000 1 0\n" + b"0 0 0\n" * 1_000_000 + b"3 0 1 2\n"
    add(Case("off 10^6 duplicate vertices", "dup.off", dup))
    dup_under = b"OFF\n400000 2 0\n" + b"1 2 3\n" * 400_000 + b"3 0 1 2\n3 1 2 3\n"
    add(Case("off 4x10^5 duplicate vertices (under the limit)", "dup4.off", dup_under))
    add(Case("off declares 10^9 vertices", "huge.off", b"OFF\n999999999 999999999 0\n0 0 0\n"))
    add(Case("off negative counts", "negc.off", b"OFF\n-3 -1 0\n0 0 0\n"))
    add(Case("off non-integer counts", "nic.off", b"OFF\nthree one zero\n0 0 0\n"))
    add(
        Case(
            "off tetrahedron (too few vertices)",
            "tet.off",
            off([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]),
        )
    )
    fan_v = [[0, 0, 0], [0, 0, 1]] + [[np.cos(a), np.sin(a), 0.5] for a in np.linspace(0, 6, 30)]
    fan_f = [[0, 1, i] for i in range(2, 32)]
    add(Case("off non-manifold fan (30 faces on one edge)", "fan.off", off(fan_v, fan_f), expect="any"))
    soup = rng.normal(size=(600, 3))
    add(Case("off self-intersecting soup", "soup.off", off(soup, np.arange(600).reshape(200, 3)), expect="any"))
    a, b = procedural_mesh("sphere", 0), procedural_mesh("torus", 0)
    both_v = np.vstack([a.vertices, b.vertices * 0.8])
    both_f = np.vstack([a.faces, b.faces + len(a.vertices)])
    add(Case("off two interpenetrating shapes", "inter.off", off(both_v, both_f), expect="any"))

    # ---- OBJ
    good_obj = mesh_bytes("torus", 0, "obj")
    add(Case("obj truncated to vertices only", "t.obj", good_obj[: good_obj.index(b"\nf ")]))
    add(Case("obj face index out of range", "oor.obj", good_obj + b"f 1 2 99999\n", expect="any"))
    add(Case("obj negative indices beyond start", "neg.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf -1 -2 -999\n"))
    add(Case("obj NaN vertices", "nan.obj", b"v nan nan nan\nv nan 0 0\nv 0 nan 0\nf 1 2 3\n"))
    add(Case("obj 10^6 duplicate vertices", "dup.obj", b"v 0 0 0\n" * 1_000_000 + b"f 1 2 3\n"))

    # ---- PLY
    good_ply = ply_binary(vertices, faces)
    add(Case("ply binary truncated", "t.ply", good_ply[: len(good_ply) // 2]))
    add(Case("ply header without end_header", "h.ply", b"ply\nformat ascii 1.0\nelement vertex 3\n"))
    add(Case("ply declares 10^9 vertices", "huge.ply", ply_binary(vertices[:3], faces[:1], declared_vertices=10**9)))
    add(
        Case(
            "ply ascii face out of range",
            "oor.ply",
            b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
            b"element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n",
        )
    )

    # ---- STL
    tris = np.asarray(procedural_mesh("capsule", 0).triangles)
    good_stl = stl_binary(tris)
    add(Case("stl binary truncated", "t.stl", good_stl[: len(good_stl) - 77]))
    add(Case("stl declares 10^7 triangles", "huge.stl", stl_binary(tris[:10], declared=10**7)))
    add(Case("stl ascii truncated", "t2.stl", b"solid x\nfacet normal 0 0 0\nouter loop\nvertex 0 0 0\n"))
    add(Case("stl NaN vertices", "nan.stl", stl_binary(np.full((50, 3, 3), np.nan))))
    add(Case("stl shorter than its header", "s.stl", b"\0" * 40))

    # ---- GLB / glTF
    add(Case("glb huge declared buffer", "huge.glb", glb(triangle_gltf(byte_length=4_000_000_000), TRIANGLE_BIN)))
    add(Case("glb header length mismatch", "len.glb", glb(triangle_gltf(), TRIANGLE_BIN, declared_length=10**9)))
    add(Case("glb truncated", "t.glb", glb(triangle_gltf(), TRIANGLE_BIN)[:30]))
    add(
        Case(
            "glb garbage JSON chunk",
            "j.glb",
            b"glTF" + struct.pack("<II", 2, 40) + struct.pack("<II", 20, 0x4E4F534A) + b"{" * 20,
        )
    )
    add(Case("glb version 1", "v1.glb", glb(triangle_gltf(), TRIANGLE_BIN, version=1)))
    add(Case("glb accessor count 10^9", "acc.glb", glb(triangle_gltf(count=10**9), TRIANGLE_BIN)))
    add(Case("glb 20000 node instances", "inst.glb", glb(triangle_gltf(nodes=20_000), TRIANGLE_BIN)))
    add(
        Case(
            "glb draco-compressed",
            "draco.glb",
            glb(triangle_gltf(extra={"extensionsRequired": ["KHR_draco_mesh_compression"]}), TRIANGLE_BIN),
        )
    )
    add(
        Case(
            "glb binary chunk declares more than present",
            "bin.glb",
            glb(triangle_gltf(), TRIANGLE_BIN, bin_length=10**8),
        )
    )
    add(Case("glb 1-triangle mesh", "tri.glb", glb(triangle_gltf(), TRIANGLE_BIN)))
    ext = triangle_gltf(extra={"buffers": [{"byteLength": 42, "uri": "../../../../etc/passwd"}]})
    add(Case("gltf external path uri", "ext.gltf", json.dumps(ext).encode()))
    url = triangle_gltf(extra={"buffers": [{"byteLength": 42, "uri": "http://169.254.169.254/latest"}]})
    add(Case("gltf external URL uri", "url.gltf", json.dumps(url).encode()))
    add(Case("gltf invalid JSON", "bad.gltf", b'{"asset": {"version": "2.0"}, "buffers": ['))
    add(
        Case(
            "gltf nested 100000 deep",
            "deep.gltf",
            b'{"asset": {"version": "2.0"}, "x": ' + b"[" * 100_000 + b"]" * 100_000 + b"}",
        )
    )

    # ---- content vs name
    garbage = rng.integers(0, 256, 20_000, dtype=np.uint8).tobytes()
    for ext_name in ("obj", "off", "ply", "stl", "glb", "gltf"):
        add(Case(f"binary garbage named .{ext_name}", f"garbage.{ext_name}", garbage))
    zipped = io.BytesIO()
    with zipfile.ZipFile(zipped, "w", zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("bomb.obj", b"v 0 0 0\n" * 2_000_000)  # 16 MB inflated from a few KB
    add(Case("zip bomb named .obj", "bomb.obj", zipped.getvalue()))
    add(Case("gzip named .off", "g.off", gzip.compress(good_off)))
    add(Case("PLY content named .obj", "lie.obj", good_ply))
    add(Case("GLB content named .stl", "lie.stl", glb(triangle_gltf(), TRIANGLE_BIN)))
    add(Case("unknown extension with garbage", "x.exe", garbage))
    add(Case("empty file", "e.off", b""))
    add(Case("whitespace-only file", "w.obj", b"   \n\t\n"))

    # ---- form fields
    add(
        Case(
            "metadata nested 10000 deep",
            "m1.off",
            mesh_bytes("torus", 3),
            form={"metadata": '{"a":' + "[" * 10_000 + "]" * 10_000 + "}"},
        )
    )
    add(
        Case(
            "metadata nested 100 deep",
            "m8.off",
            mesh_bytes("torus", 13),
            form={"metadata": '{"a":' + "[" * 100 + "]" * 100 + "}"},
        )
    )
    add(Case("metadata not an object", "m2.off", mesh_bytes("torus", 4), form={"metadata": "[1, 2, 3]"}))
    add(Case("metadata with NaN", "m3.off", mesh_bytes("torus", 5), form={"metadata": '{"x": NaN}'}))
    add(Case("metadata with 1e400", "m4.off", mesh_bytes("torus", 6), form={"metadata": '{"x": 1e400}'}))
    add(Case("metadata with NUL", "m5.off", mesh_bytes("torus", 7), form={"metadata": '{"x": "a\\u0000b"}'}))
    add(
        Case(
            "metadata over 16 KiB", "m6.off", mesh_bytes("torus", 8), form={"metadata": json.dumps({"x": "y" * 20_000})}
        )
    )
    add(
        Case(
            "metadata with a 5000-digit integer",
            "m7.off",
            mesh_bytes("torus", 9),
            form={"metadata": '{"x": ' + "9" * 5000 + "}"},
        )
    )
    add(Case("name with NUL", "n1.off", mesh_bytes("torus", 10), form={"name": "a\x00b"}))
    add(Case("label with control characters", "n2.off", mesh_bytes("torus", 11), form={"label": "x\x1b[31m"}))
    add(Case("label of 10000 characters", "n3.off", mesh_bytes("torus", 12), form={"label": "L" * 10_000}))
    return cases


CORPUS = _corpus()

# Path-traversal and odd file names on valid meshes: accepted, stored as a harmless last component.
TRAVERSAL_NAMES = [
    "../../../../etc/passwd.off",
    "..\\..\\..\\windows\\system32\\evil.off",
    "/absolute/path/abs.off",
    "C:\\Users\\x\\drive.off",
    'quote"and;semi.off',
    "new\nline\r\n.off",
    "nul\x00byte.off",
    "ünïcödé-ファイル.off",
    ".hidden.off",
    "x" * 300 + ".off",
]
