"""Every error leaves as JSON ``{"detail": "<what is wrong and how to fix it>"}``.

* ``BodySizeLimit``: a pure ASGI middleware; 413 for a body over the limit, judged on
  ``Content-Length`` before anything is read and on the bytes actually received (chunked uploads,
  lying headers) before the app parses anything.
* validation errors: 400 for a body that is not JSON, 422 for JSON that does not fit, with one
  sentence per problem (the allowed preferences, the missing field, ...) and an example request.
* the last resort: an unexpected exception is logged with its traceback and answered with a JSON
  500; ``app.state.internal_errors`` counts them so tests can check that bad input never gets there.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence

from fastapi import FastAPI, Request, status
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.api.schemas import ANNOTATOR_MAX_LENGTH, MAX_ID
from db import PREFERENCES

log = logging.getLogger("dipper.app")

ALLOWED_PREFERENCES = ", ".join(repr(p) for p in PREFERENCES)
LABEL_EXAMPLE = 'send a JSON object like {"pair_id": 1, "annotator": "alice", "preference": "left"}'
HINTS = {  # an example of a good request, by path
    "/api/labels": LABEL_EXAMPLE,
    "/api/pairs/next": "ask like GET /api/pairs/next?annotator=alice",
}


def _short(value: object, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _describe(error: dict) -> str:
    """One sentence for one pydantic error."""
    where, *path = [str(part) for part in error.get("loc", ())] or ["request"]
    field = ".".join(path) if path else {"body": "the request body"}.get(where, where)
    if where == "query":
        field = f"query parameter {field!r}"
    elif where == "path":
        field = f"{field!r} in the URL"
    kind, ctx, got = error.get("type", ""), error.get("ctx") or {}, error.get("input")
    if kind == "missing":
        return "the request body is missing" if field == "the request body" else f"{field} is required"
    if kind == "literal_error" and path == ["preference"]:
        return f"preference must be one of {ALLOWED_PREFERENCES} (got {_short(got)})"
    if kind == "extra_forbidden":
        return f"unknown field {field!r}; the fields are pair_id, annotator and preference"
    if kind in ("string_too_short", "too_short"):
        return f"{field} must not be empty"
    if kind in ("string_too_long", "too_long"):
        return f"{field} must be at most {ctx.get('max_length', ANNOTATOR_MAX_LENGTH)} characters"
    if kind == "string_pattern_mismatch":
        return f"{field} must not contain control characters"
    if kind == "value_error":  # a validator's own sentence (AnnotatorName: invisible characters)
        return f"{field} {ctx.get('error', error.get('msg', 'is invalid'))}"
    if kind in ("int_type", "int_parsing", "int_from_float"):
        return f"{field} must be a whole number (got {_short(got)})"
    if kind in ("string_type",):
        return f"{field} must be a string (got {_short(got)})"
    if kind in ("greater_than_equal", "greater_than"):
        return f"{field} must be >= {ctx.get('ge', 1)} (got {_short(got)})"
    if kind in ("less_than_equal", "less_than"):
        return f"{field} must be at most {ctx.get('le', MAX_ID)} (got {_short(got)})"
    if kind in ("model_attributes_type", "dict_type", "model_type") and isinstance(got, (bytes, str)):
        return "the request body was not read as JSON: send it with the header 'Content-Type: application/json'"
    if kind in ("model_attributes_type", "dict_type", "model_type"):
        return f"the request body must be a JSON object (got {_short(got)})"
    return f"{field}: {error.get('msg', 'invalid')}"


def _detail(errors: Sequence[dict], path: str) -> str:
    sentences = list(dict.fromkeys(_describe(error) for error in errors))
    hint = HINTS.get(path, "see /docs for every endpoint's parameters")
    return "; ".join(sentences) + f"; {hint}"


async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    errors = exc.errors()
    bad_json = next((e for e in errors if e.get("type") == "json_invalid"), None)
    if bad_json is not None:
        reason = (bad_json.get("ctx") or {}).get("error", "JSON decode error")
        position = bad_json.get("loc", ("body", "?"))[-1]
        hint = HINTS.get(request.url.path, "send JSON")
        detail = f"the request body is not valid JSON ({reason} at character {position}); {hint}"
        return JSONResponse({"detail": detail}, status_code=status.HTTP_400_BAD_REQUEST)
    detail = _detail(errors, request.url.path)
    return JSONResponse({"detail": detail}, status_code=status.HTTP_422_UNPROCESSABLE_CONTENT)


async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
    detail = exc.detail
    if exc.status_code == status.HTTP_404_NOT_FOUND and detail == "Not Found":
        detail = f"no endpoint at {request.url.path}; the endpoints are listed at /docs"
    elif exc.status_code == status.HTTP_405_METHOD_NOT_ALLOWED and detail == "Method Not Allowed":
        detail = f"{request.method} is not allowed on {request.url.path}; see /docs"
    return JSONResponse({"detail": str(detail)}, status_code=exc.status_code, headers=exc.headers)


async def internal_error(request: Request, exc: Exception) -> JSONResponse:
    request.app.state.internal_errors += 1
    log.exception("internal error on %s %s", request.method, request.url.path, exc_info=exc)
    return JSONResponse(
        {"detail": "internal error; nothing was stored by this request. The server log has the traceback"},
        status_code=status.HTTP_500_INTERNAL_SERVER_ERROR,
    )


def install_error_handlers(app: FastAPI) -> None:
    app.state.internal_errors = 0
    app.add_exception_handler(RequestValidationError, validation_error)
    app.add_exception_handler(StarletteHTTPException, http_error)
    app.add_exception_handler(Exception, internal_error)


class BodySizeLimit:
    """413 for request bodies over ``max_bytes``, before the app reads or parses any of it.

    A declared ``Content-Length`` over the limit is refused without reading the body. Otherwise a
    request that may carry a body is read here (it is at most ``max_bytes``) and replayed to the
    app, so a chunked or under-declared body is refused the moment it passes the limit.
    """

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope["headers"])
        declared = headers.get(b"content-length")
        if declared is not None:
            if not declared.strip().isdigit():
                await refuse(send, status.HTTP_400_BAD_REQUEST,
                                   f"Content-Length {declared.decode('latin-1')!r} is not a number of bytes")
                return
            if int(declared) > self.max_bytes:
                await self._refuse_too_large(send, f"{int(declared)} bytes declared")
                return
        elif b"transfer-encoding" not in headers:
            await self.app(scope, receive, send)  # no body (GET and friends)
            return

        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":  # the client went away
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                await self._refuse_too_large(send, f"more than {self.max_bytes} bytes sent")
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()  # afterwards: wait for the disconnect, as the server would

        await self.app(scope, replay, send)

    async def _refuse_too_large(self, send: Send, what: str) -> None:
        await refuse(
            send,
            status.HTTP_413_CONTENT_TOO_LARGE,
            f"the request body is too large ({what}; the limit is {self.max_bytes} bytes); "
            "a label is a small JSON object like {\"pair_id\": 1, \"annotator\": \"alice\", \"preference\": \"left\"}",
        )



async def refuse(send: Send, code: int, detail: str) -> None:
    """Answer a request from an ASGI middleware, before the app sees it: JSON ``{"detail": ...}``."""
    body = json.dumps({"detail": detail}).encode()
    await send({
        "type": "http.response.start",
        "status": code,
        "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                    (b"connection", b"close")],
    })
    await send({"type": "http.response.body", "body": body})
