"""POST /api/labels (an answer) and GET /api/labels/export (every answer, admin only)."""

import asyncio
from collections.abc import Iterator
from typing import Annotated

from fastapi import APIRouter, HTTPException, Query, status
from fastapi.responses import StreamingResponse

from app.api.deps import AdminDep, NowDep, StoreDep
from app.api.schemas import MAX_ID, ErrorOut, LabelCreated, LabelIn, LabelRecordOut
from db import DuplicateLabelError, Store, UnknownPairError

router = APIRouter(prefix="/api/labels", tags=["labels"])

EXPORT_PAGE = 1000  # labels read from the store per query while streaming the export


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    summary="Store one answer",
    responses={
        status.HTTP_400_BAD_REQUEST: {"model": ErrorOut, "description": "the body is not JSON"},
        status.HTTP_404_NOT_FOUND: {"model": ErrorOut, "description": "unknown pair_id"},
        status.HTTP_409_CONFLICT: {"model": ErrorOut, "description": "this annotator already labelled this pair"},
        status.HTTP_413_CONTENT_TOO_LARGE: {"model": ErrorOut, "description": "body over the size limit"},
        status.HTTP_422_UNPROCESSABLE_CONTENT: {"model": ErrorOut, "description": "missing, empty or unknown fields"},
    },
)
async def create_label(body: LabelIn, store: StoreDep, now: NowDep) -> LabelCreated:
    """One annotator's answer for one pair: `left` (segment 1 better), `right`, `equal` or `skip`.

    `shown_at` is taken from the lease `GET /api/pairs/next` gave this annotator (null if the pair
    was never handed to them); `answered_at` is now. An annotator answers a pair once: a second
    answer is refused with 409 and the first one stays. The 201 comes once the label is committed
    (on disk): the store's writer thread commits every label waiting in one transaction.
    """
    try:
        stored = store.submit_label(body.pair_id, body.annotator, body.preference, answered_at=now)
        return LabelCreated(label_id=await asyncio.wrap_future(stored))
    except UnknownPairError:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND,
            f"pair {body.pair_id} does not exist; use a pair_id from GET /api/pairs/next",
        ) from None
    except DuplicateLabelError:
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"{body.annotator!r} already labelled pair {body.pair_id}; the first answer is kept. "
            "Ask GET /api/pairs/next for a new pair",
        ) from None


def _export_lines(store: Store, after: int) -> Iterator[bytes]:
    while True:
        page = store.label_records(after=after, limit=EXPORT_PAGE)
        for record in page:
            yield LabelRecordOut(
                label_id=record.id,
                pair_id=record.pair_id,
                annotator=record.annotator,
                preference=record.preference,
                p_left=record.p_left,
                shown_at=record.shown_at,
                answered_at=record.answered_at,
                segment_1_id=record.segment_1_id,
                segment_2_id=record.segment_2_id,
            ).model_dump_json().encode() + b"\n"
        if len(page) < EXPORT_PAGE:
            return
        after = page[-1].id


@router.get(
    "/export",
    summary="Every label as JSON lines (admin)",
    dependencies=[AdminDep],
    response_class=StreamingResponse,
    responses={
        status.HTTP_200_OK: {
            "content": {"application/x-ndjson": {"schema": LabelRecordOut.model_json_schema()}},
            "description": "one JSON object per line, oldest label first",
        },
        status.HTTP_401_UNAUTHORIZED: {"model": ErrorOut, "description": "missing or wrong admin token"},
    },
)
def export_labels(
    store: StoreDep,
    after: Annotated[int, Query(ge=0, le=MAX_ID, description="only labels with label_id > after")] = 0,
) -> StreamingResponse:
    """Every label (or those after `after`) as `application/x-ndjson`, one object per line:
    label_id, pair_id, annotator, preference, p_left, shown_at, answered_at, segment_1_id (left)
    and segment_2_id (right). Needs `Authorization: Bearer <admin token>`.
    """
    return StreamingResponse(_export_lines(store, after), media_type="application/x-ndjson")
