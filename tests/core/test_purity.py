"""The numeric core stays pure: importing it loads no web, database or settings package."""

import subprocess
import sys

FORBIDDEN = ["fastapi", "starlette", "sqlalchemy", "alembic", "psycopg", "httpx", "pydantic_settings", "app",
             "workers", "uvicorn", "matplotlib", "typer", "rich"]


def test_importing_sparseshape_loads_no_service_package():
    code = (
        "import sys, sparseshape, sparseshape.incomplete, sparseshape.metrics, sparseshape.baselines\n"
        f"bad = [m for m in {FORBIDDEN!r} if m in sys.modules]\n"
        "print(','.join(bad))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "", f"sparseshape imported {result.stdout.strip()}"


def test_public_names_are_exported():
    import sparseshape

    for name in ["load_mesh", "describe", "describe_query", "distance", "score_many", "Params", "PRESETS",
                 "ShapeError", "InvalidMeshError", "SpectrumError"]:
        assert name in sparseshape.__all__
        assert getattr(sparseshape, name) is not None
