"""GET /api/clips/{segment_id}.mp4: a segment's rendered clip, from the clip folder only."""

import re

from fastapi import APIRouter, HTTPException, status
from fastapi.responses import FileResponse

from app.api.deps import SettingsDep, StoreDep
from app.api.schemas import MAX_ID, ErrorOut

router = APIRouter(prefix="/api/clips", tags=["clips"])

CLIP_NAME = re.compile(r"([1-9][0-9]{0,18})\.mp4")


@router.get(
    "/{clip_name}",
    summary="A segment's clip (video/mp4)",
    response_class=FileResponse,
    responses={
        status.HTTP_200_OK: {"content": {"video/mp4": {}}, "description": "the clip"},
        status.HTTP_404_NOT_FOUND: {"model": ErrorOut, "description": "bad name, unknown segment or not rendered yet"},
    },
)
def get_clip(clip_name: str, store: StoreDep, settings: SettingsDep) -> FileResponse:
    """`<segment_id>.mp4` from the clip folder (`run_dir/clips`). Any other name, and any file
    that resolves outside the clip folder (a symbolic link out of it), is refused with 404."""
    match = CLIP_NAME.fullmatch(clip_name)
    if match is None or int(match.group(1)) > MAX_ID:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND,
            f"{clip_name!r} is not a clip name; clips are /api/clips/<segment_id>.mp4 as GET /api/pairs/next gives them",
        )
    segment_id = int(match.group(1))
    folder = settings.clip_dir.resolve()
    path = (folder / f"{segment_id}.mp4").resolve()
    if path.parent != folder or not path.is_file():
        if store.segment_exists(segment_id):
            detail = f"segment {segment_id} has no clip yet; the clip renderer has not rendered it"
        else:
            detail = f"segment {segment_id} does not exist; use a segment_id from GET /api/pairs/next"
        raise HTTPException(status.HTTP_404_NOT_FOUND, detail)
    return FileResponse(path, media_type="video/mp4")
