"""Errors of the API: every one is answered as ``{"error": {"code", "message"}}``, never a 500
for bad input."""
from __future__ import annotations

import errno
import logging
from typing import Optional

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect
from starlette.routing import Match

from treecore.errors import InputError, TreecoreError

log = logging.getLogger(__name__)

_HTTP_CODES = {400: "bad_request", 401: "unauthorized", 403: "forbidden", 404: "not_found",
               405: "method_not_allowed", 409: "not_finished", 411: "length_required",
               413: "too_large", 415: "unsupported_media_type", 422: "bad_input",
               501: "not_implemented", 503: "unavailable", 507: "insufficient_storage"}


def storage_full(exc: BaseException) -> bool:
    """Whether ``exc`` is the server's job storage out of space (answered 507, not blamed on
    the request)."""
    return isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT)


class ApiError(Exception):
    """An error answered to the client: HTTP ``status``, a stable ``code`` and a message
    saying what was wrong and where."""

    def __init__(self, status: int, code: str, message: str, headers: Optional[dict] = None):
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.headers = headers

    def __str__(self) -> str:
        return f"{self.status} {self.code}: {self.message}"


def error_body(code: str, message: str) -> dict:
    return {"error": {"code": code, "message": message}}


def error_response(status: int, code: str, message: str, headers: Optional[dict] = None):
    return JSONResponse(error_body(code, message), status_code=status, headers=headers)


ERROR_RESPONSES = {
    status: {"description": code.replace("_", " "),
             "content": {"application/json": {"example": error_body(code, "what was wrong")}}}
    for status, code in ((401, "unauthorized"), (404, "not_found"))
}


def document(app: FastAPI) -> dict:
    """The app's OpenAPI spec with every error response (4xx, 5xx) documented as what the
    app sends: JSON ``ErrorResponse`` (FastAPI writes 422 as its own ``HTTPValidationError``,
    which the handlers below never send, and an HTML route's errors as HTML)."""
    if app.openapi_schema is not None:
        return app.openapi_schema
    schema = FastAPI.openapi(app)  # FastAPI's own, which it keeps in app.openapi_schema
    schemas = schema["components"]["schemas"]
    assert "ErrorResponse" in schemas, "some route must name the ErrorResponse model"
    for operations in schema["paths"].values():
        for operation in operations.values():
            for status, response in operation.get("responses", {}).items():
                if status[:1] in ("4", "5"):
                    example = response.get("content", {}).get("application/json", {}).get("example")
                    doc = {"schema": {"$ref": "#/components/schemas/ErrorResponse"}}
                    response["content"] = {"application/json": doc | ({"example": example} if example else {})}
    for unused in ("HTTPValidationError", "ValidationError"):
        schemas.pop(unused, None)
    return schema


_METHODS = ("DELETE", "GET", "HEAD", "OPTIONS", "PATCH", "POST", "PUT")


def allowed_methods(app: FastAPI, request: Request) -> str:
    """Every method some route takes at the request's path, for a 405's ``Allow``: Starlette
    names only the first route's (``Allow: GET`` for ``/jobs/{id}``, which takes DELETE too).
    Asked of each route as a request of that method (``matches``, whatever routers nest);
    HEAD wherever GET is, as ``head.HeadAsGet`` answers it."""
    allowed = []
    for method in _METHODS:
        scope = dict(request.scope, method="GET" if method == "HEAD" else method)
        if any(route.matches(scope)[0] == Match.FULL for route in app.router.routes):
            allowed.append(method)
    return ", ".join(allowed)


def install(app: FastAPI) -> None:
    """Map every exception to the JSON error shape at the edge of the app, and document it."""
    app.openapi = lambda: document(app)

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError):
        return error_response(exc.status, exc.code, exc.message, exc.headers)

    @app.exception_handler(TreecoreError)
    async def _treecore_error(request: Request, exc: TreecoreError):
        status = 422 if isinstance(exc, InputError) else 500
        return error_response(status, exc.code, str(exc))

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError):
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e.get('loc', ()))}: {e.get('msg', 'invalid')}"
            for e in exc.errors())
        return error_response(422, "bad_request", problems or "invalid request")

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException):
        code = _HTTP_CODES.get(exc.status_code, "http_error")
        headers = getattr(exc, "headers", None)
        if exc.status_code == 405:
            headers = dict(headers or {}, Allow=allowed_methods(app, request))
        return error_response(exc.status_code, code, str(exc.detail), headers)

    @app.exception_handler(ClientDisconnect)
    async def _client_gone(request: Request, exc: ClientDisconnect):
        # an upload the client gave up on: nothing of it is kept (its parts were spooled to
        # anonymous temporaries), and there is no one to answer
        log.info("%s %s: the client disconnected before its request body was read",
                 request.method, request.url.path)
        return error_response(400, "client_disconnected", "the request body ended early")

    @app.exception_handler(OSError)
    async def _os_error(request: Request, exc: OSError):
        if storage_full(exc):  # the server's fault, but not a bug
            log.error("job storage full on %s %s: %s", request.method, request.url.path, exc)
            return error_response(507, "insufficient_storage", "the server's job storage is full; "
                                  "try again later (deleting finished jobs frees space)")
        return await _unexpected(request, exc)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception):
        log.exception("unexpected error on %s %s", request.method, request.url.path)
        return error_response(500, "internal_error", f"unexpected {type(exc).__name__}; see the API log")
