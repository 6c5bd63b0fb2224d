"""GET /api/legend: the markers drawn in the clips and their colours (from ``trainer.legend``)."""

from fastapi import APIRouter

from app.api.schemas import LegendMarkerOut
from trainer.legend import legend

router = APIRouter(prefix="/api/legend", tags=["clips"])


@router.get("", summary="Marker colours of the clips")
def get_legend() -> list[LegendMarkerOut]:
    """The goal and subgoal markers, with the CSS colour the page shows and the rgba the clip
    renderer draws them with (both from `trainer/legend.py`)."""
    return [LegendMarkerOut(**marker) for marker in legend()]
