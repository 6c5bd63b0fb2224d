"""The 3-D research view (viser, ``--viser-port``) as the labelling page reaches it.

``dipper serve`` runs the view in its own process and hands it to the app (``app.state.viewer``);
elsewhere (``uvicorn --factory``, tests) there is none and these endpoints say so.
"""

from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Request, status
from pydantic import BaseModel, Field

from app.api.deps import StoreDep
from app.api.schemas import MAX_ID, ErrorOut

router = APIRouter(prefix="/api/viewer", tags=["viewer"])


class ViewerOut(BaseModel):
    running: bool = Field(description="whether this server runs the 3-D view")
    port: int | None = Field(description="the viser port: open http://<this host>:<port>/ (None when not running)")
    mode: str | None = Field(description="'live' (the trainer's rollouts) or 'pair' (a pair being inspected)")
    pair_id: int | None = Field(description="the pair shown in 3-D, in 'pair' mode")


def _out(view) -> ViewerOut:
    if view is None:
        return ViewerOut(running=False, port=None, mode=None, pair_id=None)
    return ViewerOut(running=True, port=view.port, mode=view.mode, pair_id=view.pair_id)


@router.get("", summary="Whether the 3-D view runs, and on which port")
def viewer(request: Request) -> ViewerOut:
    return _out(request.app.state.viewer)


@router.post(
    "/pairs/{pair_id}",
    summary="Show a pair in the 3-D view",
    responses={status.HTTP_404_NOT_FOUND: {"model": ErrorOut, "description": "no such pair"},
               status.HTTP_503_SERVICE_UNAVAILABLE: {"model": ErrorOut, "description": "the 3-D view is not running"}},
)
def show_pair(
    pair_id: Annotated[int, Path(ge=1, le=MAX_ID, description="a pair_id from GET /api/pairs/next")],
    request: Request,
    store: StoreDep,
) -> ViewerOut:
    """Both segments of the pair as two ghost trajectories in every open 3-D view (left orange,
    right purple), with one time slider; following the live rollouts pauses until "Back to live"."""
    view = request.app.state.viewer
    if view is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE,
                            "the 3-D view is not running; start `dipper serve` with a free --viser-port")
    segment_ids = store.pair(pair_id)
    if segment_ids is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"pair {pair_id} does not exist; use a pair_id from GET /api/pairs/next")
    left, right = (store.segment(i) for i in segment_ids)
    view.show_pair(pair_id, left, right)
    return _out(view)
