"""HTTP routers, one per resource, plus their dependencies, schemas, the query process pool and the scorer."""
