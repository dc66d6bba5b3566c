"""The FastAPI app: ``uvicorn service.app:app`` (settings from ``TREECORE_*``, see
``worker.settings``). Endpoints in DESIGN.md "HTTP API" and docs/service.md."""
from __future__ import annotations

from fastapi import FastAPI

from . import errors
from .routers import health, jobs, viewer


def create_app() -> FastAPI:
    app = FastAPI(
        title="treecore",
        version="0.1.0",
        description="Trees from 20-30 photographs (Reche, Martin & Drettakis 2004): upload a "
                    "photo set, follow the job, download the bundle, render previews.",
    )
    errors.install(app)
    app.include_router(health.router)
    app.include_router(jobs.router)
    app.include_router(viewer.router)
    return app


app = create_app()
