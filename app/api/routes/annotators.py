"""GET /api/annotators/stats?annotator=NAME: how many labels one annotator has given."""

from typing import Annotated

from fastapi import APIRouter, Query

from app.api.deps import StoreDep
from app.api.schemas import AnnotatorName, AnnotatorStatsOut, ErrorOut

router = APIRouter(prefix="/api/annotators", tags=["stats"])


@router.get(
    "/stats",
    summary="One annotator's label count",
    responses={422: {"model": ErrorOut, "description": "missing or bad annotator"}},
)
def annotator_stats(
    store: StoreDep,
    annotator: Annotated[AnnotatorName, Query(description="the annotator's name, as in GET /api/pairs/next")],
) -> AnnotatorStatsOut:
    """Labels stored for this annotator, over every session (0 for a name never seen)."""
    return AnnotatorStatsOut(annotator=annotator, labels=store.label_count(annotator))
