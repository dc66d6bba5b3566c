"""Response models of the API (the OpenAPI schema at /docs is generated from them)."""
from __future__ import annotations

from typing import Literal, Optional

from pydantic import BaseModel, Field

from treecore.stages import STAGES

JobState = Literal["queued", "running", "succeeded", "failed", "cancelled"]
StageState = Literal["pending", "running", "done", "skipped", "failed"]


class ErrorInfo(BaseModel):
    code: str = Field(description="stable machine-readable name, e.g. bad_input, not_an_image")
    message: str = Field(description="what was wrong and where")


class ErrorResponse(BaseModel):
    error: ErrorInfo


class StageOut(BaseModel):
    name: str
    state: StageState
    skipped: bool = Field(description="the job did not need this stage (see reason)")
    reason: str = ""
    seconds: Optional[float] = Field(None, description="wall time of the stage")
    progress: float = Field(0.0, ge=0.0, le=1.0)
    started_at: Optional[str] = None
    finished_at: Optional[str] = None
    attempts: int = 0
    views_done: Optional[int] = Field(None, description="textures: views finished (fan-out)")
    views_total: Optional[int] = None
    info: dict = Field(default_factory=dict, description="figures the stage reported")


class JobOut(BaseModel):
    id: str
    state: JobState
    stage: Optional[str] = Field(None, description="the stage running now")
    progress: float = Field(ge=0.0, le=1.0)
    created_at: str
    updated_at: str
    started_at: Optional[str] = None
    finished_at: Optional[str] = None
    stages: list[StageOut]
    error: Optional[ErrorInfo] = None
    input: dict = Field(default_factory=dict, description="what was uploaded")
    links: dict[str, str] = Field(default_factory=dict)
    deleted: bool = False


class Health(BaseModel):
    status: Literal["ok", "degraded"]
    redis: bool
    storage: bool


def job_out(record: dict, *, deleted: bool = False) -> JobOut:
    stages = []
    for name in STAGES:
        entry = record["stages"].get(name) or {}
        views = entry.get("views")
        stages.append(StageOut(
            name=name, state=entry.get("state", "pending"), skipped=bool(entry.get("skipped")),
            reason=entry.get("reason") or "", seconds=entry.get("seconds"),
            progress=float(entry.get("progress") or 0.0), started_at=entry.get("started_at"),
            finished_at=entry.get("finished_at"), attempts=int(entry.get("attempts") or 0),
            views_done=None if views is None else sum(1 for v in views.values() if v >= 1.0),
            views_total=None if views is None else len(views), info=entry.get("info") or {}))
    job_id = record["id"]
    links = {} if deleted else {"self": f"/jobs/{job_id}", "bundle": f"/jobs/{job_id}/bundle",
                                "preview": f"/jobs/{job_id}/preview", "viewer": f"/jobs/{job_id}/viewer",
                                "glb": f"/jobs/{job_id}/glb"}
    return JobOut(id=job_id, state=record["state"], stage=record.get("stage"),
                  progress=float(record.get("progress") or 0.0), created_at=record["created_at"],
                  updated_at=record["updated_at"], started_at=record.get("started_at"),
                  finished_at=record.get("finished_at"), stages=stages,
                  error=record.get("error"), input=record.get("input") or {}, links=links,
                  deleted=deleted)
