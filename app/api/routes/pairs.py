"""GET /api/pairs/next: the next pair of segments for an annotator to compare; GET /api/pairs/{pair_id}:
what the page says about a pair (its task, and whether both clips start alike)."""

from typing import Annotated

from fastapi import APIRouter, BackgroundTasks, HTTPException, Path, Query, Response, status

from app.api.deps import ANNOTATOR_SECURITY, LabellingDep, StoreDep, check_named
from app.api.schemas import ANNOTATOR_PATTERN, MAX_ID, AnnotatorName, ClipRef, ErrorOut, NextPairOut, PairOut
from db import shared_start

router = APIRouter(prefix="/api/pairs", tags=["pairs"])


def clip_ref(segment_id: int) -> ClipRef:
    return ClipRef(segment_id=segment_id, clip_url=f"/api/clips/{segment_id}.mp4")


@router.get(
    "/next",
    summary="Lease the next pair to label",
    openapi_extra=ANNOTATOR_SECURITY,
    response_model=NextPairOut,
    responses={
        status.HTTP_204_NO_CONTENT: {"description": "no pair is ready for this annotator now; ask again later "
                                     "(the trainer is told, and with random pairing forms pairs at once)"},
        status.HTTP_401_UNAUTHORIZED: {"model": ErrorOut, "description": "--auth tokens: no or unknown annotator token"},
        status.HTTP_403_FORBIDDEN: {"model": ErrorOut, "description": "--auth tokens: the token is another annotator's"},
        status.HTTP_422_UNPROCESSABLE_CONTENT: {"model": ErrorOut, "description": "missing or bad annotator"},
    },
)
async def next_pair(
    context: LabellingDep,
    annotator: Annotated[AnnotatorName, Query(description="who will label; 1 to 128 characters",
                                               pattern=ANNOTATOR_PATTERN)],
    background: BackgroundTasks,
) -> NextPairOut | Response:
    """The pair this annotator should label next, leased to them for `lease_seconds` (default 60).

    Order: the pair they already hold (a reload shows the same pair), else the oldest pair nobody
    labelled, else the oldest pair others labelled but they did not. A pair they labelled never
    comes back. A pair leased to another annotator is not handed out until the lease expires,
    even when nothing else is left (then 204), so two people never label one pair at once by
    accident. Answer with `POST /api/labels`; the label's `shown_at` is this first showing. A 204
    is recorded (after the answer, at most once a second) for the trainer: with random pairing it
    forms a feedback round at its next label poll instead of waiting for `--feedback-every` episodes.
    With `dipper serve --auth tokens` it needs `Authorization: Bearer <the annotator's token>`.
    """
    store, settings, now, authenticated = context
    check_named(authenticated, annotator)
    # On the event loop, not the thread pool: leases are in memory and the store only reads the
    # few pairs and labels added since the last call (db/pair_queue.py), far less than a thread hop.
    lease = store.next_pair(annotator, now=now, lease_seconds=settings.lease_seconds)
    if lease is None:
        background.add_task(store.want_pairs)  # a write: off the event loop, after the answer
        return Response(status_code=status.HTTP_204_NO_CONTENT)
    return NextPairOut(
        pair_id=lease.pair_id,
        left=clip_ref(lease.segment_1_id),
        right=clip_ref(lease.segment_2_id),
        shown_at=lease.shown_at,
        leased_until=lease.leased_until,
    )


@router.get(
    "/{pair_id}",
    summary="A pair's task and what its two clips share",
    responses={status.HTTP_404_NOT_FOUND: {"model": ErrorOut, "description": "no such pair"}},
)
def get_pair(
    pair_id: Annotated[int, Path(ge=1, le=MAX_ID, description="a pair_id from GET /api/pairs/next")],
    store: StoreDep,
) -> PairOut:
    """The pair's task and whether its two segments begin in the same scene (maze walls), from the
    same state and with the same desired goal: with `--pairing same-start` the first segments of a
    twin share all three, and the page says so; otherwise it warns which differ."""
    segments = store.pair(pair_id)
    first, second = (store.segment(i) for i in segments) if segments is not None else (None, None)
    if first is None or second is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND,
                            f"pair {pair_id} does not exist; use a pair_id from GET /api/pairs/next")
    shared = shared_start(first, second)
    return PairOut(pair_id=pair_id, env=first.env, left=clip_ref(first.id), right=clip_ref(second.id),
                   same_scene=shared.scene, same_start=shared.start, same_goal=shared.goal)
