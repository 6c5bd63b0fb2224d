"""How good the labels are: per annotator, agreement with the scripted teacher and with the other
annotators, their pace; over the store, the inter-annotator agreement (Krippendorff's α); and
how fast labels come against pairs (``timeline``, the admin page's plot and ETA).

* ``teacher_agreement``: the share of an annotator's strict answers (left or right) that are the
  answer the default scripted teacher (``trainer.teacher``: rational, far-sighted, "equal" under
  5 mm of progress) gives on the same pair from the two segments' ``task_return``. A teacher's
  "equal" matches no strict answer. None when the annotator gave no strict answer.
* ``peer_agreement``: over the pairs this annotator and others answered (skips left out), the share
  of (their answer, another's answer) couples that are the same answer. None without such a pair.
* ``krippendorff_alpha``: nominal α (``krippendorff`` package) over the pairs with two or more
  answers other than skip, the annotators as coders and left/right/equal as the values: 1 is
  perfect agreement, 0 what chance gives, below 0 systematic disagreement. None when no pair has two
  answers or every answer is the same value (α is then undefined).
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import statistics
from collections import defaultdict
from collections.abc import Iterable, Sequence

import krippendorff
import numpy as np

from db import LabelRecord
from trainer.teacher import ScriptedTeacher, TeacherConfig

STRICT = ("left", "right")
VALUES = {"left": 0.0, "right": 1.0, "equal": 2.0}  # α's nominal values; skip is a missing value


@dataclasses.dataclass(frozen=True)
class AnnotatorQuality:
    annotator: str
    labels: int  # standing answers, skips included
    strict_labels: int  # of them left or right
    teacher_agreement: float | None
    peer_agreement: float | None
    median_seconds_per_label: float | None  # answered_at − shown_at, over the labels with a shown_at
    last_label_at: dt.datetime


def teacher_answer(left_return: float, right_return: float) -> str:
    """What the default scripted teacher answers on a pair whose segments made this much progress."""
    return ScriptedTeacher(TeacherConfig()).label(np.array([left_return]), np.array([right_return]))


def annotator_quality(labels: Sequence[LabelRecord], task_returns: dict[int, float]) -> list[AnnotatorQuality]:
    """One row per annotator of the standing ``labels``, most labels first (then by name);
    ``task_returns`` maps the pairs' segment ids to their ``task_return``."""
    by_annotator: dict[str, list[LabelRecord]] = defaultdict(list)
    by_pair: dict[int, list[LabelRecord]] = defaultdict(list)
    for label in labels:
        by_annotator[label.annotator].append(label)
        if label.preference != "skip":
            by_pair[label.pair_id].append(label)
    rows = []
    for annotator, own in by_annotator.items():
        strict = [label for label in own if label.preference in STRICT]
        judged = [label.preference == teacher_answer(task_returns[label.segment_1_id], task_returns[label.segment_2_id])
                  for label in strict if label.segment_1_id in task_returns and label.segment_2_id in task_returns]
        peers = [label.preference == other.preference for label in own if label.preference != "skip"
                 for other in by_pair[label.pair_id] if other.annotator != annotator]
        seconds = [(label.answered_at - label.shown_at).total_seconds() for label in own if label.shown_at is not None]
        rows.append(AnnotatorQuality(
            annotator=annotator,
            labels=len(own),
            strict_labels=len(strict),
            teacher_agreement=_share(judged),
            peer_agreement=_share(peers),
            median_seconds_per_label=statistics.median(seconds) if seconds else None,
            last_label_at=max(label.answered_at for label in own),
        ))
    return sorted(rows, key=lambda row: (-row.labels, row.annotator))


def krippendorff_alpha(answers: Iterable[tuple[int, str, str]]) -> float | None:
    """Nominal α over (pair_id, annotator, preference) answers (``Store.several_answer_labels``)."""
    answers = [(pair, annotator, VALUES[preference]) for pair, annotator, preference in answers
               if preference in VALUES]
    pairs = sorted({pair for pair, _, _ in answers})
    annotators = sorted({annotator for _, annotator, _ in answers})
    if len(annotators) < 2 or len({value for _, _, value in answers}) < 2:
        return None
    column, row = {pair: i for i, pair in enumerate(pairs)}, {name: i for i, name in enumerate(annotators)}
    data = np.full((len(annotators), len(pairs)), np.nan)
    for pair, annotator, value in answers:
        data[row[annotator], column[pair]] = value
    if not ((~np.isnan(data)).sum(axis=0) >= 2).any():
        return None
    return float(krippendorff.alpha(reliability_data=data, level_of_measurement="nominal",
                                    value_domain=sorted(VALUES.values())))


MAX_BUCKETS = 500  # a longer run widens the buckets rather than send thousands of them


def timeline(pair_times: Sequence[dt.datetime], label_times: Sequence[dt.datetime], now: dt.datetime,
             bucket_seconds: float = 60.0, rate_seconds: float = 600.0, label_budget: int = 0) -> dict:
    """Pairs stored and labels answered per time bucket, from the first of them to ``now``; the
    rates over the last ``rate_seconds`` (per minute); and, with a ``label_budget``, the labels
    left and the minutes they take at the current label rate (None while no label comes)."""
    first = min([*pair_times[:1], *label_times[:1]], default=now)
    span = max((now - first).total_seconds(), 0.0)
    bucket_seconds = max(bucket_seconds, span / MAX_BUCKETS)
    count = int(span // bucket_seconds) + 1
    pairs, labels = [0] * count, [0] * count
    for times, counts in ((pair_times, pairs), (label_times, labels)):
        for moment in times:
            counts[min(max(int((moment - first).total_seconds() // bucket_seconds), 0), count - 1)] += 1
    recent = now - dt.timedelta(seconds=rate_seconds)
    label_rate = sum(moment > recent for moment in label_times) * 60.0 / rate_seconds
    pair_rate = sum(moment > recent for moment in pair_times) * 60.0 / rate_seconds
    left = max(label_budget - len(label_times), 0) if label_budget > 0 else None
    eta = None if left is None else 0.0 if left == 0 else left / label_rate if label_rate > 0 else None
    return {
        "bucket_seconds": bucket_seconds,
        "buckets": [{"start": first + dt.timedelta(seconds=i * bucket_seconds), "pairs": p, "labels": n}
                    for i, (p, n) in enumerate(zip(pairs, labels))],
        "pairs": len(pair_times),
        "labels": len(label_times),
        "pairs_per_minute": pair_rate,
        "labels_per_minute": label_rate,
        "rate_minutes": rate_seconds / 60.0,
        "label_budget": label_budget or None,
        "labels_left": left,
        "eta_minutes": eta,
    }


def _share(matches: list[bool]) -> float | None:
    return sum(matches) / len(matches) if matches else None
