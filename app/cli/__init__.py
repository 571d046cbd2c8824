"""The `sparseshape` console script: one typer app, with commands registered by topic sub-modules."""

import importlib

import typer

app = typer.Typer(
    name="sparseshape",
    help="Full and partial 3D shape retrieval: run the service, ingest meshes, search, evaluate.",
    no_args_is_help=True,
    add_completion=False,
)

# Each sub-module exposes register(app); server: serve/worker/migrate, client_cmds: ingest/search/status,
# evaluate: offline evaluation.
_COMMAND_MODULES = ("server", "client_cmds", "evaluate", "admin")

for _name in _COMMAND_MODULES:
    try:
        _module = importlib.import_module(f"app.cli.{_name}")
    except ModuleNotFoundError as exc:  # a topic still being written must not break the others
        if exc.name != f"app.cli.{_name}":
            raise
        continue
    _module.register(app)


def main() -> None:
    app()
