"""The ``describe`` job: upload -> cleaned mesh -> descriptors + dictionary (+ thumbnail) -> ready."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from sqlalchemy.orm import Session

from app.store.jobs import ClaimedJob
from app.store.models import Shape
from app.store.repositories import ShapeRepository
from app.store.shapes import ShapeResults, mark_ready
from workers.context import JobContext, LeaseLost

if TYPE_CHECKING:
    from sparseshape import Mesh, Params, ShapeDescription
    from sparseshape.bof import GlobalFeatures

log = logging.getLogger("sparseshape.worker")


def run_describe_job(ctx: JobContext, job: ClaimedJob) -> None:
    """Describe the job's shape; store the results in one transaction (idempotent: a re-run replaces them)."""
    from sparseshape import describe, load_mesh
    from sparseshape.budget import apply_vertex_budget
    from sparseshape.covariance import log_covariance_or_none

    with Session(ctx.engine) as session:
        shape = session.get(Shape, job.shape_id) if job.shape_id is not None else None
        if shape is None:
            raise LeaseLost(f"shape {job.shape_id} was deleted")
        shape_id, file_key, file_format = shape.id, shape.file_key, shape.format

    params = ctx.settings.params()
    uploaded = load_mesh(ctx.blobs.get(file_key), file_format)
    started = time.perf_counter()
    budgeted = apply_vertex_budget(uploaded, ctx.settings.vertex_budget, band_rings=params.boundary_rings)
    simplify_s = time.perf_counter() - started
    del uploaded  # over the budget, the full-size mesh is not needed any more
    mesh = budgeted.mesh  # what is described, stored as the shape's mesh and drawn; the original file stays
    description = describe(mesh, params)
    if description.dictionary is None:
        raise RuntimeError("describe() returned no dictionary")
    dictionary = description.dictionary
    extras = job_extras(mesh, description, params)
    global_features, distribution = extras.global_features, extras.distribution
    distribution_of_version = extras.version_distribution

    descriptors_key = ctx.blobs.put_arrays(
        descriptors=np.asarray(description.descriptors, dtype=np.float32),
        kept_vertices=np.asarray(description.kept_vertices, dtype=np.int64),
    )
    mesh_key = ctx.blobs.put_arrays(
        vertices=np.asarray(mesh.vertices, dtype=np.float32), faces=np.asarray(mesh.faces, dtype=np.int32)
    )
    thumbnail_key = ctx.blobs.put(extras.thumbnail) if extras.thumbnail else None

    results = _results(description, descriptors_key, mesh_key, thumbnail_key, budgeted.simplified_from_vertices)
    if global_features is not None and description.global_features is None:  # a second solve was made
        results.timings["bof"] = round(extras.timings["bof"], 4)
    if distribution is not None:
        results.timings["distribution"] = round(extras.timings["distribution"], 4)
    if budgeted.simplified:
        results.timings["simplify"] = round(simplify_s, 4)

    def write(session: Session) -> None:  # ctx.complete runs it in the transaction that marks the job done
        mark_ready(session, shape_id, results)
        ShapeRepository(session).put_dictionary(
            shape_id, results.params_version, dictionary, results.training_error,
            bof=None if global_features is None else global_features.histogram,
            shape_dna=None if global_features is None else global_features.shape_dna,
            covariance=None if global_features is None else log_covariance_or_none(description.descriptors),
            version_covariance=None if global_features is None else version_covariance(description),
            distribution=distribution, version_distribution=distribution_of_version,
            version_bof=version_bof(description, params),
        )

    try:
        ctx.complete(job, write)
    except LeaseLost:
        _discard_if_deleted(ctx, job, [descriptors_key, mesh_key, thumbnail_key])
        raise


@dataclass
class JobExtras:
    """What the describe job computes beside `describe`, with the seconds of each: ``bof`` (the global
    descriptors' second solve where describe gave none, else nothing), ``distribution`` and ``thumbnail``."""

    global_features: GlobalFeatures | None
    distribution: np.ndarray | None
    version_distribution: np.ndarray | None
    thumbnail: bytes | None
    timings: dict[str, float] = field(default_factory=dict)


def job_extras(mesh: Mesh, description: ShapeDescription, params: Params) -> JobExtras:
    """The stored shape's global descriptors (`global_features_or_none`), its and its version's shape distributions
    and its thumbnail: the rest of the job's computing (`bench.ingest` times the same)."""
    from sparseshape.distribution import distribution_or_none

    started = time.perf_counter()
    global_features = global_features_or_none(mesh, description, params)
    bof_s = time.perf_counter() - started
    started = time.perf_counter()
    distribution = distribution_or_none(mesh.vertices, mesh.faces) if uses_distribution(params) else None
    distribution_of_version = version_distribution(mesh, params, description)
    distribution_s = time.perf_counter() - started
    started = time.perf_counter()
    thumbnail = render_thumbnail_or_none(mesh.vertices, mesh.faces)
    timings = {"bof": bof_s, "distribution": distribution_s, "thumbnail": time.perf_counter() - started}
    return JobExtras(global_features, distribution, distribution_of_version, thumbnail, timings)


def uses_distribution(params: Params) -> bool:
    """Whether the preset's ranking fuses some query with the shape distribution (`sparseshape.distribution`); a
    stored shape with a boundary gets one too, as it gets the other global descriptors."""
    from sparseshape.ranking import PRESET_RANKINGS

    ranking = PRESET_RANKINGS[params.preset]
    return ranking.distribution_fusion > 0 or ranking.partial_distribution_fusion > 0


def version_distribution(mesh: Mesh, params: Params, description: ShapeDescription | None = None) -> np.ndarray | None:
    """The shape distribution of the shape's partial version (the first of `sparseshape.pipeline.partial_versions`, the
    one its dictionary learned from: the same mesh gives the same version), which a partial query is also compared
    with; an empty array for a shape without one (as `version_covariance`); None when the preset's ranking does
    not fuse partial queries with the shape distribution. The version ``description`` cut
    (`ShapeDescription.version_meshes`), or without one cut again (about 0.13 s at 10,000 vertices)."""
    from sparseshape.distribution import distribution_or_none
    from sparseshape.pipeline import partial_versions
    from sparseshape.ranking import PRESET_RANKINGS

    if PRESET_RANKINGS[params.preset].partial_distribution_fusion == 0:
        return None
    cut = description.version_meshes if description is not None else ()
    versions = list(cut) if cut else partial_versions(mesh, params)
    histogram = distribution_or_none(versions[0].vertices, versions[0].faces) if versions else None
    return np.zeros(0, dtype=np.uint8) if histogram is None else histogram


def version_bof(description: ShapeDescription, params: Params) -> np.ndarray | None:
    """The bag-of-features of the shape's partial version's capped surface (`ShapeDescription.version_features`,
    from the version's own solve in `describe`), which a partial query's is also compared with; an empty array for
    a shape without one (as `version_covariance`); None when the preset's ranking does not fuse partial queries
    with the bag-of-features."""
    from sparseshape.ranking import PRESET_RANKINGS

    if PRESET_RANKINGS[params.preset].partial_bof_fusion == 0:
        return None
    features = description.version_features
    return np.zeros(0, dtype=np.float32) if features is None else features.histogram


def version_covariance(description: ShapeDescription) -> np.ndarray | None:
    """The log-covariance of the descriptors of the shape's partial version (`sparseshape.covariance`), which a
    partial query is also compared with; an empty array for a shape without one (its preset learns from none, or
    it could not be cut), so that `sparseshape reindex` does not take it for one described before the column."""
    from sparseshape.covariance import log_covariance_or_none

    versions = description.version_descriptors
    vector = None if versions is None else log_covariance_or_none(versions)
    return np.zeros(0, dtype=np.float32) if vector is None else vector


def global_features_or_none(mesh: Mesh, description: ShapeDescription, params: Params) -> GlobalFeatures | None:
    """The shape's HKS bag-of-features and Shape-DNA (`sparseshape.bof`) when its preset's ranking fuses complete
    queries; otherwise None. A stored shape with a boundary (an open scan) gets them too: only the *query* decides
    whether a ranking is fused, and one stored shape without them turns the fusion off for every complete query
    (`app.services.search`), as the evaluation, which describes every library shape, never does.

    Those of ``description`` where its eigen solve was of the shape as stored (`ShapeDescription.global_features`:
    a closed shape); a shape whose holes describe capped gets a second solve of the uncapped mesh. A spectrum that
    fails there stores neither rather than failing a shape whose description succeeded.

    Raises `InvalidMeshError` for a shape of too few vertices for a Shape-DNA
    (`sparseshape.bof.MIN_SHAPE_DNA_VERTICES`): stored without them it would turn the fusion off for the whole
    library, so it is refused with the reason instead.
    """
    from sparseshape import InvalidMeshError, SpectrumError
    from sparseshape.bof import MIN_SHAPE_DNA_VERTICES, global_descriptors
    from sparseshape.ranking import PRESET_RANKINGS

    if not PRESET_RANKINGS[params.preset].fuses(has_boundary=False):
        return None
    if mesh.n_vertices < MIN_SHAPE_DNA_VERTICES:
        raise InvalidMeshError(
            f"the mesh has {mesh.n_vertices} vertices; the {params.preset} preset needs at least "
            f"{MIN_SHAPE_DNA_VERTICES} for the global descriptors complete queries are ranked with"
        )
    if description.global_features is not None:
        return description.global_features
    try:
        return global_descriptors(mesh, params.laplacian)
    except SpectrumError:
        log.warning("no global descriptors for this shape: its spectrum failed", exc_info=True)
        return None


def warm_up(params: Params) -> float | None:
    """Describe a small built-in mesh under ``params`` once, at worker start; returns the seconds it took, or None
    when it failed (the first job then pays for it, nothing else changes).

    The K-SVD kernels are numba functions, compiled on their first call (about 13 s measured on a 2-core machine
    with an empty numba cache; loading them from the cache takes a fraction of a second) -- without this, inside
    the first job, whose stored ``timings.ksvd`` then holds the compilation. Describing a real mesh under the
    worker's own parameters takes the code paths and argument types a job takes, and a set of two distinct
    signals the one a mesh need not (K-SVD replacing an unused atom); the lazy imports of the spectrum and the
    mesh code are paid here too.
    """
    import trimesh

    from sparseshape import describe
    from sparseshape.mesh import clean_mesh
    from sparseshape.pipeline import learn_dictionary

    started = time.perf_counter()
    try:
        sphere = trimesh.creation.icosphere(subdivisions=3)  # 642 vertices: above any usual n_eigenpairs
        describe(clean_mesh(np.asarray(sphere.vertices), np.asarray(sphere.faces)), params)
        # a training set of two distinct signals leaves atoms unused, so K-SVD's replacement kernel is compiled
        # too: a sphere's descriptors need not call it, a job's may (measured: with `augment`, some do)
        learn_dictionary(np.repeat(np.eye(params.descriptor_size)[:2], 2 * params.n_atoms, axis=0), params)
    except Exception:
        log.warning("kernel warm-up failed; the first job compiles them", exc_info=True)
        return None
    return time.perf_counter() - started


def _results(
    description: ShapeDescription,
    descriptors_key: str,
    mesh_key: str,
    thumbnail_key: str | None,
    simplified_from_vertices: int | None = None,
) -> ShapeResults:
    """The description's summary as stored on the shape (plain Python numbers, timings to 0.1 ms);
    ``simplified_from_vertices``: the cleaned mesh's vertex count when the vertex budget simplified it."""
    return ShapeResults(
        n_vertices=int(description.n_vertices),
        n_faces=int(description.n_faces),
        n_descriptors=int(description.descriptors.shape[0]),
        area=float(description.area),
        boundary_vertices_excluded=int(description.boundary_vertices_excluded),
        components_removed=int(description.components_removed),
        training_error=_float_or_none(description.training_error),
        params_version=description.params_version,
        timings={k: round(float(v), 4) for k, v in description.timings.items()},
        descriptors_key=descriptors_key,
        mesh_key=mesh_key,
        thumbnail_key=thumbnail_key,
        simplified_from_vertices=simplified_from_vertices,
    )


def _discard_if_deleted(ctx: JobContext, job: ClaimedJob, keys: list[str | None]) -> None:
    # Blobs are content addressed: a worker that took the job over writes the same keys, so only a deleted
    # shape's blobs may go.
    with Session(ctx.engine) as session:
        if job.shape_id is not None and session.get(Shape, job.shape_id) is not None:
            return
    for key in keys:
        if key:
            ctx.blobs.delete(key)


def render_thumbnail_or_none(vertices: np.ndarray, faces: np.ndarray) -> bytes | None:
    """``app.thumbnails.render_thumbnail`` if present and working; a thumbnail never fails a job."""
    try:
        from app.thumbnails import render_thumbnail
    except ImportError:
        return None
    try:
        return render_thumbnail(vertices, faces)
    except Exception:
        log.warning("thumbnail rendering failed; continuing without one", exc_info=True)
        return None


def _float_or_none(value: float | None) -> float | None:
    return None if value is None else float(value)
