"""/jobs: upload a photo set, follow its job, download the bundle and previews, delete it."""
from __future__ import annotations

import copy
import io
import logging
from typing import Optional

import anyio
from celery import Celery
from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import StreamingResponse
from starlette.datastructures import UploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException

from worker import pipeline
from worker.jobs import TERMINAL, JobStore, now_iso
from worker.settings import Settings

from .. import files, uploads
from ..deps import get_celery, get_settings, get_store, job_record, require_token
from ..errors import ERROR_RESPONSES, ApiError
from ..head import is_head
from ..schemas import ErrorResponse, JobOut, job_out

log = logging.getLogger(__name__)

router = APIRouter(prefix="/jobs", tags=["jobs"], dependencies=[Depends(require_token)],
                   responses=ERROR_RESPONSES)

FIELDS = ("photos", "cameras", "params")

_UPLOAD_DOC = {
    "requestBody": {
        "required": True,
        "content": {"multipart/form-data": {"schema": {
            "type": "object",
            "required": ["photos"],
            "properties": {
                "photos": {"type": "array", "items": {"type": "string", "format": "binary"}, "minItems": 1,
                           "description": "the photos (PNG, JPEG, TIFF, EXR, ...), or one zip "
                                          "of them (it may hold the cameras file too)"},
                "cameras": {"type": "string", "format": "binary",
                            "description": "optional transforms.json / transforms_train.json, "
                                           "or a zipped COLMAP model"},
                "params": {"type": "string", "description": "optional JSON object of "
                                                            "treecore.params.PipelineParams"},
            }}}},
    }
}


def _one_field(form, name: str):
    """The single value of multipart field ``name`` (None when absent); 400 when repeated."""
    values = form.getlist(name)
    if len(values) > 1:
        raise ApiError(400, "bad_request", f"more than one {name!r} field")
    return values[0] if values else None


def _error_doc(*pairs: tuple[int, str]) -> dict:
    return {status: {"model": ErrorResponse, "description": text} for status, text in pairs}


@router.post("", status_code=202, response_model=JobOut, openapi_extra=_UPLOAD_DOC,
             responses=_error_doc((400, "malformed request"), (408, "the upload stalled or trickled"),
                                  (411, "no Content-Length"),
                                  (413, "too many or too large files"),
                                  (422, "bad photos, cameras or params")))
async def create_job(request: Request, response: Response,
                     settings: Settings = Depends(get_settings),
                     store: JobStore = Depends(get_store),
                     celery: Celery = Depends(get_celery)) -> JobOut:
    """Upload a photo set; the job is queued and its record returned (202)."""
    length = _check_upload_headers(request, settings)
    body = _guarded_body(request.receive, settings, length)
    form = await _read_form(Request(request.scope, body), settings)
    try:
        unknown = sorted(set(form.keys()) - set(FIELDS))
        if unknown:
            raise ApiError(400, "bad_request", f"unknown field(s) {', '.join(repr(name[:100]) for name in unknown)}; "
                           f"expected {', '.join(FIELDS)}")
        job_id = await run_in_threadpool(uploads.accept, _photos_field(form), _cameras_field(form),
                                         await _params_field(form), settings, store)
    finally:
        await form.close()
    record = store.get(job_id)
    try:
        await run_in_threadpool(pipeline.enqueue, store, job_id, "calibrate", celery)
    except Exception as exc:  # the job is safe on disk; the workers' recovery loop enqueues it
        log.warning("job %s: broker unavailable (%s); left for the recovery loop", job_id, exc)
    record = store.get(job_id) or record
    response.headers["Location"] = f"/jobs/{job_id}"
    return job_out(record)


def _check_upload_headers(request: Request, settings: Settings) -> int:
    """The upload's Content-Length, checked before a byte of the body is read: 400 unless
    multipart or with a Transfer-Encoding, 411 without a Content-Length, 413 over
    TREECORE_MAX_JOB_BYTES."""
    content_type = request.headers.get("content-type", "")
    if not content_type.lower().startswith("multipart/form-data"):
        raise ApiError(400, "bad_request", "send multipart/form-data with the fields photos "
                       "(files or one zip), cameras (optional file) and params (optional JSON)")
    length = request.headers.get("content-length")
    if length is None or not length.isdigit():
        raise ApiError(411, "length_required", "the upload needs a Content-Length header")
    if "transfer-encoding" in request.headers:  # it frames the body, whatever the length says
        raise ApiError(400, "bad_request", "send the upload with a Content-Length and no "
                       "Transfer-Encoding (RFC 9112 6.3)")
    if int(length) > settings.max_job_bytes:
        raise ApiError(413, "job_too_large", f"the upload is {length} bytes, more than "
                       f"{settings.max_job_bytes} (TREECORE_MAX_JOB_BYTES)")
    return int(length)


def _guarded_body(receive, settings: Settings, length: int):
    """``receive`` (the ASGI callable) that raises 408 ``upload_stalled`` when the client sends
    nothing for ``TREECORE_UPLOAD_IDLE_S``; 408 ``upload_too_slow`` when, past that long of
    waiting for the body, it has averaged less than ``TREECORE_UPLOAD_MIN_BPS`` over the
    waiting (a client trickling a byte now and then; only the time spent waiting for the
    body counts, so a server slow to read it does not count against the client); and 400 when the body runs past its
    ``length`` bytes (the checked Content-Length: so whatever frames the body, no more than
    ``TREECORE_MAX_JOB_BYTES`` is spooled). Starlette then closes the parts it spooled. All
    close the connection (``Connection: close``, RFC 9110 15.5.9): uvicorn would keep it,
    reading and dropping the rest of the body for as long as the client sent it."""
    idle, rate = settings.upload_idle_s, settings.upload_min_bps
    waited, received = 0.0, 0   # seconds spent in receive (the client's time, not ours), bytes

    async def limited():
        nonlocal waited, received
        # the seconds this read may take: the body is on time while waited <= idle, or it has
        # averaged the rate: received >= rate * waited
        budget = max(idle, received / rate) - waited if rate else idle
        start = anyio.current_time()
        with anyio.move_on_after(max(0.0, min(idle, budget))):
            message = await receive()
            waited += anyio.current_time() - start
            received += len(message.get("body", b""))
            if received > length:
                raise ApiError(400, "bad_request", f"the body runs past its Content-Length of "
                               f"{length} bytes", headers={"Connection": "close"})
            return message
        if budget < idle:
            raise ApiError(408, "upload_too_slow", f"the upload brought {received} bytes in "
                           f"{waited + max(budget, 0.0):.0f} s of waiting for it: under {rate} a "
                           f"second, past its first {idle:g} s (TREECORE_UPLOAD_MIN_BPS); nothing "
                           "of it was kept: send it again", headers={"Connection": "close"})
        raise ApiError(408, "upload_stalled", f"the upload sent nothing for {idle:g} s "
                       "(TREECORE_UPLOAD_IDLE_S); nothing of it was kept: send it again",
                       headers={"Connection": "close"})
    return limited


async def _read_form(request: Request, settings: Settings):
    """The multipart form (files spooled by Starlette); 413 over TREECORE_MAX_FILES files,
    400 for a malformed body."""
    try:
        return await request.form(max_files=settings.max_files + 2, max_fields=16,
                                  max_part_size=1024 * 1024)
    except StarletteHTTPException as exc:
        detail = str(exc.detail)
        if "Too many files" in detail:
            raise ApiError(413, "too_many_files", f"more than {settings.max_files} files "
                           "(TREECORE_MAX_FILES)") from None
        raise ApiError(400, "bad_request", f"malformed multipart body ({detail})") from None


def _photos_field(form) -> list:
    """The ``photos`` parts as ``uploads.Incoming``; 400 for a part that is text."""
    photos = []
    for k, value in enumerate(form.getlist("photos")):
        if not isinstance(value, UploadFile):
            raise ApiError(400, "bad_request", f"photos[{k}] is text, not a file")
        photos.append(uploads.Incoming(value.filename or "", value.file))
    return photos


def _cameras_field(form) -> Optional[uploads.Incoming]:
    """The optional ``cameras`` part, a file or text (taken as cameras.json)."""
    value = _one_field(form, "cameras")
    if value is None:
        return None
    if isinstance(value, UploadFile):
        return uploads.Incoming(value.filename or "cameras", value.file)
    return uploads.Incoming("cameras.json", io.BytesIO(value.encode()))


async def _params_field(form) -> Optional[str]:
    """The optional ``params`` part as text, a file or a field; 413 over 1 MiB, 422 when not
    UTF-8."""
    value = _one_field(form, "params")
    if not isinstance(value, UploadFile):
        return value
    raw = await value.read(1024 * 1024 + 1)
    if len(raw) > 1024 * 1024:
        raise ApiError(413, "file_too_large", "params: larger than 1 MiB")
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise ApiError(422, "bad_params", "params is not UTF-8 text") from None


@router.get("/{job_id}", response_model=JobOut)
def get_job(record: dict = Depends(job_record)) -> JobOut:
    """State (queued, running, succeeded, failed, cancelled), stage, progress, stage timings."""
    return job_out(record)


def _require_succeeded(record: dict, what: str) -> None:
    if record["state"] != "succeeded":
        extra = ""
        if record["state"] == "failed" and record.get("error"):
            extra = f": {record['error'].get('code')}: {record['error'].get('message')}"
        state = {"failed": "failed", "cancelled": "was cancelled"}.get(record["state"], f"is {record['state']}")
        raise ApiError(409, "not_finished", f"job {record['id']} {state}{extra}; "
                       f"its {what} exists once it has succeeded")


@router.get("/{job_id}/bundle", response_class=StreamingResponse,
            responses={200: {"content": {"application/zip": {}}, "description": "the bundle"},
                       **_error_doc((409, "the job has not succeeded"))})
def get_bundle(request: Request, record: dict = Depends(job_record), store: JobStore = Depends(get_store)):
    """The packed tree asset as a zip (streamed; ``manifest.json`` at its root)."""
    _require_succeeded(record, "bundle")
    folder = store.job_dir(record["id"]) / "bundle"
    if not folder.is_dir():
        raise ApiError(409, "not_finished", f"job {record['id']} has no bundle folder")
    body = iter(()) if is_head(request) else files.iter_zip(folder)  # no zip made for a HEAD
    return StreamingResponse(body, media_type="application/zip", headers={
        "Content-Disposition": f'attachment; filename="tree-{record["id"]}.zip"'})


@router.get("/{job_id}/preview", response_class=files.FileResponse,
            responses={200: {"content": {"image/png": {}}, "description": "RGBA PNG"},
                       **_error_doc((409, "the job has not succeeded"),
                                    (413, "width x height over TREECORE_MAX_PREVIEW_PIXELS"))})
async def get_preview(record: dict = Depends(job_record), store: JobStore = Depends(get_store),
                      settings: Settings = Depends(get_settings),
                      azimuth: Optional[float] = Query(None, ge=-360.0, le=360.0, allow_inf_nan=False,
                                                       description="degrees about the bundle's up axis "
                                                                   "(manifest up); default: 30, or the "
                                                                   "photos' side when none saw it"),
                      elevation: Optional[float] = Query(None, ge=-89.0, le=89.0, allow_inf_nan=False,
                                                         description="degrees (default: 15, or the "
                                                                     "photos' side)"),
                      # at least 1e-6: 5e-324 passed and put the eye on the target (a bad_input)
                      distance: Optional[float] = Query(None, ge=1e-6, le=1e6, allow_inf_nan=False,
                                                        description="camera distance from the scene "
                                                                    "centre, scene units (default: "
                                                                    "frames the tree)"),
                      width: int = Query(512, ge=16, le=4096),
                      height: int = Query(512, ge=16, le=4096)):
    """A PNG render of the bundle from a camera on a sphere around it; cached per parameters."""
    _require_succeeded(record, "preview")
    if width * height > settings.max_preview_pixels:
        raise ApiError(413, "too_many_pixels", f"{width}x{height}: more than "
                       f"{settings.max_preview_pixels} pixels (TREECORE_MAX_PREVIEW_PIXELS)")
    job_dir = store.job_dir(record["id"])
    cached = job_dir / "previews" / files.preview_name(azimuth, elevation, distance, width, height)
    if not cached.is_file():
        await files.make_job_file(cached, lambda: files.render_preview_png(
            job_dir / "bundle", cached, azimuth=azimuth, elevation=elevation, distance=distance,
            width=width, height=height), job_id=record["id"], store=store, settings=settings)
    return files.FileResponse(cached, media_type="image/png", headers={  # shown, and saved by its camera
        "Content-Disposition": f'inline; filename="tree-{record["id"]}-{cached.name}"'},
        missing=files.gone_if_deleted(job_dir, record["id"]))


@router.delete("/{job_id}", response_model=JobOut)
def delete_job(record: dict = Depends(job_record), store: JobStore = Depends(get_store),
               celery: Celery = Depends(get_celery)) -> JobOut:
    """Cancel the job (its queued tasks are revoked, a running stage stops at its next progress
    report) and delete its folder. Returns the last record; the job is unknown afterwards."""
    job_id = record["id"]

    def cancel(r: dict):
        if r["state"] in TERMINAL:
            return False
        r.update(state="cancelled", finished_at=now_iso())
        return None

    try:
        final = store.update(job_id, cancel) or record
    except OSError as exc:  # a full disk, say: the job goes all the same, and frees its space
        log.warning("job %s: cancel not recorded (%s); deleting it anyway", job_id, exc)
        final = copy.deepcopy(record)
        cancel(final)
    task_ids = final.get("task_ids") or []
    if final["state"] == "cancelled" and task_ids:
        try:
            celery.control.revoke(task_ids)
        except Exception as exc:  # tasks check the record anyway
            log.warning("job %s: revoke failed (%s)", job_id, exc)
    store.delete(job_id)
    return job_out(final, deleted=True)

