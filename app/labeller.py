"""The scripted labeller of ``dipper label``: labels pairs over HTTP only, as a person would.

It uses the public REST contract and nothing else: ask for a pair, read both segments' progress
(``step_rewards``, whose sum is ``task_return``), answer with a B-Pref scripted teacher.
"""

from __future__ import annotations

import time

import httpx
import numpy as np

from trainer.teacher import ScriptedTeacher


class LabellerError(RuntimeError):
    """The server answered something the labeller cannot go on from."""


def label_over_http(url: str, annotator: str, teacher: ScriptedTeacher, max_labels: int | None,
                    idle_timeout: float, poll: float = 0.2, on_label=None, token: str | None = None) -> int:
    """Label until ``max_labels`` are given or no pair came for ``idle_timeout`` seconds; returns the
    count. ``token``: the annotator's personal token, for a server with ``--auth tokens``."""
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    with httpx.Client(base_url=url.rstrip("/"), timeout=30.0, headers=headers) as client:
        return label_pairs(client, annotator, teacher, max_labels, idle_timeout, poll, on_label)


def label_pairs(client: httpx.Client, annotator: str, teacher: ScriptedTeacher, max_labels: int | None,
                idle_timeout: float, poll: float = 0.2, on_label=None) -> int:
    """``label_over_http`` through an open client (its ``base_url`` the server's)."""
    given = 0
    idle_since = time.monotonic()
    while max_labels is None or given < max_labels:
        response = client.get("/api/pairs/next", params={"annotator": annotator})
        if response.status_code == 204:
            if time.monotonic() - idle_since > idle_timeout:
                break
            time.sleep(poll)
            continue
        _check(response)
        pair = response.json()
        rewards = [np.asarray(_check(client.get(f"/api/segments/{pair[side]['segment_id']}")).json()["step_rewards"],
                              dtype=np.float64) for side in ("left", "right")]
        preference = teacher.label(rewards[0], rewards[1])
        answer = client.post("/api/labels", json={"pair_id": pair["pair_id"], "annotator": annotator,
                                                  "preference": preference})
        if answer.status_code == 409:  # labelled meanwhile from another window of this annotator
            continue
        _check(answer)
        given += 1
        idle_since = time.monotonic()
        if on_label is not None:
            on_label(given, preference)
    return given


def _check(response: httpx.Response) -> httpx.Response:
    if response.status_code >= 400:
        try:
            detail = response.json().get("detail")
        except ValueError:
            detail = response.text[:200]
        raise LabellerError(f"{response.request.method} {response.request.url.path} answered "
                            f"{response.status_code}: {detail}")
    return response
