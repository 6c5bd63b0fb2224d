"""POST /api/annotators (admin token): a personal link for a new annotator;
GET /api/annotators (admin token): every annotator's labels and their quality;
GET /api/annotators/timeline (admin token): labels against pairs over time, and the budget's ETA;
GET /api/annotators/stats?annotator=NAME: how many labels one annotator has given."""

from typing import Annotated

from urllib.parse import urlencode

from fastapi import APIRouter, HTTPException, Query, Request, status

from app.api.deps import AdminDep, NowDep, SettingsDep, StoreDep
from app.api.schemas import (
    ANNOTATOR_PATTERN,
    AnnotatorIn,
    AnnotatorLinkOut,
    AnnotatorName,
    AnnotatorQualityOut,
    AnnotatorStatsOut,
    ErrorOut,
    TimelineOut,
)
from db import DuplicateAnnotatorError
from app.quality import annotator_quality, timeline
from trainer.status import read_status

router = APIRouter(prefix="/api/annotators", tags=["stats"])


def personal_link(base_url: str, annotator: str, token: str) -> str:
    """The labelling page at ``base_url`` for ``annotator``: the page keeps the token and drops it from the address."""
    return f"{base_url.rstrip('/')}/?{urlencode({'annotator': annotator, 'token': token})}"


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    summary="A personal link for a new annotator (admin token)",
    tags=["annotators"],
    dependencies=[AdminDep],
    responses={status.HTTP_401_UNAUTHORIZED: {"model": ErrorOut, "description": "missing or wrong admin token"},
               status.HTTP_409_CONFLICT: {"model": ErrorOut, "description": "that name has a link already"},
               status.HTTP_422_UNPROCESSABLE_CONTENT: {"model": ErrorOut, "description": "missing or bad annotator"}},
)
def add_annotator(body: AnnotatorIn, store: StoreDep, request: Request) -> AnnotatorLinkOut:
    """Make `annotator` a personal token and the page's link with it. With `dipper serve --auth
    tokens` (the default off loopback) only such a token labels under that name. The token is shown
    this once; a name has one link (409 for a second). Needs `Authorization: Bearer <admin token>`."""
    try:
        token = store.add_annotator(body.annotator)
    except DuplicateAnnotatorError:
        raise HTTPException(status.HTTP_409_CONFLICT,
                            f"{body.annotator!r} has a personal link already (its token is shown only when it is "
                            "made); give the person that link, or make one under another name") from None
    return AnnotatorLinkOut(annotator=body.annotator, token=token,
                            url=personal_link(str(request.base_url), body.annotator, token))


@router.get(
    "",
    summary="Every annotator's labels, agreement and pace (admin token)",
    dependencies=[AdminDep],
    responses={status.HTTP_401_UNAUTHORIZED: {"model": ErrorOut, "description": "missing or wrong admin token"}},
)
def annotators(store: StoreDep) -> list[AnnotatorQualityOut]:
    """One row per annotator with a standing label, most labels first: their count, agreement with
    the scripted teacher (on their strict answers, from the segments' task_return) and with the
    other annotators, median seconds per label and when they last answered. Needs
    `Authorization: Bearer <admin token>`."""
    labels = store.label_records()
    returns = store.task_returns(segment for label in labels for segment in (label.segment_1_id, label.segment_2_id))
    return [AnnotatorQualityOut(**vars(row)) for row in annotator_quality(labels, returns)]


@router.get(
    "/timeline",
    summary="Labels against pairs over time, and the label budget's ETA (admin token)",
    dependencies=[AdminDep],
    responses={status.HTTP_401_UNAUTHORIZED: {"model": ErrorOut, "description": "missing or wrong admin token"}},
)
def annotators_timeline(
    store: StoreDep,
    settings: SettingsDep,
    now: NowDep,
    bucket_seconds: Annotated[float, Query(ge=1, le=86_400, description="bucket width in seconds")] = 60,
) -> TimelineOut:
    """Pairs stored and labels answered per bucket since the first of them; both rates over the last
    10 minutes; the trainer's label budget (from status.json), what is left of it and the minutes
    that takes at the current label rate. Needs `Authorization: Bearer <admin token>`."""
    pairs, labels = store.event_times()
    budget = read_status(settings.run_dir)["label_budget"]
    return TimelineOut(**timeline(pairs, labels, now, bucket_seconds=bucket_seconds, label_budget=budget))


@router.get(
    "/stats",
    summary="One annotator's label count",
    responses={422: {"model": ErrorOut, "description": "missing or bad annotator"}},
)
def annotator_stats(
    store: StoreDep,
    annotator: Annotated[AnnotatorName, Query(description="the annotator's name, as in GET /api/pairs/next",
                                               pattern=ANNOTATOR_PATTERN)],
) -> AnnotatorStatsOut:
    """Labels stored for this annotator, over every session (0 for a name never seen)."""
    return AnnotatorStatsOut(annotator=annotator, labels=store.label_count(annotator))
