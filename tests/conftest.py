"""Shared fixtures: small segments, and the web app on a real SQLite file in tmp_path."""

from __future__ import annotations

import datetime as dt
import sqlite3
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from db import Segment, Store

ADMIN_TOKEN = "test-admin-token"
TABLES = ("segments", "pairs", "labels")


def build_segment(rng: np.random.Generator, steps: int = 3, k: int = 4) -> Segment:
    return Segment(
        env="maze",
        episode=int(rng.integers(100)),
        start_step=0,
        desired_goal=rng.normal(size=3).astype(np.float32),
        higher_obs=rng.normal(size=(steps, 3)).astype(np.float32),
        subgoals=rng.normal(size=(steps, 3)).astype(np.float32),
        achieved=rng.normal(size=(steps, k + 1, 3)).astype(np.float32),
        replay_states=rng.normal(size=(steps, k + 1, 7)),
        step_rewards=rng.normal(size=steps).astype(np.float32),
        context=rng.integers(0, 2, size=110).astype(np.float32),
    )


@pytest.fixture
def make_segment() -> Callable[..., Segment]:
    rng = np.random.default_rng(0)
    return lambda steps=3, k=4: build_segment(rng, steps, k)


class FakeClock:
    """A UTC clock that moves only when told to."""

    def __init__(self) -> None:
        self.now = dt.datetime(2026, 1, 1, 12, 0, 0, tzinfo=dt.timezone.utc)

    def __call__(self) -> dt.datetime:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += dt.timedelta(seconds=seconds)


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def settings(tmp_path):
    from app.settings import Settings

    return Settings.for_run(tmp_path, admin_token=ADMIN_TOKEN, lease_seconds=60, max_body_bytes=16 * 1024,
                            render_clips=False)  # the fake segments of these tests cannot replay in MuJoCo


@pytest.fixture
def app(settings, clock):
    from app.main import create_app

    return create_app(settings, clock=clock)


@pytest.fixture
def client(app) -> Iterator:
    from fastapi.testclient import TestClient

    with TestClient(app, base_url="http://127.0.0.1") as test_client:  # raises any server-side exception in the test
        yield test_client
    assert app.state.internal_errors == 0, "a request reached the last-resort 500 handler"


@pytest.fixture
def store(tmp_path) -> Iterator[Store]:
    """A second connection to the app's store, as the trainer process has."""
    other = Store.for_run(tmp_path)
    yield other
    other.close()


@pytest.fixture
def seed(store, make_segment) -> Callable[[int], tuple[list[int], list[int]]]:
    """``seed(n)``: n pairs of fresh segments; returns (segment ids, pair ids), oldest pair first."""

    def add(pairs: int) -> tuple[list[int], list[int]]:
        segment_ids = store.add_segments([make_segment() for _ in range(2 * pairs)])
        pair_ids = store.add_pairs([(segment_ids[2 * i], segment_ids[2 * i + 1]) for i in range(pairs)])
        return segment_ids, pair_ids

    return add


def table_rows(db_file: Path) -> dict[str, list[tuple]]:
    """Every row of every table, read through a fresh sqlite3 connection."""
    connection = sqlite3.connect(db_file)
    try:
        return {table: connection.execute(f"SELECT * FROM {table} ORDER BY rowid").fetchall() for table in TABLES}
    finally:
        connection.close()


@pytest.fixture
def db_rows(tmp_path) -> Callable[[], dict[str, list[tuple]]]:
    return lambda: table_rows(tmp_path / "dipper.db")
