"""/healthz: is Redis answering and the job storage writable (no token needed)."""
from __future__ import annotations

import os
import uuid

from fastapi import APIRouter, Depends
from fastapi.responses import JSONResponse

from worker.jobs import HEALTH_PROBE, JobStore

from ..deps import get_store
from ..schemas import Health

router = APIRouter(tags=["health"])


def _storage_writable(store: JobStore) -> bool:
    probe = store.root / f"{HEALTH_PROBE}{uuid.uuid4().hex}"
    try:
        probe.write_bytes(b"ok")
        os.unlink(probe)
        return True
    except OSError:
        return False


@router.get("/healthz", response_model=Health, responses={503: {"model": Health}})
def healthz(store: JobStore = Depends(get_store)):
    """200 when Redis answers and the job storage is writable, 503 otherwise."""
    health = Health(status="ok", redis=store.ping(), storage=_storage_writable(store))
    if not (health.redis and health.storage):
        health.status = "degraded"
        return JSONResponse(health.model_dump(), status_code=503)
    return health
