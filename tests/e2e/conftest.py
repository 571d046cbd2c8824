"""End-to-end fixtures: one live service (uvicorn + a worker) per test module, and Debian's headless Chromium.

The service comes from ``tests/conftest.py`` (``make_settings`` + ``start_service``), module-scoped here so a
module's tests share one server and its described shapes.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from app.settings import Settings
from tests.conftest import LiveService, mesh_bytes, start_service

ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = ROOT / "artifacts"
CHROMIUM = os.environ.get("SPARSESHAPE_CHROMIUM", "/usr/bin/chromium")
# Software WebGL (SwiftShader through ANGLE): CI machines have no GPU; without these the canvas stays empty.
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--use-angle=swiftshader",
    "--use-gl=angle",
    "--enable-unsafe-swiftshader",
    "--ignore-gpu-blocklist",
]


@pytest.fixture(scope="module")
def e2e_service(make_settings: Callable[..., Settings]) -> Iterator[LiveService]:
    """A live API with one worker on a fresh SQLite database, for the whole module."""
    service = start_service(make_settings("sqlite"), workers=1)
    try:
        yield service
    finally:
        service.stop()


@pytest.fixture(scope="session")
def chromium_path() -> str:
    """The Chromium binary. Missing: a failure on CI (CI=true), a skip with the reason elsewhere."""
    path = CHROMIUM if os.path.isfile(CHROMIUM) else shutil.which("chromium")
    if path:
        return path
    reason = (
        f"Chromium not found at {CHROMIUM}: apt-get install -y chromium chromium-driver (or `make browser`)"
    )
    if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
        pytest.fail(reason)
    pytest.skip(reason)


def write_mesh(directory: Path, name: str, kind: str, variant: int = 0, fmt: str = "off") -> Path:
    """``tests.conftest.mesh_bytes`` written to ``directory/name.fmt``."""
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{name}.{fmt}"
    path.write_bytes(mesh_bytes(kind, variant, fmt))
    return path
