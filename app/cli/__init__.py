"""The `sparseshape` console script: one typer app, with commands registered by topic sub-modules."""

import typer

from app.cli import admin, backup, client_cmds, evaluate, server

app = typer.Typer(
    name="sparseshape",
    help="Full and partial 3D shape retrieval: run the service, ingest meshes, search, evaluate.",
    no_args_is_help=True,
    add_completion=False,
)

# server: serve/worker/migrate; client_cmds: ingest/search/status; evaluate: offline evaluation;
# admin: keys/requeue/doctor/reindex/relink; backup: backup/restore.
for _module in (server, client_cmds, evaluate, admin, backup):
    _module.register(app)


def main() -> None:
    app()
