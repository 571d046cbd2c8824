"""Worker processes: claim a job, run it, complete or fail it. Uses app.store, app.settings, sparseshape."""
