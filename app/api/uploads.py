"""Reading a multipart upload within the size limit and deciding its mesh format (415 when unknown)."""

from __future__ import annotations

import json
import os
from typing import Any

from fastapi import UploadFile

from app.errors import InvalidInput, PayloadTooLarge, UnsupportedFormat

_CHUNK = 1 << 20


def read_upload(file: UploadFile, max_bytes: int) -> bytes:
    """The upload's bytes; ``PayloadTooLarge`` past ``max_bytes`` (checked first when the size is known)."""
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
    if not data:
        raise InvalidInput("the file is empty")
    return data


def safe_filename(filename: str | None) -> str:
    """The client's file name reduced to its last component (it is only ever stored, never used as a path)."""
    name = os.path.basename((filename or "").replace("\\", "/")).strip()
    name = "".join(ch for ch in name if ch.isprintable())[:255]
    return name or "upload"


def detect_format(filename: str, data: bytes) -> str:
    """The mesh format from the extension, else the content; ``UnsupportedFormat`` when neither is known."""
    from sparseshape.mesh import SUPPORTED_FORMATS, sniff_format

    extension = os.path.splitext(filename)[1].lstrip(".").lower()
    if extension in SUPPORTED_FORMATS:
        return extension
    sniffed = sniff_format(data)
    if sniffed in SUPPORTED_FORMATS:
        return sniffed
    shown = f"'.{extension}'" if extension else "(no extension, content not recognised)"
    raise UnsupportedFormat(f"unsupported mesh format {shown}; supported: {', '.join(SUPPORTED_FORMATS)}")


def parse_metadata(text: str | None, max_bytes: int) -> dict[str, Any]:
    if text is None or not text.strip():
        return {}
    if len(text.encode()) > max_bytes:
        raise InvalidInput(f"metadata is larger than {max_bytes} bytes")
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InvalidInput(f"metadata is not valid JSON: {exc.msg} at position {exc.pos}") from None
    if not isinstance(value, dict):
        raise InvalidInput(f"metadata must be a JSON object, got {type(value).__name__}")
    return value
