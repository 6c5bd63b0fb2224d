"""Request and response models of the API; their fields and descriptions make up the OpenAPI page."""

from __future__ import annotations

import datetime as dt
import unicodedata
from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field, StringConstraints

from db import PREFERENCES

MAX_ID = 2**63 - 1  # largest id SQLite (and BIGINT) can hold; larger ones would overflow the driver
ANNOTATOR_MAX_LENGTH = 128  # the labels table's annotator column
ANNOTATOR_PATTERN = r"^[^\x00-\x1f\x7f-\x9f]*$"  # no C0 controls, DEL or C1 controls

INVISIBLE_CATEGORIES = ("Cf", "Co", "Cs")  # format (zero-width, bidi overrides), private use, surrogates


def _nfkc(value: object) -> object:
    """One spelling per name: "ａｌｉｃｅ" (full width) and "alice" are one annotator; spaces around it go."""
    return unicodedata.normalize("NFKC", value).strip() if isinstance(value, str) else value


REPLACEMENT_CHARACTER = "\ufffd"  # what a decoder puts where bytes were not text: a name garbled on its way


def _visible(name: str) -> str:
    if REPLACEMENT_CHARACTER in name:
        raise ValueError("must not contain U+FFFD (REPLACEMENT CHARACTER): the name was garbled on its way "
                         "(not UTF-8?); type it again in plain letters")
    bad = next((c for c in name if unicodedata.category(c) in INVISIBLE_CATEGORIES), None)
    if bad is not None:
        raise ValueError(f"must not contain invisible or formatting characters (U+{ord(bad):04X}, "
                         f"{unicodedata.name(bad, 'unnamed')}); type the name in plain letters")
    return name


AnnotatorName = Annotated[
    str,
    BeforeValidator(_nfkc),
    # C0 controls, DEL and C1 controls
    StringConstraints(min_length=1, max_length=ANNOTATOR_MAX_LENGTH,
                      pattern=ANNOTATOR_PATTERN),
    AfterValidator(_visible),
]
RowId = Annotated[int, Field(strict=True, ge=1, le=MAX_ID)]


class ErrorOut(BaseModel):
    detail: str = Field(description="what is wrong with the request and how to fix it")


class HealthOut(BaseModel):
    status: Literal["ok", "degraded"] = "ok"
    detail: str | None = Field(default=None, description="what is wrong, when degraded")


class ClipRef(BaseModel):
    segment_id: int
    clip_url: str = Field(description="where the segment's clip is served, /api/clips/<segment_id>.mp4")


class NextPairOut(BaseModel):
    pair_id: int
    left: ClipRef = Field(description="segment 1 of the pair; answer 'left' to prefer it")
    right: ClipRef = Field(description="segment 2 of the pair; answer 'right' to prefer it")
    shown_at: dt.datetime = Field(description="when this pair was first shown to this annotator (UTC)")
    leased_until: dt.datetime = Field(description="other annotators do not get this pair before then (UTC)")


class PairOut(BaseModel):
    """What the page tells the annotator about a pair besides its clips."""

    pair_id: int
    env: str = Field(description="the task: maze, push, pick_and_place or kitchen")
    left: ClipRef = Field(description="segment 1 of the pair")
    right: ClipRef = Field(description="segment 2 of the pair")
    same_scene: bool = Field(description="both clips show the same scene (on the maze: the same walls)")
    same_start: bool = Field(description="both clips start from the same state")
    same_goal: bool = Field(description="both clips have the same desired goal")


class LabelIn(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"pair_id": 1, "annotator": "alice", "preference": "left"}]},
    )

    pair_id: RowId = Field(description="the pair_id from GET /api/pairs/next")
    annotator: AnnotatorName = Field(description="who answers; the same name as in GET /api/pairs/next")
    preference: Literal["left", "right", "equal", "skip"] = Field(
        description="left or right: that segment made better progress; equal: no difference; skip: can't tell"
    )


assert tuple(LabelIn.model_fields["preference"].annotation.__args__) == PREFERENCES  # one list of answers


class LabelCreated(BaseModel):
    label_id: int = Field(description="the stored label; DELETE /api/labels/{label_id}?annotator=NAME undoes it")


class SegmentOut(BaseModel):
    segment_id: int
    env: str
    episode: int
    start_step: int
    num_steps: int = Field(description="L, the higher-level steps in the segment")
    desired_goal: list[float | None] = Field(description="g*, shape (G,); null marks a non-finite value")
    subgoals: list[list[float | None]] = Field(description="g_t proposed at each step, shape (L, G)")
    achieved_start: list[list[float | None]] = Field(description="achieved goal when each step began, shape (L, G)")
    achieved_end: list[list[float | None]] = Field(description="achieved goal when each step ended, shape (L, G)")
    achieved: list[list[list[float | None]]] = Field(
        description="achieved goal at each of the k + 1 low-level instants of each step, shape (L, k + 1, G)"
    )
    step_rewards: list[float | None] = Field(description="the teacher's progress measure per step, shape (L,)")
    task_return: float | None = Field(description="sum of step_rewards; higher is better")


class StatsOut(BaseModel):
    segments: int = Field(description="segments in the store")
    pairs: int = Field(description="pairs in the store")
    pairs_ready: int = Field(description="pairs nobody has labelled yet")
    pairs_leased: int = Field(description="pairs on an annotator's screen right now (unexpired lease)")
    pairs_retired: int = Field(description="pairs the trainer retired unlabelled, to keep the queue to its freshest "
                                           "--max-pairs-waiting (kept in the store, shown to nobody new)")
    labels: int = Field(description="labels in the store, all annotators")
    env_steps: int = Field(description="from the trainer's status.json (0 until it writes one)")
    episodes: int
    sac_updates: int
    dpo_updates: int
    success_rate: float
    status_updated_at: str | None = Field(description="when the trainer last wrote status.json (ISO 8601)")
    label_budget: int = Field(description="the trainer's --label-budget, from status.json (0 until it writes one)")
    pairs_answered_twice: int = Field(
        description="pairs with two or more answers other than skip (what agreement_alpha is computed over)")
    agreement_alpha: float | None = Field(
        description="inter-annotator agreement, Krippendorff's nominal α over those pairs (1: perfect, 0: chance); "
                    "null when no pair has two answers or all answers are the same")


class LabelRecordOut(BaseModel):
    """One line of GET /api/labels/export."""

    label_id: int
    pair_id: int
    annotator: str
    preference: Literal["left", "right", "equal", "skip"]
    p_left: float | None = Field(description="P(left preferred): 1, 0, 0.5, or null for skip")
    shown_at: dt.datetime | None
    answered_at: dt.datetime
    segment_1_id: int = Field(description="the left segment")
    segment_2_id: int = Field(description="the right segment")
    retracted_at: dt.datetime | None = Field(
        default=None, description="when its annotator undid it (only with ?include_retracted=true; null: it stands)")


class LegendMarkerOut(BaseModel):
    name: str = Field(description="the marker: 'goal' or 'subgoal'")
    description: str = Field(description="what the marker shows, for the page's legend")
    css_color: str = Field(description="its colour as CSS, e.g. '#ff0000'")
    rgba: list[float] = Field(description="its colour as the clip renderer draws it: red, green, blue, alpha, 0 to 1")


class AnnotatorQualityOut(BaseModel):
    """One row of GET /api/annotators (app/quality.py says how each figure is computed)."""

    annotator: str
    labels: int = Field(description="answers given and not undone, skips included")
    strict_labels: int = Field(description="of them left or right")
    teacher_agreement: float | None = Field(
        description="share of the strict answers that are the scripted teacher's answer on the same pair (from the "
                    "two segments' task_return); null without strict answers")
    peer_agreement: float | None = Field(
        description="share of (this annotator's answer, another's answer on the same pair) couples that agree, "
                    "skips left out; null when no pair was answered by someone else too")
    median_seconds_per_label: float | None = Field(
        description="median of answered_at − shown_at; null when no answer came through a lease")
    last_label_at: dt.datetime


class TimelineBucketOut(BaseModel):
    start: dt.datetime = Field(description="start of the bucket (UTC)")
    pairs: int = Field(description="pairs stored in it")
    labels: int = Field(description="labels answered in it (undone ones left out)")


class TimelineOut(BaseModel):
    """GET /api/annotators/timeline: labels against pairs over time, and the budget's ETA."""

    bucket_seconds: float = Field(description="bucket width (widened so a long run has at most 500 buckets)")
    buckets: list[TimelineBucketOut] = Field(description="from the first pair or label to now, oldest first")
    pairs: int
    labels: int
    pairs_per_minute: float = Field(description="pairs stored per minute over the last rate_minutes")
    labels_per_minute: float = Field(description="labels answered per minute over the last rate_minutes")
    rate_minutes: float
    label_budget: int | None = Field(description="the trainer's --label-budget (status.json); null before it writes one")
    labels_left: int | None = Field(description="label_budget − labels, at least 0")
    eta_minutes: float | None = Field(description="labels_left at labels_per_minute; null while no label comes")


class AnnotatorIn(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"annotator": "alice"}]})

    annotator: AnnotatorName = Field(description="the name the person's labels are stored under")


class AnnotatorLinkOut(BaseModel):
    annotator: str
    token: str = Field(description="the personal token (shown this once: the store keeps only its SHA-256); "
                                   "send it as 'Authorization: Bearer <token>'")
    url: str = Field(description="the labelling page with the name and token in it: give this link to the person")


class AnnotatorStatsOut(BaseModel):
    annotator: str
    labels: int = Field(description="labels this annotator has given, all sessions")
