"""/v1/jobs: the state of a background job."""

from __future__ import annotations

from fastapi import APIRouter

from app.api.deps import JobId, SessionDep
from app.api.schemas import ErrorBody, JobRecord
from app.errors import NotFound
from app.store.models import Job

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])


@router.get(
    "/{job_id}", response_model=JobRecord, responses={404: {"model": ErrorBody}, 422: {"model": ErrorBody}}
)
def get_job(session: SessionDep, job_id: JobId) -> JobRecord:
    job = session.get(Job, job_id)
    if job is None:
        raise NotFound(f"job {job_id} not found")
    return JobRecord.of(job)
