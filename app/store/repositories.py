"""Repositories over shapes and dictionaries. They flush, never commit: the caller's boundary commits."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from sqlalchemy import case, delete, func, select
from sqlalchemy.orm import Session

from app.store.jobs import add_describe_job
from app.store.models import Dictionary, Job, Shape, ShapeStatus


class ShapeRepository:
    def __init__(self, session: Session) -> None:
        self.session = session

    def get(self, shape_id: int) -> Shape | None:
        return self.session.get(Shape, shape_id)

    def get_by_sha256(self, sha256: str) -> Shape | None:
        return self.session.scalars(select(Shape).where(Shape.sha256 == sha256)).first()

    def create_with_job(self, **fields: Any) -> tuple[Shape, Job]:
        """Insert a queued shape and its describe job in the caller's transaction (both or neither)."""
        shape = Shape(status=ShapeStatus.QUEUED, **fields)
        self.session.add(shape)
        self.session.flush()
        return shape, add_describe_job(self.session, shape.id)

    def update_details(self, shape: Shape, **fields: Any) -> None:
        """Set the shape's ``name``, ``label`` and/or ``metadata_`` (values validated by the caller).

        An actual change moves ``updated_at`` (the column's ``onupdate``), which is what the search index polls:
        every API process re-reads the row, label and name included, at its next refresh.
        """
        unknown = set(fields) - {"name", "label", "metadata_"}
        if unknown:
            raise ValueError(f"only name, label and metadata_ can be updated, got {sorted(unknown)}")
        for field, value in fields.items():
            setattr(shape, field, value)
        self.session.flush()

    def page(
        self,
        *,
        label: str | None = None,
        status: str | None = None,
        sha256: str | None = None,
        limit: int = 50,
        after_id: int | None = None,
    ) -> Sequence[Shape]:
        query = select(Shape).order_by(Shape.id).limit(limit)
        if sha256 is not None:
            query = query.where(Shape.sha256 == sha256.lower())
        if label is not None:
            query = query.where(Shape.label == label)
        if status is not None:
            query = query.where(Shape.status == status)
        if after_id is not None:
            query = query.where(Shape.id > after_id)
        return self.session.scalars(query).all()

    def labels(self) -> list[tuple[str | None, int, int]]:
        """``(label, shapes, ready shapes)`` for every label, ``None`` (unlabelled) included."""
        ready = func.sum(case((Shape.status == ShapeStatus.READY, 1), else_=0))
        rows = self.session.execute(
            select(Shape.label, func.count(), ready).group_by(Shape.label).order_by(Shape.label)
        ).all()
        return [(label, int(count), int(n_ready or 0)) for label, count, n_ready in rows]

    def ready_under_other_versions(self, params_version: str) -> int:
        """Ready shapes described under another params version: the search of ``params_version`` skips them
        until ``sparseshape reindex`` re-describes them (after a preset change or an upgrade)."""
        return int(
            self.session.scalar(
                select(func.count())
                .select_from(Shape)
                .where(Shape.status == ShapeStatus.READY, Shape.params_version != params_version)
            )
            or 0
        )

    def latest_job(self, shape_id: int) -> Job | None:
        return self.session.scalars(
            select(Job).where(Job.shape_id == shape_id).order_by(Job.id.desc()).limit(1)
        ).first()

    def delete(self, shape: Shape) -> list[str]:
        """Delete the shape, its dictionaries and jobs; returns the blob keys to remove after the commit.

        Blobs are content addressed, so a key another shape still names (say the same cleaned mesh uploaded as
        OBJ and as OFF) is kept.
        """
        keys = set(shape.blob_keys())
        self.session.execute(delete(Dictionary).where(Dictionary.shape_id == shape.id))
        self.session.execute(delete(Job).where(Job.shape_id == shape.id))
        self.session.delete(shape)
        self.session.flush()
        columns = (Shape.file_key, Shape.descriptors_key, Shape.mesh_key, Shape.thumbnail_key)
        for column in columns:
            keys -= set(self.session.scalars(select(column).where(column.in_(keys))).all())
        return sorted(keys)

    def dictionary(self, shape_id: int, params_version: str) -> np.ndarray | None:
        row = self.session.scalars(
            select(Dictionary).where(
                Dictionary.shape_id == shape_id, Dictionary.params_version == params_version
            )
        ).first()
        return None if row is None else dictionary_array(row)

    def put_dictionary(
        self, shape_id: int, params_version: str, dictionary: np.ndarray, training_error: float | None,
        bof: np.ndarray | None = None, shape_dna: np.ndarray | None = None, covariance: np.ndarray | None = None,
        version_covariance: np.ndarray | None = None, distribution: np.ndarray | None = None,
        version_distribution: np.ndarray | None = None, version_bof: np.ndarray | None = None,
    ) -> None:
        """Replace the shape's dictionary for this params version (idempotent on re-run); ``bof``, ``shape_dna``
        and ``covariance`` are the shape's global descriptors (`sparseshape.bof`, `sparseshape.covariance`), None
        when its preset does not fuse; ``version_covariance`` its partial version's covariance (an empty array:
        the shape has no version); ``distribution`` its shape distribution (`sparseshape.distribution`, uint8) and
        ``version_distribution`` its partial version's (empty: no version); ``version_bof`` the bag-of-features of its
        partial version's capped surface (empty: no version)."""
        array = np.ascontiguousarray(dictionary, dtype=np.float32)
        self.session.execute(
            delete(Dictionary).where(
                Dictionary.shape_id == shape_id, Dictionary.params_version == params_version
            )
        )
        self.session.add(
            Dictionary(
                shape_id=shape_id,
                params_version=params_version,
                data=array.tobytes(),
                n_times=int(array.shape[0]),
                n_atoms=int(array.shape[1]),
                training_error=training_error,
                bof=_float32_bytes(bof),
                shape_dna=_float32_bytes(shape_dna),
                covariance=_float32_bytes(covariance),
                version_covariance=_float32_bytes(version_covariance),
                distribution=_uint8_bytes(distribution),
                version_distribution=_uint8_bytes(version_distribution),
                version_bof=_float32_bytes(version_bof),
            )
        )
        self.session.flush()


def dictionary_array(row: Dictionary) -> np.ndarray:
    return np.frombuffer(row.data, dtype=np.float32).reshape(row.n_times, row.n_atoms)


def _uint8_bytes(array: np.ndarray | None) -> bytes | None:
    return None if array is None else np.ascontiguousarray(array, dtype=np.uint8).tobytes()


def _float32_bytes(array: np.ndarray | None) -> bytes | None:
    return None if array is None else np.ascontiguousarray(array, dtype=np.float32).tobytes()
