"""Dependencies injected into the routes (tests override them with ``app.dependency_overrides``)."""
from __future__ import annotations

import secrets
from typing import Optional

from celery import Celery
from fastapi import Depends
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from worker.app import celery_app
from worker.jobs import JobStore
from worker.settings import Settings, get_settings

from .errors import ApiError
from .files import gone

__all__ = ["get_settings", "get_store", "get_celery", "require_token", "job_record"]

_bearer = HTTPBearer(auto_error=False, description="TREECORE_API_TOKEN, when the server sets one")


def get_store(settings: Settings = Depends(get_settings)) -> JobStore:
    return JobStore(settings)


def get_celery() -> Celery:
    return celery_app


def require_token(credentials: Optional[HTTPAuthorizationCredentials] = Depends(_bearer),
                  settings: Settings = Depends(get_settings)) -> None:
    """With ``TREECORE_API_TOKEN`` set, requests need ``Authorization: Bearer <token>``."""
    if settings.api_token is None:
        return
    expected = settings.api_token.get_secret_value().encode()
    given = credentials.credentials.encode() if credentials is not None else b""
    if credentials is None or credentials.scheme.lower() != "bearer" or \
            not secrets.compare_digest(given, expected):
        raise ApiError(401, "unauthorized", "missing or wrong bearer token "
                       "(send 'Authorization: Bearer <TREECORE_API_TOKEN>')",
                       headers={"WWW-Authenticate": "Bearer"})


def job_record(job_id: str, store: JobStore = Depends(get_store)) -> dict:
    """The record of job ``job_id``; 404 for an unknown (or deleted) job."""
    record = store.get(job_id)
    if record is None:
        raise gone(job_id)
    return record
