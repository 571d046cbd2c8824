"""/v1/labels: the labels in the store with their counts (the page's filter)."""

from __future__ import annotations

from fastapi import APIRouter

from app.api.deps import SessionDep
from app.api.schemas import LabelCount
from app.store.repositories import ShapeRepository

router = APIRouter(prefix="/v1/labels", tags=["labels"])


@router.get("", response_model=list[LabelCount])
def list_labels(session: SessionDep) -> list[LabelCount]:
    return [
        LabelCount(label=label, count=count, ready=ready)
        for label, count, ready in ShapeRepository(session).labels()
    ]
