"""HTTP routers, one per resource, plus their dependencies, schemas and the query process pool."""
