"""Browser-origin defences: which Host names the server answers, which Origins may call it, and the
headers that keep the page from being framed or sniffed.

A server on loopback is still reachable from any web page a person opens: a foreign page can send
requests to ``http://127.0.0.1:8000`` (cross-site), or, through DNS rebinding, under a name of its
own that resolves to 127.0.0.1. ``OriginGuard`` (a pure ASGI middleware, so it costs microseconds
a request) refuses both before the app runs:

* a ``Host`` that is not a loopback name (``127.0.0.1``, ``localhost``, ``::1``) or one of
  ``Settings.allowed_hosts`` gets 400 (DNS rebinding arrives with the attacker's name as Host);
* a request with an ``Origin`` header other than this server's own (scheme and Host as the
  request names them) gets 403, whatever its method: a browser sends ``Origin`` on every
  cross-site ``fetch``, and ``GET /api/pairs/next`` takes a lease, so reads count too. Requests
  without ``Origin`` (scripts, ``curl``, same-origin navigations) pass.

A request whose headers hold more than ``MAX_HEADER_BYTES`` gets 431 before anything else.

Behind a TLS reverse proxy on this machine, uvicorn takes the scheme from the proxy's
``X-Forwarded-Proto`` (it trusts 127.0.0.1 for it), so the page's ``https://`` Origin matches.

Every response carries ``X-Content-Type-Options: nosniff``, ``X-Frame-Options: DENY`` and
``Referrer-Policy: same-origin``; every response but the API docs (whose page loads Swagger UI with
inline script) carries a ``Content-Security-Policy`` that allows this server's own scripts, styles,
clips and API only, and no framing (``frame-ancestors 'none'``).
"""

from __future__ import annotations

from collections.abc import Iterable
from urllib.parse import urlsplit

from fastapi import status
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.api.errors import refuse

LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")
CONTENT_SECURITY_POLICY = (
    "default-src 'self'; img-src 'self' data:; media-src 'self' blob:; object-src 'none'; base-uri 'none'; "
    "form-action 'self'; frame-ancestors 'none'"
)
DOCS_PATHS = ("/docs", "/redoc")  # FastAPI's docs pages: inline script, so no CSP there
MAX_HEADER_BYTES = 32 * 1024
"""Largest request head (names and values of all headers) answered; 431 above it. The page sends
well under 2 KiB; uvicorn's fast parser (httptools) has no cap of its own."""
COMMON_HEADERS = [(b"x-content-type-options", b"nosniff"), (b"x-frame-options", b"DENY"),
                  (b"referrer-policy", b"same-origin")]


def host_name(host: str) -> str:
    """The name part of a Host header or netloc, lower case, without port or IPv6 brackets."""
    host = host.strip().lower()
    if host.startswith("["):
        return host[1 : host.find("]")] if "]" in host else host[1:]
    return host.rsplit(":", 1)[0] if host.count(":") == 1 else host


class OriginGuard:
    """400 for a Host this server does not answer to, 403 for a foreign Origin; security headers."""

    def __init__(self, app: ASGIApp, allowed_hosts: Iterable[str] = ()) -> None:
        self.app = app
        self.allowed = {host_name(h) for h in (*LOOPBACK_HOSTS, *allowed_hosts) if h}

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        host = origin = None
        size = 0
        for name, value in scope["headers"]:
            size += len(name) + len(value)
            if name == b"host":
                host = value.decode("latin-1")
            elif name == b"origin":
                origin = value.decode("latin-1")
        if size > MAX_HEADER_BYTES:
            await refuse(send, status.HTTP_431_REQUEST_HEADER_FIELDS_TOO_LARGE,
                         f"the request's headers hold {size} bytes, over this server's {MAX_HEADER_BYTES}; send "
                         "only the headers the API needs (Authorization, Content-Type)")
            return
        if host is None or host_name(host) not in self.allowed:
            await refuse(send, status.HTTP_400_BAD_REQUEST,
                         f"this server does not answer to the host name {host!r}; open it as http://127.0.0.1:<port>/ "
                         "(or http://localhost:<port>/), or add the name to DIPPER_ALLOWED_HOSTS (comma-separated)")
            return
        if origin is not None:
            own = f"{scope.get('scheme', 'http')}://{host}".lower()
            parts = urlsplit(origin.strip().lower())
            if origin.strip().lower() == "null" or f"{parts.scheme}://{parts.netloc}" != own:
                await refuse(send, status.HTTP_403_FORBIDDEN,
                             f"cross-site request refused: Origin {origin!r} is not this server ({own}); label from "
                             "the labelling page this server serves, or call the API without an Origin header")
                return
        policy = not scope["path"].startswith(DOCS_PATHS)

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", [])) + COMMON_HEADERS
                if policy:
                    headers.append((b"content-security-policy", CONTENT_SECURITY_POLICY.encode()))
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_with_headers)


__all__ = ["CONTENT_SECURITY_POLICY", "LOOPBACK_HOSTS", "MAX_HEADER_BYTES", "OriginGuard", "host_name"]
