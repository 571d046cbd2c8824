"""/v1/labels: the labels in the store with their counts (the page's filter)."""

from __future__ import annotations

from fastapi import APIRouter
from sqlalchemy import case, func, select

from app.api.deps import SessionDep
from app.api.schemas import LabelCount
from app.store.models import Shape, ShapeStatus

router = APIRouter(prefix="/v1/labels", tags=["labels"])


@router.get("", response_model=list[LabelCount])
def list_labels(session: SessionDep) -> list[LabelCount]:
    ready = func.sum(case((Shape.status == ShapeStatus.READY, 1), else_=0))
    rows = session.execute(
        select(Shape.label, func.count(), ready).group_by(Shape.label).order_by(Shape.label)
    ).all()
    return [
        LabelCount(label=label, count=int(count), ready=int(n_ready or 0)) for label, count, n_ready in rows
    ]
