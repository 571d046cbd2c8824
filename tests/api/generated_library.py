"""A library of generated shapes written straight into the store, for the scoring tests (coarse-to-fine, shards):
6 procedural meshes (2 per class), each with its own dictionary and ``per_mesh`` more learned from random halves
of its descriptors, so that a class holds many distinct but related dictionaries."""

from __future__ import annotations

import dataclasses

import numpy as np
from sqlalchemy import update
from threadpoolctl import threadpool_limits

from app.store.db import transaction
from app.store.models import Shape, utcnow
from app.store.repositories import ShapeRepository
from sparseshape import describe
from sparseshape.bof import global_features
from sparseshape.mesh import clean_mesh
from sparseshape.pipeline import learn_dictionary
from tests.conftest import SHAPE_CLASSES, procedural_mesh


def seed_library(services, per_mesh: int, *, histograms: bool = False) -> None:
    """``6 * (per_mesh + 1)`` ready shapes. With ``histograms`` every one also gets a bag-of-features histogram
    (its mesh's, slightly perturbed), so that complete queries are ranked fused."""
    params = dataclasses.replace(services.params, max_iter=20)
    rng = np.random.default_rng(0)
    with threadpool_limits(1), transaction(services.writer) as session:
        repository = ShapeRepository(session)
        for kind in SHAPE_CLASSES:
            for variant in (0, 1):
                generated = procedural_mesh(kind, variant)
                mesh = clean_mesh(generated.vertices, generated.faces)
                described = describe(mesh, params)
                X = described.descriptors
                histogram = global_features(mesh) if histograms else None
                key = services.blobs.put_arrays(descriptors=X)
                dictionaries = [described.dictionary]
                for j in range(per_mesh):
                    half = X[np.sort(rng.choice(len(X), len(X) // 2, replace=False))]
                    dictionaries.append(learn_dictionary(half, dataclasses.replace(params, seed=j)).dictionary)
                for j, dictionary in enumerate(dictionaries):
                    i = 1000 * (2 * SHAPE_CLASSES.index(kind) + variant) + j
                    shape, _ = repository.create_with_job(
                        name=f"{kind}{variant}-{j}", label=kind, sha256=f"{i:064x}", filename=f"s{i}.off",
                        format="off", size_bytes=1, file_key="0" * 64, metadata_={},
                    )
                    session.execute(update(Shape).where(Shape.id == shape.id).values(
                        status="ready", params_version=services.params.version, descriptors_key=key,
                        n_vertices=mesh.n_vertices, n_faces=mesh.n_faces, n_descriptors=len(X), area=1.0,
                        boundary_vertices_excluded=0, components_removed=0, updated_at=utcnow(),
                    ))
                    bof = None
                    if histogram is not None:
                        noisy = np.abs(histogram + rng.normal(0, 0.002, histogram.shape)).astype(np.float32)
                        bof = noisy / noisy.sum()
                    repository.put_dictionary(
                        shape.id, services.params.version, dictionary.astype(np.float32), 0.0, bof=bof
                    )
