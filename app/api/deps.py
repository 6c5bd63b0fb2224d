"""Dependencies shared by the routers: the store, the settings, the clock and the admin-token check."""

from __future__ import annotations

import datetime as dt
import secrets
from collections.abc import Callable
from typing import Annotated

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
