"""The Makefile, docker-compose.yml and Dockerfile as a newcomer uses them: `make run PORT=…` with runtime
dependencies only, `make test` with the extras, and a compose deployment that has no default API key."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from tests.conftest import ROOT


def make_dry_run(tmp_path: Path, *args: str) -> list[str]:
    """The commands ``make -n -B ARGS`` would run on a venv that does not exist yet (every step shown)."""
    if shutil.which("make") is None:
        pytest.skip("make is not installed")
    # run from `make test` too: a make inside make prints "Entering directory" lines and inherits its flags
    env = {k: v for k, v in os.environ.items() if k not in ("MAKEFLAGS", "MFLAGS", "MAKELEVEL", "MAKEOVERRIDES")}
    done = subprocess.run(
        ["make", "--no-print-directory", "-n", "-B", *args, f"VENV={tmp_path / 'venv'}"],
        cwd=ROOT, capture_output=True, text=True, env=env,
    )
    assert done.returncode == 0, done.stderr
    return done.stdout.splitlines()


def installs(commands: list[str]) -> list[str]:
    return [c for c in commands if "pip install" in c and "--upgrade pip" not in c]


def test_make_run_takes_a_port_and_installs_the_runtime_dependencies_only(tmp_path: Path):
    commands = make_dry_run(tmp_path, "run", "PORT=8100")
    assert commands[-1] == f"{tmp_path / 'venv'}/bin/sparseshape serve --host 127.0.0.1 --port 8100", commands
    assert installs(commands) and all("[" not in c for c in installs(commands)), installs(commands)
    assert not [c for c in commands if "npm" in c], commands  # the page's three.js is committed
    default = make_dry_run(tmp_path, "run")
    assert default[-1].endswith("serve --host 127.0.0.1 --port 8000"), default


def test_make_test_installs_the_test_bench_and_ray_extras(tmp_path: Path):
    commands = make_dry_run(tmp_path, "test")
    extras = [set(e.split(",")) for c in installs(commands) for e in re.findall(r"\.\[([^\]]*)\]", c)]
    assert any({"test", "bench", "ray"} <= e for e in extras), installs(commands)  # the Ray tests run in CI
    assert not [c for c in commands if "npm" in c], commands


def test_compose_has_no_default_api_key_and_refuses_to_start_without_one():
    text = (ROOT / "docker-compose.yml").read_text()
    assert "change-me" not in text
    references = re.findall(r"\$\{SPARSESHAPE_API_KEYS([^}]*)\}", text)
    # `${VAR:?message}`: compose stops with the message when VAR is unset or empty (`:-default` would fall back)
    assert references and all(r.startswith(":?") and len(r) > 2 for r in references), references
    services = yaml.safe_load(text)["services"]
    for name in ("api", "worker", "migrate"):
        assert "SPARSESHAPE_API_KEYS" in services[name]["environment"], name  # through the shared anchor


def test_compose_ray_profile_is_a_head_a_worker_and_an_api_pointed_at_them():
    services = yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"]
    ray = {name for name, service in services.items() if "ray" in service.get("profiles", [])}
    assert ray == {"ray-head", "ray-worker", "api-ray"}, ray
    assert all("profiles" not in services[name] for name in ("postgres", "migrate", "api", "worker"))
    assert len({services[name]["image"] for name in ray}) == 1  # one image with Ray for the three
    assert all(services[name]["build"]["args"]["EXTRAS"] == "[ray]" for name in ray)
    assert "ARG EXTRAS" in (ROOT / "Dockerfile").read_text() and "pip install \".${EXTRAS}\"" in (
        ROOT / "Dockerfile").read_text()
    assert "--head" in services["ray-head"]["command"]
    assert "--address=ray-head:6379" in services["ray-worker"]["command"]
    api = services["api-ray"]
    assert api["environment"]["SPARSESHAPE_SCORING"] == "ray" and api["environment"]["SPARSESHAPE_RAY_ADDRESS"]
    assert "ray start --address=ray-head:6379" in api["command"][-1] and "sparseshape serve" in api["command"][-1]
    assert {"SPARSESHAPE_API_KEYS", "SPARSESHAPE_DATABASE_URL"} <= set(api["environment"])
    assert api["ports"] != services["api"]["ports"]  # both APIs can run at once


def test_compose_config_fails_without_a_key_where_docker_compose_is_installed(tmp_path: Path):
    probe = subprocess.run(["docker", "compose", "version"], capture_output=True) if shutil.which("docker") else None
    if probe is None or probe.returncode != 0:
        pytest.skip("docker compose is not installed")
    env = {k: v for k, v in os.environ.items() if k != "SPARSESHAPE_API_KEYS"}
    refused = subprocess.run(
        ["docker", "compose", "-f", str(ROOT / "docker-compose.yml"), "--project-directory", str(tmp_path),
         "config", "--quiet"], env=env, capture_output=True, text=True,
    )
    assert refused.returncode != 0 and "SPARSESHAPE_API_KEYS" in refused.stderr, refused.stderr
    accepted = subprocess.run(
        ["docker", "compose", "-f", str(ROOT / "docker-compose.yml"), "--project-directory", str(tmp_path),
         "config", "--quiet"], env=env | {"SPARSESHAPE_API_KEYS": "a-key"}, capture_output=True, text=True,
    )
    assert accepted.returncode == 0, accepted.stderr


def test_the_image_builds_without_npm():
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert "npm" not in dockerfile and "FROM node" not in dockerfile
    assert "COPY app ./app" in dockerfile  # the committed vendor files come with app/
