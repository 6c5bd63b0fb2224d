"""POST /api/labels (an answer), DELETE /api/labels/{label_id} (its annotator undoes it) and
GET /api/labels/export (every answer, admin only)."""

import asyncio
from collections.abc import Iterator
from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Query, Response, status
from fastapi.responses import StreamingResponse

from app.api.deps import (
    ANNOTATOR_SECURITY, AdminDep, AnnotatorTokenDep, LabellingDep, NowDep, SettingsDep, StoreDep, check_named,
)
from app.api.schemas import ANNOTATOR_PATTERN, MAX_ID, AnnotatorName, ErrorOut, LabelCreated, LabelIn, LabelRecordOut
from db import (
    AlreadyRetractedError,
    DuplicateLabelError,
    LabelStoreError,
    NotYourLabelError,
    Store,
    UndoTooLateError,
    UnknownLabelError,
    UnknownPairError,
)
from db.store import SQLITE_TIMEOUT_S

router = APIRouter(prefix="/api/labels", tags=["labels"])

EXPORT_PAGE = 1000  # labels read from the store per query while streaming the export
LABEL_TIMEOUT_SECONDS = SQLITE_TIMEOUT_S + 15.0
"""How long POST /api/labels waits for the writer's commit before answering 503: longer than a busy
SQLite waits for its lock (``db.store.SQLITE_TIMEOUT_S``), so the store's own error comes first."""


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    summary="Store one answer",
    openapi_extra=ANNOTATOR_SECURITY,
    responses={
        status.HTTP_400_BAD_REQUEST: {"model": ErrorOut, "description": "the body is not JSON"},
        status.HTTP_401_UNAUTHORIZED: {"model": ErrorOut, "description": "--auth tokens: no or unknown annotator token"},
        status.HTTP_403_FORBIDDEN: {"model": ErrorOut, "description": "--auth tokens: the token is another annotator's"},
        status.HTTP_404_NOT_FOUND: {"model": ErrorOut, "description": "unknown pair_id"},
        status.HTTP_409_CONFLICT: {"model": ErrorOut, "description": "this annotator already labelled this pair, or "
                                   "(--auth tokens) the pair was not handed to them"},
        status.HTTP_413_CONTENT_TOO_LARGE: {"model": ErrorOut, "description": "body over the size limit"},
        status.HTTP_422_UNPROCESSABLE_CONTENT: {"model": ErrorOut, "description": "missing, empty or unknown fields"},
        status.HTTP_503_SERVICE_UNAVAILABLE: {"model": ErrorOut, "description": "the store failed: nothing stored, retry"},
    },
)
async def create_label(body: LabelIn, context: LabellingDep) -> LabelCreated:
    """One annotator's answer for one pair: `left` (segment 1 better), `right`, `equal` or `skip`.

    `shown_at` is taken from the lease `GET /api/pairs/next` gave this annotator (null if the pair
    was never handed to them); `answered_at` is now. An annotator answers a pair once: a second
    answer is refused with 409 and the first one stays. The 201 comes once the label is committed
    (on disk): the store's writer thread commits every label waiting in one transaction. With
    `dipper serve --auth tokens` it needs the annotator's token, and takes a label only for a pair
    `GET /api/pairs/next` handed to that annotator (409 otherwise).
    """
    store, _, now, authenticated = context
    check_named(authenticated, body.annotator)
    if authenticated is not None and not store.was_handed(body.pair_id, body.annotator):
        if store.pair(body.pair_id) is None:
            raise HTTPException(status.HTTP_404_NOT_FOUND,
                                f"pair {body.pair_id} does not exist; use a pair_id from GET /api/pairs/next")
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"pair {body.pair_id} was not handed to {body.annotator!r} (by this server since it started), so the "
            "label is not taken: label the pairs GET /api/pairs/next gives you",
        )
    try:
        stored = store.submit_label(body.pair_id, body.annotator, body.preference, answered_at=now)
        return LabelCreated(label_id=await asyncio.wait_for(asyncio.wrap_future(stored), LABEL_TIMEOUT_SECONDS))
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
    except LabelStoreError as exc:
        raise HTTPException(
            status.HTTP_503_SERVICE_UNAVAILABLE,
            f"the label was not stored: {exc}; nothing was stored, send the same answer again in a moment "
            "(GET /api/health says when the store is back)",
        ) from None
    except TimeoutError:
        raise HTTPException(
            status.HTTP_503_SERVICE_UNAVAILABLE,
            f"the store did not confirm the label within {LABEL_TIMEOUT_SECONDS:g} s; it may still be stored: "
            "send the same answer again (409 then means it was)",
        ) from None


@router.delete(
    "/{label_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    summary="Undo one's own answer",
    response_class=Response,
    responses={
        status.HTTP_401_UNAUTHORIZED: {"model": ErrorOut, "description": "--auth tokens: no or unknown annotator token"},
        status.HTTP_403_FORBIDDEN: {"model": ErrorOut, "description": "another annotator gave this label, or "
                                    "(--auth tokens) the token is another annotator's"},
        status.HTTP_404_NOT_FOUND: {"model": ErrorOut, "description": "no such label, or it was undone already"},
        status.HTTP_409_CONFLICT: {"model": ErrorOut, "description": "the label is older than the undo window"},
        status.HTTP_422_UNPROCESSABLE_CONTENT: {"model": ErrorOut, "description": "missing or bad annotator"},
    },
)
def undo_label(
    store: StoreDep,
    settings: SettingsDep,
    now: NowDep,
    label_id: Annotated[int, Path(ge=1, le=MAX_ID, description="the label_id POST /api/labels answered")],
    annotator: Annotated[AnnotatorName, Query(description="who gave the label; only they may undo it",
                                               pattern=ANNOTATOR_PATTERN)],
    authenticated: AnnotatorTokenDep,
) -> Response:
    """Undo a label its annotator gave at most `undo_seconds` ago (`dipper serve --undo-seconds`,
    default 600). Nothing is deleted: the store keeps the label with its `retracted_at`. It leaves
    the export (unless `?include_retracted=true`), the counts and, at its next poll (within 2 s),
    the trainer's DPO data. The annotator may answer the pair again: `GET /api/pairs/next` gives
    them that pair next. With `dipper serve --auth tokens` it needs the annotator's token.
    """
    check_named(authenticated, annotator)
    try:
        store.retract_label(label_id, annotator, now=now, within_seconds=settings.undo_seconds)
    except UnknownLabelError:
        raise HTTPException(status.HTTP_404_NOT_FOUND,
                            f"label {label_id} does not exist; undo with the label_id POST /api/labels answered") from None
    except NotYourLabelError:
        raise HTTPException(status.HTTP_403_FORBIDDEN,
                            f"label {label_id} was given by another annotator, not {annotator!r}; only its annotator "
                            "may undo it: send their name as ?annotator=") from None
    except AlreadyRetractedError as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND,
                            f"{exc}; there is nothing left to undo. Answer the pair again with POST /api/labels") from None
    except UndoTooLateError as exc:
        if settings.undo_seconds <= 0:
            raise HTTPException(status.HTTP_409_CONFLICT,
                                "undo is off on this server (--undo-seconds 0), so the label stays; start "
                                "`dipper serve` with --undo-seconds N (or DIPPER_UNDO_SECONDS) to allow it") from None
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"label {label_id} was given at {exc.label.answered_at.isoformat()}, more than the undo window of "
            f"{settings.undo_seconds:g} s ago, so it stays: undo an answer within {settings.undo_seconds:g} s of "
            "giving it (`dipper serve --undo-seconds` or DIPPER_UNDO_SECONDS sets the window)",
        ) from None
    return Response(status_code=status.HTTP_204_NO_CONTENT)


def _export_lines(store: Store, after: int, include_retracted: bool) -> Iterator[bytes]:
    while True:
        page = store.label_records(after=after, limit=EXPORT_PAGE, include_retracted=include_retracted)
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
                retracted_at=record.retracted_at,
            ).model_dump_json(exclude=None if include_retracted else {"retracted_at"}).encode() + b"\n"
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
    include_retracted: Annotated[bool, Query(description="also the labels their annotators undid")] = False,
) -> StreamingResponse:
    """Every label (or those after `after`) as `application/x-ndjson`, one object per line:
    label_id, pair_id, annotator, preference, p_left, shown_at, answered_at, segment_1_id (left)
    and segment_2_id (right). Undone labels are left out; with `include_retracted=true` they are
    listed too, and every line has `retracted_at` (null for a label that stands). Needs
    `Authorization: Bearer <admin token>`.
    """
    return StreamingResponse(_export_lines(store, after, include_retracted), media_type="application/x-ndjson")
