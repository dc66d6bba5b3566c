"""HEAD answered on every path a GET is (RFC 9110 9.3.2), beside FastAPI's routing."""
from __future__ import annotations

HEAD_KEY = "treecore.head"  # in the scope of a HEAD answered as GET


def is_head(request) -> bool:
    """Whether ``request`` (a Starlette Request) is a HEAD that ``HeadAsGet`` routes as GET."""
    return bool(request.scope.get(HEAD_KEY))


class HeadAsGet:
    """ASGI middleware: a HEAD is answered as its GET without the body (RFC 9110 9.3.2: the
    same status and headers), on every path, as Starlette's own routes answer it: a FastAPI
    route takes only the methods it names, so ``curl -I`` of a job, its preview or its GLB
    was a 405. The GET's body is dropped as it is sent (a file's too, where the server offers
    Starlette the ``pathsend`` extension); a route whose body costs work to make (the
    bundle's zip) asks ``is_head(request)`` and makes none. Not in the OpenAPI spec,
    which would list HEAD as a second operation of every GET."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["method"] != "HEAD":
            return await self.app(scope, receive, send)
        ended = False

        async def headers_only(message):
            nonlocal ended
            if message["type"] in ("http.response.body", "http.response.pathsend"):
                if ended:
                    return
                ended = True
                message = {"type": "http.response.body", "body": b"", "more_body": False}
            await send(message)

        await self.app(dict(scope, method="GET", **{HEAD_KEY: True}), receive, headers_only)

