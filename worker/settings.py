"""The one typed settings object of the worker and the service (environment prefix ``TREECORE_``).

Nested models use ``__``: ``TREECORE_PARAMS__PREVIEW_SIZE=256`` or
``TREECORE_PARAMS__RECONSTRUCT__GRID__LEVEL=3`` change the default parameters of every job.
"""
from __future__ import annotations

import logging
from functools import lru_cache
from pathlib import Path
from typing import Optional

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from treecore.params import MAX_PHOTO_PIXELS, PipelineParams

MiB = 1024 * 1024


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="TREECORE_", env_nested_delimiter="__",
                                      extra="ignore")

    redis_url: str = "redis://127.0.0.1:6379/0"
    """Celery broker, Celery result backend and the Redis copy of every job record."""
    data_dir: Path = Path("./data/jobs")
    """Job storage root (relative paths are taken from the current directory). The API and
    every worker must see the same folder (a shared volume)."""
    api_token: Optional[SecretStr] = None
    """When set, every endpoint but /healthz (and the /docs pages) needs
    ``Authorization: Bearer <token>``."""

    max_files: int = Field(300, ge=1)
    """Most photos in one job (files uploaded, or image entries of one zip)."""
    min_files: int = Field(2, ge=1)
    """Fewest photos a job needs."""
    max_file_bytes: int = Field(128 * MiB, ge=1)
    """Largest single photo or cameras file, in bytes (zip entries: uncompressed)."""
    max_job_bytes: int = Field(4096 * MiB, ge=1)
    """Largest upload of one job in bytes: the request body, and the uncompressed zip contents."""
    max_pixels: int = Field(MAX_PHOTO_PIXELS, ge=1)
    """Largest width x height of one photo (checked from its header before decoding); at
    most the pipeline's own ``treecore.params.MAX_PHOTO_PIXELS``: a larger value is taken
    as that, with a warning (the jobs could not run such photos)."""
    upload_idle_s: float = Field(60.0, gt=0)
    """Longest an upload may send nothing (between two reads of its body): then it is
    answered 408 ``upload_stalled`` and nothing of it is kept. Without it, a client that
    stalled held its connection and spooled parts for ever (uvicorn sets no limit on reading
    a body)."""
    upload_min_bps: int = Field(4096, ge=0)
    """Slowest an upload may average, in bytes a second: once the API has waited
    ``upload_idle_s`` for its body, the body must have brought at least this much a second of
    the waiting (the time the API spends between reads is not counted), or it is answered
    408 ``upload_too_slow`` and nothing of it is kept. This stops a client that
    trickles a byte a little more often than ``upload_idle_s`` and so held its connection
    for ever; 4096 (32 kbit/s) is slower than any link that would send 20 photos. 0: no
    such limit."""
    max_preview_pixels: int = Field(4096 * 4096, ge=256)
    """Largest width x height of an on-demand preview."""
    max_cached_files: int = Field(64, ge=1)
    """Most previews, and most GLB variants, kept per job; the oldest go first (each camera or
    GLB variant a client asks for is a file: a preview up to 4 MB at 4096 px, a GLB 10-30 MB)."""
    max_renders: int = Field(2, ge=1)
    """Previews and GLBs one API process makes at once; more requests for new ones wait their
    turn without holding one of the threads that answer every other request (status polls),
    each of which they took, forty of them at most."""

    visibility_timeout_s: int = Field(3600, ge=1)
    """Redis broker: a task not acknowledged this long after delivery is given to another
    worker (this is how a killed worker's task comes back, since tasks ack late). Must exceed
    the longest stage, or a stage still running gets a second (harmless, serialised) run."""
    unacked_restore_interval_s: int = Field(10, ge=1)
    """How often a worker looks for such unacknowledged tasks to restore."""
    recovery_interval_s: float = Field(30.0, gt=0)
    """How often a worker scans the job folders for jobs the broker lost (Redis restart)."""
    recovery_grace_s: float = Field(60.0, ge=0)
    """A queued/running job whose Redis marker is missing this long is enqueued again."""
    recover_orphans: bool = True
    """Also enqueue again a job whose record shows a stage running that no process runs (its
    worker was killed: the stage lock is free), instead of waiting for the broker to redeliver
    the task after ``visibility_timeout_s``. Needs storage with working ``flock`` (a local or
    Docker volume; not every NFS mount)."""
    warm_kernels_on_start: bool = True
    """When a worker starts, compile (or load) every numba kernel in a second process
    (``python -m treecore.warmup --all``), so that a first job on a fresh machine does not
    sit ~40 s in its first stage compiling; with a warm cache it costs about a second."""
    max_recoveries: int = Field(5, ge=0)
    """A job re-enqueued this many times without finishing fails (code ``gave_up``)."""
    upload_expiry_s: float = Field(6 * 3600.0, gt=0)
    """An upload folder (``.upload-*``) older than this was abandoned by a killed API process
    and is removed by the recovery scan."""
    progress_interval_s: float = Field(0.5, ge=0)
    """Least time between two progress writes to the job record."""
    task_max_retries: int = Field(3, ge=0)
    """Retries of a task that hit a transient error (OSError, lost Redis connection)."""

    params: PipelineParams = PipelineParams()
    """Default pipeline parameters; a job's ``params`` JSON overrides them field by field."""

    @field_validator("api_token", mode="before")
    @classmethod
    def _empty_token_is_none(cls, value):
        return None if value is None or (isinstance(value, str) and not value.strip()) else value

    @field_validator("max_pixels", mode="after")
    @classmethod
    def _pixels_the_pipeline_runs(cls, value: int) -> int:
        if value > MAX_PHOTO_PIXELS:
            logging.getLogger("service").warning(
                "TREECORE_MAX_PIXELS=%d is above the pipeline's limit of %d pixels a photo "
                "(treecore.params.MAX_PHOTO_PIXELS): using %d", value, MAX_PHOTO_PIXELS, MAX_PHOTO_PIXELS)
            return MAX_PHOTO_PIXELS
        return value

    @model_validator(mode="after")
    def _check(self) -> "Settings":
        if self.api_token is not None and len(self.api_token.get_secret_value()) < 8:
            raise ValueError("TREECORE_API_TOKEN must be at least 8 characters long")
        if not self.redis_url.startswith(("redis://", "rediss://", "unix://")):
            raise ValueError(f"TREECORE_REDIS_URL must be a redis:// URL, got {self.redis_url!r}")
        return self

    @property
    def data_root(self) -> Path:
        """``data_dir`` made absolute (it is created when missing)."""
        root = self.data_dir.expanduser().resolve()
        root.mkdir(parents=True, exist_ok=True)
        return root


@lru_cache
def get_settings() -> Settings:
    """The process-wide settings, read from the environment once."""
    return Settings()
