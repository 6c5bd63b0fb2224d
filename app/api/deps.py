"""Dependencies shared by the routers: the store, the settings, the clock, the admin-token check and,
with ``--auth tokens``, the annotator-token check."""

from __future__ import annotations

import datetime as dt
import secrets
from collections.abc import Callable
from typing import Annotated, NamedTuple

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from app.settings import Settings
from db import Store


# The dependencies are ``async def`` because FastAPI runs a plain ``def`` dependency in its thread
# pool, a thread hop per dependency and request.
async def get_store(request: Request) -> Store:
    return request.app.state.store


async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_now(request: Request) -> dt.datetime:
    """The current time from the app's clock (tests pass a fake clock to ``create_app``)."""
    clock: Callable[[], dt.datetime] = request.app.state.clock
    return clock()


StoreDep = Annotated[Store, Depends(get_store)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
NowDep = Annotated[dt.datetime, Depends(get_now)]

_bearer = HTTPBearer(auto_error=False, description="the admin token (DIPPER_ADMIN_TOKEN, or printed by `dipper serve`)")


async def require_admin(
    settings: SettingsDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    """401 unless the request carries ``Authorization: Bearer <admin token>`` (constant-time compare)."""
    if credentials is None:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "this endpoint needs the admin token: send the header 'Authorization: Bearer <token>' "
            "(DIPPER_ADMIN_TOKEN, or the token `dipper serve` printed at start)",
            headers={"WWW-Authenticate": "Bearer"},
        )
    if not secrets.compare_digest(credentials.credentials.encode(), settings.admin_token.encode()):
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "the bearer token is not the admin token; use DIPPER_ADMIN_TOKEN or the token `dipper serve` printed",
            headers={"WWW-Authenticate": 'Bearer error="invalid_token"'},
        )


AdminDep = Depends(require_admin)


_annotator_bearer = HTTPBearer(
    auto_error=False, scheme_name="annotator token",
    description="an annotator's personal token (`dipper annotators add`, POST /api/annotators), needed when "
                "the server runs with --auth tokens",
)


def _authenticated(settings: Settings, store: Store, credentials: HTTPAuthorizationCredentials | None) -> str | None:
    """With ``--auth tokens``: the annotator whose token the request carries (401 without one that the
    store knows). With ``--auth none``: None, any name labels."""
    if settings.auth != "tokens":
        return None
    if credentials is None:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "this server takes labels only from annotators with a personal link: open the link the researcher "
            "gave you (it carries your token), or send 'Authorization: Bearer <your token>'; the researcher "
            "makes one with `dipper annotators add NAME --run-dir DIR` or POST /api/annotators",
            headers={"WWW-Authenticate": "Bearer"},
        )
    name = store.annotator_of_token(credentials.credentials)
    if name is None:
        admin = secrets.compare_digest(credentials.credentials.encode(), settings.admin_token.encode())
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            ("that is the admin token; annotators label with their own token: make one with POST /api/annotators"
             if admin else "this token belongs to no annotator of this run; use the personal link the researcher "
             "gave you, or ask for a new one (`dipper annotators add NAME --run-dir DIR`)"),
            headers={"WWW-Authenticate": 'Bearer error="invalid_token"'},
        )
    return name


_AnnotatorCredentials = Annotated[HTTPAuthorizationCredentials | None, Depends(_annotator_bearer)]


async def annotator_of_request(settings: SettingsDep, store: StoreDep, credentials: _AnnotatorCredentials) -> str | None:
    """The annotator a request's token names (``--auth tokens``), or None (``--auth none``)."""
    return _authenticated(settings, store, credentials)


AnnotatorTokenDep = Annotated[str | None, Depends(annotator_of_request)]


class LabellingContext(NamedTuple):
    """What the two requests of every label (``GET /api/pairs/next``, ``POST /api/labels``) need, as
    one dependency with no dependencies of its own: FastAPI's per-request cost grows with the
    dependencies it solves (under 32 labellers ``solve_dependencies`` took 30 % of the event loop's
    samples with these as five dependencies, 19 % as one over the bearer scheme; benchmarks/api.py),
    and these two requests are nearly all of the load. The annotator scheme is called, not solved:
    the routes declare it in /openapi.json with ``ANNOTATOR_SECURITY``."""

    store: Store
    settings: Settings
    now: dt.datetime
    authenticated: str | None  # as AnnotatorTokenDep


async def labelling_context(request: Request) -> LabellingContext:
    store, settings = await get_store(request), await get_settings(request)
    credentials = await _annotator_bearer(request)
    return LabellingContext(store, settings, await get_now(request), _authenticated(settings, store, credentials))


LabellingDep = Annotated[LabellingContext, Depends(labelling_context)]
# what the annotator scheme as a dependency would put in a route's operation (``openapi_extra``)
ANNOTATOR_SECURITY = {"security": [{_annotator_bearer.scheme_name: []}]}


def check_named(authenticated: str | None, named: str) -> None:
    """403 when the request's token is another annotator's than the name it gives (``--auth tokens``)."""
    if authenticated is not None and authenticated != named:
        raise HTTPException(
            status.HTTP_403_FORBIDDEN,
            f"your token is {authenticated!r}'s, but the request names {named!r}: label under your own name "
            f"(annotator={authenticated!r}), or use {named!r}'s own link",
        )
