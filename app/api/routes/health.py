"""GET /api/health: whether the server is up and storing labels (it answers without a query)."""

from fastapi import APIRouter, Request, Response, status

from app.api.deps import StoreDep
from app.api.schemas import HealthOut

router = APIRouter(prefix="/api/health", tags=["health"])


@router.get("", summary="Liveness check", response_model_exclude_none=True, responses={
    status.HTTP_503_SERVICE_UNAVAILABLE: {"model": HealthOut, "description": "up, but labels are not being stored"},
})
def health(store: StoreDep, request: Request, response: Response) -> HealthOut:
    """`{"status": "ok"}` while the server runs, stores labels and (under `dipper serve`) its
    trainer runs; 503 `{"status": "degraded", "detail": ...}` when the label writer has stopped or
    failed in the last minute, or while the trainer is down and being restarted."""
    trainer_health = getattr(request.app.state, "trainer_health", None)
    problem = store.writer_health() or (trainer_health() if trainer_health is not None else None)
    if problem is None:
        return HealthOut()
    response.status_code = status.HTTP_503_SERVICE_UNAVAILABLE
    return HealthOut(status="degraded", detail=problem)
