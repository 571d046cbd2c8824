"""Validation at the boundary: the upload's size and file name, metadata, text fields, ``top_k``, and the fields
of a shape update (``PATCH /v1/shapes/{id}``), held to the same rules as an upload's.

Every rejection is an ``AppError`` (413 or 422) whose message names the value and the limit. What the file itself
is and may declare (format, header sizes) is ``app.mesh_files``'s.
"""

from __future__ import annotations

import json
import unicodedata
from typing import Any

from fastapi import UploadFile

from app.errors import InvalidInput, PayloadTooLarge
from app.mesh_files import json_depth

_CHUNK = 1 << 20


def read_upload(file: UploadFile, max_bytes: int) -> bytes:
    """The upload's bytes; ``PayloadTooLarge`` past ``max_bytes``.

    The request body itself is capped while it streams in (``app.main``: declared Content-Length first, then
    Starlette's ``max_body_size`` on the bytes received, chunked bodies included), so at most ``max_bytes``
    plus the multipart overhead is ever spooled; this checks the file part alone.
    """
    if file.size is not None and file.size > max_bytes:
        raise PayloadTooLarge(f"the file is {file.size} bytes; the limit is {max_bytes}")
    parts: list[bytes] = []
    total = 0
    while chunk := file.file.read(_CHUNK):
        total += len(chunk)
        if total > max_bytes:
            raise PayloadTooLarge(f"the file is larger than the limit of {max_bytes} bytes")
        parts.append(chunk)
    data = b"".join(parts)
    if not data.strip():
        raise InvalidInput("the file is empty")
    return data


def read_mesh_upload(file: UploadFile, max_bytes: int) -> tuple[bytes, str]:
    """The upload's bytes (``read_upload``) and its file name made harmless (``safe_filename``)."""
    return read_upload(file, max_bytes), safe_filename(file.filename)


def safe_filename(filename: str | None) -> str:
    """The client's file name as a harmless label: last path component, printable, no leading dots, <= 255.

    It is only ever stored and echoed (quoted) in Content-Disposition; blobs are named by their SHA-256, so no
    path from a client reaches the filesystem.
    """
    name = unicodedata.normalize("NFC", (filename or "").replace("\\", "/"))
    name = name.rsplit("/", 1)[-1]
    name = "".join(ch for ch in name if ch.isprintable() and ch not in '"<>|*?:').strip()
    name = name.lstrip(".").strip()
    return name[:255] or "upload"


def _reject_constant(name: str) -> None:
    raise InvalidInput(f"metadata may not contain {name} (not valid JSON)")


def _finite_float(text: str) -> float:
    value = float(text)
    if value != value or value in (float("inf"), float("-inf")):
        raise InvalidInput(f"metadata number {text[:40]} is out of range")
    return value


def parse_metadata(text: str | None, max_bytes: int, max_depth: int) -> dict[str, Any]:
    """The metadata form field: a JSON object of at most ``max_bytes`` and ``max_depth`` levels, no NUL."""
    if text is None or not text.strip():
        return {}
    size = len(text.encode("utf-8", errors="surrogatepass"))
    if size > max_bytes:
        raise InvalidInput(f"metadata is {size} bytes; the limit is {max_bytes}")
    depth = json_depth(text)  # before json.loads, whose recursion a deep enough text exhausts
    if depth > max_depth:
        raise InvalidInput(f"metadata is nested {depth} levels deep; the limit is {max_depth}")
    try:
        value = json.loads(text, parse_constant=_reject_constant, parse_float=_finite_float)
    except json.JSONDecodeError as exc:
        raise InvalidInput(f"metadata is not valid JSON: {exc.msg} at position {exc.pos}") from None
    except ValueError as exc:  # e.g. an integer beyond Python's 4300-digit conversion limit
        raise InvalidInput(f"metadata is not acceptable JSON: {exc}") from None
    if not isinstance(value, dict):
        raise InvalidInput(f"metadata must be a JSON object, got {type(value).__name__}")
    _check_strings(value)
    return value


def _check_strings(value: Any) -> None:
    # PostgreSQL text cannot hold NUL, and a lone surrogate ("\ud800") cannot be encoded as UTF-8
    stack = [value]
    while stack:
        item = stack.pop()
        if isinstance(item, dict):
            stack.extend(item.keys())
            stack.extend(item.values())
        elif isinstance(item, list):
            stack.extend(item)
        elif isinstance(item, str):
            if "\x00" in item:
                raise InvalidInput("metadata may not contain NUL characters")
            try:
                item.encode("utf-8")
            except UnicodeEncodeError:
                raise InvalidInput("metadata contains unpaired UTF-16 surrogates") from None


def validated_update(fields: dict[str, Any], max_metadata_bytes: int, max_metadata_depth: int) -> dict[str, Any]:
    """The fields of a ``PATCH /v1/shapes/{id}`` body, checked as an upload's form fields are.

    ``name`` must be non-empty; ``label`` ``null``/``""`` means none; ``metadata`` ``null`` means ``{}``, and is
    held to the same size, depth and content limits as an upload's (measured on its compact JSON text).
    """
    if not fields:
        raise InvalidInput("nothing to change: give at least one of name, label, metadata")
    checked: dict[str, Any] = {}
    if "name" in fields:
        name = clean_text(fields["name"], "name")
        if not name or not name.strip():
            raise InvalidInput("name may not be empty or null")
        checked["name"] = name
    if "label" in fields:
        checked["label"] = clean_text(fields["label"], "label") or None
    if "metadata" in fields:
        metadata = fields["metadata"] or {}
        depth = _object_depth(metadata)  # before serialising it: json.dumps recurses
        if depth > max_metadata_depth:
            raise InvalidInput(f"metadata is nested {depth} levels deep; the limit is {max_metadata_depth}")
        text = json.dumps(metadata, ensure_ascii=False, separators=(",", ":"))  # NaN kept: parse_metadata refuses it
        checked["metadata"] = parse_metadata(text, max_metadata_bytes, max_metadata_depth)
    return checked


def _object_depth(value: Any) -> int:
    """The nesting depth of dicts and lists in a decoded JSON value (as ``json_depth`` counts its text)."""
    deepest = 0
    stack = [(value, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, dict | list):
            deepest = max(deepest, depth)
            stack.extend((child, depth + 1) for child in (item.values() if isinstance(item, dict) else item))
    return deepest


def clean_text(value: str | None, field: str, max_length: int = 255) -> str | None:
    """A short text field (name, label): no control characters or surrogates, at most ``max_length``."""
    if value is None:
        return None
    if len(value) > max_length:
        raise InvalidInput(f"{field} is {len(value)} characters; the limit is {max_length}")
    bad = next((ch for ch in value if unicodedata.category(ch) in ("Cc", "Cs")), None)
    if bad is not None:
        raise InvalidInput(f"{field} contains the control character U+{ord(bad):04X}")
    return value


def check_top_k(value: int, maximum: int) -> int:
    """``top_k`` of a search: between 1 and ``maximum`` (``SPARSESHAPE_TOP_K_MAX``)."""
    if not 1 <= value <= maximum:
        raise InvalidInput(f"top_k must be between 1 and {maximum}, got {value}")
    return value
