"""A job runner for the worker-limit tests (``--runner tests.workers.limit_runner:by_name``).

By the shape's name: ``allocate`` allocates ``$SPARSESHAPE_TEST_ALLOCATE_MB`` MB (over the worker's ceiling),
``sleep`` sleeps a minute (over its time budget); any other shape gets the real describe job.
"""

import os
import time

import numpy as np
from sqlalchemy.orm import Session

from app.store.models import Shape
from workers.describe import run_describe_job


def by_name(ctx, job):
    with Session(ctx.engine) as session:
        name = session.get(Shape, job.shape_id).name
    if name == "allocate":
        block = np.ones(int(os.environ["SPARSESHAPE_TEST_ALLOCATE_MB"]) * 1024 * 1024 // 8)
        raise AssertionError(f"the ceiling did not stop an allocation of {block.nbytes} bytes")
    if name == "sleep":
        time.sleep(60)
    run_describe_job(ctx, job)
