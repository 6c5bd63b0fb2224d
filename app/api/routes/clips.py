"""GET /api/clips/{segment_id}.mp4: a segment's clip, from the clip folder only.

A clip not rendered yet is rendered on demand by the app's ``ClipWorker`` (its thread owns the
renderer; this request waits for it). Unknown segments get 404, a failed or timed-out render 503
with ``Retry-After``. With rendering off (``DIPPER_RENDER_CLIPS=0``) a missing clip stays a 404.
"""

import re

from fastapi import APIRouter, HTTPException, Request, status
from fastapi.responses import FileResponse

from app.api.deps import SettingsDep, StoreDep
from app.api.schemas import MAX_ID, ErrorOut
from app.clip_worker import ClipUnavailable, UnknownSegment

router = APIRouter(prefix="/api/clips", tags=["clips"])

CLIP_NAME = re.compile(r"([1-9][0-9]{0,18})\.mp4")
RETRY_AFTER_SECONDS = 5


@router.get(
    "/{clip_name}",
    summary="A segment's clip (video/mp4)",
    response_class=FileResponse,
    responses={
        status.HTTP_200_OK: {"content": {"video/mp4": {}}, "description": "the clip"},
        status.HTTP_404_NOT_FOUND: {
            "model": ErrorOut, "description": "bad name, unknown segment, or not rendered with rendering off",
        },
        status.HTTP_503_SERVICE_UNAVAILABLE: {
            "model": ErrorOut, "description": "the clip could not be rendered now; retry after `Retry-After` seconds",
        },
    },
)
def get_clip(clip_name: str, store: StoreDep, settings: SettingsDep, request: Request) -> FileResponse:
    """`<segment_id>.mp4` from the clip folder (`run_dir/clips`), rendered first if it is missing
    (the request waits, up to 30 s). Any other name, and any file that resolves outside the clip
    folder (a symbolic link out of it), is refused with 404."""
    match = CLIP_NAME.fullmatch(clip_name)
    if match is None or int(match.group(1)) > MAX_ID:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND,
            f"{clip_name!r} is not a clip name; clips are /api/clips/<segment_id>.mp4 as GET /api/pairs/next gives them",
        )
    segment_id = int(match.group(1))
    folder = settings.clip_dir.resolve()
    path = (folder / f"{segment_id}.mp4").resolve()
    if path.parent != folder:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"{clip_name!r} resolves outside the clip folder; it is not served")
    if not path.is_file():
        unknown = f"segment {segment_id} does not exist; use a segment_id from GET /api/pairs/next"
        if not store.segment_exists(segment_id):
            raise HTTPException(status.HTTP_404_NOT_FOUND, unknown)
        worker = getattr(request.app.state, "clip_worker", None)
        if worker is None:
            raise HTTPException(  # nothing will render it: asking again does not help
                status.HTTP_404_NOT_FOUND,
                f"segment {segment_id} has no clip yet and clip rendering is off (DIPPER_RENDER_CLIPS=0); "
                "start the server with DIPPER_RENDER_CLIPS=1 or render the clips beforehand",
            )
        try:
            rendered = worker.ensure_clip(segment_id)
        except UnknownSegment:
            raise HTTPException(status.HTTP_404_NOT_FOUND, unknown) from None
        except ClipUnavailable as exc:
            raise HTTPException(
                status.HTTP_503_SERVICE_UNAVAILABLE,
                f"the clip of segment {segment_id} is not available: {exc}; retry in {RETRY_AFTER_SECONDS} s",
                headers={"Retry-After": str(RETRY_AFTER_SECONDS)},
            ) from None
        path = rendered.resolve()
        if path.parent != folder or not path.is_file():  # the same checks on what was written
            raise HTTPException(status.HTTP_404_NOT_FOUND, f"{clip_name!r} resolves outside the clip folder; it is not served")
    return FileResponse(path, media_type="video/mp4")
