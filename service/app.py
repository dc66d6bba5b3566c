"""The FastAPI app: ``uvicorn service.app:app`` (settings from ``TREECORE_*``, see
``worker.settings``). Endpoints in DESIGN.md "HTTP API" and docs/service.md."""
from __future__ import annotations

import logging

from fastapi import FastAPI

from . import errors
from .head import HeadAsGet
from .routers import health, jobs, viewer


def log_to_stderr() -> None:
    """Show the API's own log lines (a job accepted, a client gone, storage full, Redis
    away: the ``service`` and ``worker`` loggers) on stderr beside uvicorn's, at the level
    of uvicorn's ``--log-level`` (INFO outside uvicorn), unless logging is set up already
    (``uvicorn --log-config`` with a root logger, or those loggers): uvicorn configures only
    its own loggers, and Python alone prints warnings and errors, bare."""
    if logging.getLogger().handlers:
        return
    level = logging.getLogger("uvicorn.error").level or logging.INFO
    for name in ("service", "worker"):
        logger = logging.getLogger(name)
        if logger.handlers:
            continue
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter("%(levelname)s:     %(name)s: %(message)s"))
        logger.addHandler(handler)
        logger.setLevel(level)


def create_app() -> FastAPI:
    log_to_stderr()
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
    app.add_middleware(HeadAsGet)
    return app


app = create_app()
