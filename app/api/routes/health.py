"""GET /api/health: the app is up (it answers without touching the store)."""

from fastapi import APIRouter

from app.api.schemas import HealthOut

router = APIRouter(prefix="/api/health", tags=["health"])


@router.get("", summary="Liveness check")
def health() -> HealthOut:
    """Always `{"status": "ok"}` while the server runs."""
    return HealthOut()
