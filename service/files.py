"""Serving job outputs: the bundle as a streamed zip, previews rendered on demand and cached."""
from __future__ import annotations

import asyncio
import ctypes
import ctypes.util
import io
import logging
import weakref
import zipfile
from pathlib import Path
from typing import Callable, Iterator, Optional

import anyio
from starlette import responses

from treecore.errors import InputError
from treecore.params import RenderParams

from .errors import ApiError, error_response

try:
    from starlette.responses import MalformedRangeHeader, RangeNotSatisfiable
except ImportError:  # starlette < 0.39 reads no Range header: the whole file, always
    MalformedRangeHeader = RangeNotSatisfiable = ()


log = logging.getLogger(__name__)

_STORED = {".png", ".jpg", ".jpeg", ".webp", ".exr", ".npz", ".glb", ".ktx2", ".zip"}
"""Already compressed: stored as they are."""
_CHUNK = 1 << 20


class _Sink(io.RawIOBase):
    """A write-only stream collecting what zipfile writes, drained by the response generator."""

    def __init__(self):
        super().__init__()
        self.parts: list[bytes] = []

    def writable(self) -> bool:
        return True

    def write(self, data) -> int:
        self.parts.append(bytes(data))
        return len(data)

    def drain(self) -> bytes:
        out = b"".join(self.parts)
        self.parts.clear()
        return out


def bundle_files(folder: Path) -> list[tuple[Path, str]]:
    """(file, name in the zip) of every file of a bundle folder, in a stable order."""
    return sorted(((p, p.relative_to(folder).as_posix()) for p in folder.rglob("*")
                   if p.is_file() and not p.name.startswith(".")), key=lambda t: t[1])


def iter_zip(folder: Path) -> Iterator[bytes]:
    """Zip ``folder`` on the fly: memory stays at about one chunk whatever the bundle size."""
    sink = _Sink()
    with zipfile.ZipFile(sink, "w", compression=zipfile.ZIP_DEFLATED, allowZip64=True) as zf:
        for path, name in bundle_files(folder):
            info = zipfile.ZipInfo.from_file(path, name)
            info.compress_type = (zipfile.ZIP_STORED if path.suffix.lower() in _STORED
                                  else zipfile.ZIP_DEFLATED)
            with open(path, "rb") as src, zf.open(info, "w", force_zip64=info.file_size > 2**31) as dst:
                while chunk := src.read(_CHUNK):
                    dst.write(chunk)
                    data = sink.drain()
                    if data:
                        yield data
            data = sink.drain()
            if data:
                yield data
    yield sink.drain()


def preview_name(azimuth: Optional[float], elevation: Optional[float], distance: Optional[float],
                 width: int, height: int) -> str:
    """The cache file name of a preview; None (the bundle's default) reads "auto". It names
    the compositor's volume guide too, so a job's previews cached under another default are
    rendered again rather than served."""
    az, el, d = ("auto" if v is None else fmt.format(v)
                 for v, fmt in ((azimuth, "{:.3f}"), (elevation, "{:.3f}"), (distance, "{:.4g}")))
    return f"az{az}_el{el}_d{d}_{width}x{height}_guide{RenderParams().guide:g}.png"


def render_preview_png(bundle_dir: Path, out: Path, *, azimuth: Optional[float],
                       elevation: Optional[float],
                       distance: Optional[float], width: int, height: int) -> Path:
    """Render with ``treecore.render.render_preview`` and write an RGBA PNG (straight alpha);
    None takes the bundle's default (``treecore.bundle.orbit_defaults``)."""
    from treecore.imageio import write_image
    from treecore.render import render_preview

    rgba = render_preview(bundle_dir, azimuth_deg=azimuth, elevation_deg=elevation,
                          distance=distance, width=width, height=height)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_image(out, rgba)
    return out


def evict_oldest(folder: Path, suffix: str, keep: int) -> list[Path]:
    """Delete all but the ``keep`` newest cached files ``*<suffix>`` (by modification time) of
    ``folder``; returns what went. Hidden half-written ones are the recovery sweep's."""
    cached = sorted(folder.glob(f"[!.]*{suffix}"), key=_mtime_ns, reverse=True)
    gone = []
    for path in cached[keep:]:
        try:
            path.unlink()
            gone.append(path)
        except FileNotFoundError:  # another request evicted it first
            pass
    return gone


def _mtime_ns(path: Path) -> int:
    try:
        return path.stat().st_mtime_ns
    except FileNotFoundError:  # evicted meanwhile: first in line to go anyway
        return -1


class FileResponse(responses.FileResponse):
    """Starlette's ``FileResponse`` with its answers to a bad ``Range`` header in the API's
    shape: it sent them as plain text (400 ``Range header: start must be less than end``, an
    empty 416), where errors are always JSON. A Range it cannot parse (another unit, no
    range, ``bytes=5-2``) is ignored, the whole file sent (RFC 9110 14.2: a server may ignore
    it); one whose every range starts past the end is 416 ``range_not_satisfiable`` (those
    that start in the file are served alone: a range-set is satisfiable when any of its
    ranges is, RFC 9110 14.1.1)."""

    def __init__(self, path, status_code: int = 200, headers=None, media_type: Optional[str] = None,
                 *args, missing: Optional[Callable[[], Optional[ApiError]]] = None, **kwargs):
        """``missing``: the answer (an ApiError, or None for Starlette's 500) when the file is
        gone by the time it is sent: a cached preview or GLB of a job deleted in the moment
        between the request's last look at its record and the send."""
        super().__init__(path, status_code, headers, media_type, *args, **kwargs)
        self.missing = missing

    async def __call__(self, scope, receive, send) -> None:
        started = False

        async def sending(message) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await super().__call__(scope, receive, sending)
        except (RuntimeError, FileNotFoundError):  # Starlette's "File at path ... does not exist"
            error = None if started or self.missing is None or Path(self.path).is_file() else self.missing()
            if error is None:
                raise
            await error_response(error.status, error.code, error.message, error.headers)(scope, receive, send)

    @classmethod
    def _parse_range_header(cls, http_range: str, file_size: int) -> list[tuple[int, int]]:
        try:
            return super()._parse_range_header(http_range, file_size)
        except MalformedRangeHeader:
            return []
        except RangeNotSatisfiable:  # Starlette's answer when any one range starts past the end
            units, _, spec = http_range.partition("=")
            kept = [part for part in spec.split(",")
                    if all(start < file_size for start, _ in cls._parse_ranges(part, file_size))]
            if kept and len(kept) < len(spec.split(",")):
                return cls._parse_range_header(f"{units}={','.join(kept)}", file_size)
            raise ApiError(416, "range_not_satisfiable", f"Range {http_range[:80]!r}: the file has "
                           f"{file_size} bytes", headers={"Content-Range": f"bytes */{file_size}"}) from None


def public_message(message: str, bundle_dir: Path) -> str:
    """``message`` of an error about the files of a job's bundle without the server's path to
    it (the API's users never see the disk): ``<bundle>: no level of detail 4: ...`` reads
    ``no level of detail 4: ...``."""
    for root in dict.fromkeys([str(bundle_dir), str(bundle_dir.resolve())]):
        message = message.replace(f"{root}: ", "").replace(f"{root}/", "").replace(root, "the bundle")
    return message


_limiters: "weakref.WeakKeyDictionary[asyncio.AbstractEventLoop, anyio.CapacityLimiter]" = \
    weakref.WeakKeyDictionary()


class _Turn:
    """One keyed render in flight in an event loop: requests for the same file wait for its
    end there, without a turn, and share its outcome."""

    def __init__(self):
        self.done = anyio.Event()
        self.ended = False   # returned or raised an Exception (not cancelled)
        self.error: Optional[Exception] = None


_turns: "weakref.WeakKeyDictionary[asyncio.AbstractEventLoop, dict[str, _Turn]]" = \
    weakref.WeakKeyDictionary()


def _load_malloc_trim() -> Optional[Callable[[int], int]]:
    """glibc's ``malloc_trim``, or None (another libc: musl, macOS)."""
    try:
        fn = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim
    except (OSError, AttributeError):
        return None
    fn.argtypes, fn.restype = [ctypes.c_size_t], ctypes.c_int
    return fn


_malloc_trim = _load_malloc_trim()


def release_heap() -> bool:
    """Give the C heap's free pages back to the system (glibc ``malloc_trim(0)``: every
    arena, free pages inside the heaps too, not just at their tops); False without glibc.

    A render frees its pixel and per-cell buffers when it ends, but glibc keeps the pages:
    in the arena of the thread that allocated them (anyio's threads, the kernels' pool; up
    to 8 arenas per core), and buffers under the mmap threshold, which rises to the largest
    buffer freed so far (32 MB at most), come from those arenas. After two bursts of 48 new
    512 px previews and 4 GLBs an API process had 700 MB resident, of which malloc held 481
    MB in 16 arenas and used 124 (Python's objects, the cached atlases among them, stayed at
    59 MB burst after burst), and it grew burst by burst to about 1 GB. Trimmed after each
    render it stays near 450-500 MB, about 350 MB with MALLOC_ARENA_MAX=2 (docker-compose's
    API). The trim takes 2-7 ms; previews are no slower."""
    if _malloc_trim is None:
        return False
    _malloc_trim(0)
    return True


def _then_release_heap(make: Callable[[], object]) -> Callable[[], None]:
    def run() -> None:
        try:
            make()
        finally:
            release_heap()  # in the render's thread, before the next render takes its turn
    return run


async def render_in_turn(make: Callable[[], object], at_once: int, key: Optional[str] = None) -> None:
    """Run ``make`` (a preview's or a GLB's render) in a thread, at most ``at_once`` of them
    at a time (``TREECORE_MAX_RENDERS``; one limiter per event loop). Those waiting wait in
    the event loop: sync endpoints and dependencies (status polls, ``/healthz``) run on
    anyio's default 40 threads, which renders run past their turn would all take (48 new
    previews at once held a status poll 19 s).

    ``key`` (the file ``make`` makes): a request for a file whose render is in flight in
    this loop waits for it without taking a turn and shares its outcome (its error, or the
    file): identical requests arriving together make the file once (each rendered its own
    copy, eight requests for a 4096² preview eight renders of 270 MB of pixels each, and
    each took a turn), and a failed render is not tried again by each waiter in turn; a
    request arriving after it ended tries again."""
    loop = asyncio.get_running_loop()
    limiter = _limiters.get(loop)
    if limiter is None:
        limiter = _limiters[loop] = anyio.CapacityLimiter(at_once)
    elif limiter.total_tokens != at_once:
        limiter.total_tokens = at_once
    make = _then_release_heap(make)
    if key is None:
        await anyio.to_thread.run_sync(make, limiter=limiter)
        return
    turns = _turns.setdefault(loop, {})
    while (turn := turns.get(key)) is not None:
        await turn.done.wait()
        if turn.error is not None:
            raise turn.error
        if turn.ended:
            return
    turn = turns[key] = _Turn()  # no await since the look-up: no other task got in between
    try:
        await anyio.to_thread.run_sync(make, limiter=limiter)
        turn.ended = True
    except Exception as exc:
        turn.error, turn.ended = exc, True
        raise
    finally:
        del turns[key]
        turn.done.set()


async def make_job_file(out: Path, make: Callable[[], object], *, job_id: str, store, settings,
                        fresh: Callable[[], bool] = lambda: True) -> None:
    """Make ``out``, a preview or a GLB variant of the job ``job_id``, by ``make`` (which
    writes it under a temporary name and renames it) unless it is there and ``fresh()``
    (made by a request stopped in its turn): in its turn, keyed by the file
    (``render_in_turn``), then keep the newest ``settings.max_cached_files`` of its kind.
    ApiError 404 when the job is deleted meanwhile (what the render wrote since is removed),
    422 for an InputError (a level of detail the bundle lacks), its message without the
    server's folders."""
    job_dir = store.job_dir(job_id)

    def in_turn() -> None:  # in a thread, TREECORE_MAX_RENDERS at a time
        if job_deleted(job_dir):  # while this request waited its turn
            raise gone(job_id)
        if not (out.is_file() and fresh()):
            make()
        if job_deleted(job_dir):  # while it rendered: what it wrote made the folder again
            store.remove_leftovers(job_id)
            raise gone(job_id)
        evict_oldest(out.parent, out.suffix, settings.max_cached_files)

    try:
        await render_in_turn(in_turn, settings.max_renders, key=str(out))
    except (InputError, OSError) as exc:
        if job_deleted(job_dir):  # the bundle went from under the render: a delete
            raise gone(job_id) from None
        if isinstance(exc, OSError):
            raise
        raise ApiError(422, exc.code, public_message(str(exc), job_dir / "bundle")) from None


def gone_if_deleted(job_dir: Path, job_id: str) -> Callable[[], Optional[ApiError]]:
    """``FileResponse``'s ``missing``: the job's 404 once it was deleted, else None."""
    return lambda: gone(job_id) if job_deleted(job_dir) else None


def job_deleted(job_dir: Path) -> bool:
    """True once the job of ``job_dir`` was deleted (its record gone: ``JobStore.delete``
    renames the folder away at once), as it may be while a preview or GLB of it waits its
    turn or renders."""
    from worker.jobs import RECORD_NAME

    return not (job_dir / RECORD_NAME).is_file()


def gone(job_id: str) -> ApiError:
    """The 404 of a job unknown or deleted (``deps.job_record``'s, and that of a job
    deleted during the request)."""
    return ApiError(404, "not_found", f"no job {job_id!r}")
