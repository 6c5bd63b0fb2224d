"""The store, its label writer, its migrations and the API on a real PostgreSQL server.

A session fixture runs Debian's PostgreSQL (``apt-get install -y postgresql``; ``.ci/run`` does it)
from ``initdb`` in a temporary folder, as the ``postgres`` user when the tests run as root (the
server refuses root), listening on a Unix socket in that folder only; each test gets a database of
its own, reached through ``DIPPER_DATABASE_URL``-style URLs (``postgresql+psycopg://``, psycopg 3).
"""

from __future__ import annotations

import dataclasses
import glob
import os
import shutil
import subprocess
import tempfile
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from conftest import ADMIN_TOKEN, build_segment
from db import DuplicateLabelError, Store, StoreSchemaError, UnknownPairError


def _pg_bin() -> Path | None:
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    return Path(found[-1]).parent if found else (Path(shutil.which("initdb")).parent if shutil.which("initdb") else None)


def _as_server_user(args: list[str], folder: Path) -> subprocess.CompletedProcess:
    if os.geteuid() == 0:  # PostgreSQL refuses to run as root
        command = " ".join(f"'{a}'" for a in args)
        args = ["su", "postgres", "-s", "/bin/sh", "-c", command]
    return subprocess.run(args, capture_output=True, text=True, timeout=120, cwd=folder)


@pytest.fixture(scope="session")
def postgres() -> Iterator[str]:
    """The Unix-socket folder of a running PostgreSQL server (trust authentication, no TCP)."""
    bin_dir = _pg_bin()
    if bin_dir is None:
        pytest.skip("PostgreSQL is not installed (apt-get install -y postgresql; .ci/run does it)")
    pytest.importorskip("psycopg", reason="psycopg 3 is not installed (pip install -e '.[test]')")
    folder = Path(tempfile.mkdtemp(prefix="dipper-pg-"))
    if os.geteuid() == 0:
        shutil.chown(folder, "postgres", "postgres")
    data = folder / "data"
    made = _as_server_user([str(bin_dir / "initdb"), "-D", str(data), "-A", "trust", "-U", "postgres",
                            "--no-sync"], folder)
    assert made.returncode == 0, made.stderr
    options = f"-c listen_addresses='' -c unix_socket_directories={folder} -c fsync=off"
    started = _as_server_user([str(bin_dir / "pg_ctl"), "-D", str(data), "-l", str(folder / "log"), "-o", options,
                               "-w", "start"], folder)
    assert started.returncode == 0, started.stderr + (folder / "log").read_text()
    try:
        yield str(folder)
    finally:
        _as_server_user([str(bin_dir / "pg_ctl"), "-D", str(data), "-m", "immediate", "stop"], folder)
        shutil.rmtree(folder, ignore_errors=True)


@pytest.fixture
def pg_url(postgres) -> str:
    """A new, empty database on the server."""
    from sqlalchemy import create_engine

    name = f"t_{uuid.uuid4().hex[:12]}"
    admin = create_engine(f"postgresql+psycopg://postgres@/postgres?host={postgres}", isolation_level="AUTOCOMMIT")
    with admin.connect() as connection:
        connection.exec_driver_sql(f"CREATE DATABASE {name}")
    admin.dispose()
    return f"postgresql+psycopg://postgres@/{name}?host={postgres}"


def test_segments_pairs_labels_and_undo_round_trip(pg_url):
    rng = np.random.default_rng(0)
    store = Store(pg_url)
    try:
        segments = [build_segment(rng) for _ in range(4)]
        ids = store.add_segments(segments)
        pairs = store.add_pairs([(ids[0], ids[1]), (ids[2], ids[3])])
        loaded = store.segment(ids[2])
        assert np.array_equal(loaded.subgoals, segments[2].subgoals) and loaded.env == "maze"
        lease = store.next_pair("ann")
        assert lease.pair_id == pairs[0] and (lease.segment_1_id, lease.segment_2_id) == (ids[0], ids[1])
        first = store.add_label(pairs[0], "ann", "left")
        with pytest.raises(DuplicateLabelError):
            store.add_label(pairs[0], "ann", "right")
        with pytest.raises(UnknownPairError):
            store.add_label(10_000, "ann", "left")
        record = store.retract_label(first, "ann", now=store.label_records()[0].answered_at)
        assert record.retracted_at is not None and store.label_records() == []
        again = store.add_label(pairs[0], "ann", "right")  # one *standing* answer: the partial unique index
        assert [(r.id, r.preference) for r in store.label_records(include_retracted=True)] == [(first, "left"),
                                                                                              (again, "right")]
        assert store.retracted_label_ids() == {first}
        assert store.counts() == {"segments": 4, "pairs": 2, "labels": 1}
        assert store.retire_waiting(keep=0) == 1 and store.pairs_waiting() == 0  # pair 2 had no label
        assert store.want_pairs() and store.pairs_wanted_at() is not None
        token = store.add_annotator("bob")
        assert store.annotator_of_token(token) == "bob" and store.annotator_of_token("nope") is None
    finally:
        store.close()


def test_group_commit_stores_every_acknowledged_label_of_many_threads(pg_url):
    """Eight threads answer 200 pairs at once through the writer's group commit: every label that
    was acknowledged is in the database, once, and the refused second answers are not."""
    rng = np.random.default_rng(1)
    store = Store(pg_url)
    try:
        ids = store.add_segments([build_segment(rng) for _ in range(2)])
        pair_ids = store.add_pairs([(ids[0], ids[1])] * 25)
        acknowledged, refused, lock = [], [], threading.Lock()

        def answer(worker: int) -> None:
            for pair_id in pair_ids:
                future = store.submit_label(pair_id, f"w{worker}", "left" if worker % 2 else "equal")
                try:
                    label_id = future.result(timeout=60)
                except DuplicateLabelError:
                    with lock:
                        refused.append(pair_id)
                    continue
                with lock:
                    acknowledged.append(label_id)
            duplicate = store.submit_label(pair_ids[0], f"w{worker}", "skip")
            with pytest.raises(DuplicateLabelError):
                duplicate.result(timeout=60)

        threads = [threading.Thread(target=answer, args=(w,)) for w in range(8)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(timeout=120)
        assert refused == [] and len(acknowledged) == 200
        other = Store(pg_url)  # a second process's view, as the trainer has
        try:
            assert sorted(r.id for r in other.label_records()) == sorted(acknowledged)
            assert other.counts()["labels"] == 200
        finally:
            other.close()
    finally:
        store.close()


def test_the_first_revision_upgrades_to_the_models_and_a_newer_one_is_refused(pg_url):
    from alembic import command
    from alembic.autogenerate import compare_metadata
    from alembic.runtime.migration import MigrationContext
    from sqlalchemy import create_engine

    from db.migrate import _config, head_revision
    from db.models import Base

    engine = create_engine(pg_url)
    with engine.connect() as connection:  # a store as the first revision made it, with a label
        config = _config()
        config.attributes["connection"] = connection
        command.upgrade(config, "0001")
        connection.exec_driver_sql("INSERT INTO segments VALUES (1, 'maze', 0, 0, 3, 0.5, '\\x00', now()), "
                                   "(2, 'maze', 0, 0, 3, 0.5, '\\x00', now())")
        connection.exec_driver_sql("INSERT INTO pairs VALUES (1, 1, 2, now())")
        connection.exec_driver_sql("INSERT INTO labels VALUES (7, 1, 'ann', 'left', 1.0, NULL, now())")
        connection.commit()
    Store(pg_url).close()
    with engine.connect() as connection:
        assert compare_metadata(MigrationContext.configure(connection), Base.metadata) == []
        assert MigrationContext.configure(connection).get_current_revision() == head_revision()
        assert connection.exec_driver_sql("SELECT id, annotator, retracted_at FROM labels").fetchall() == [
            (7, "ann", None)]
        connection.exec_driver_sql("UPDATE alembic_version SET version_num = '9999'")
        connection.commit()
    with pytest.raises(StoreSchemaError, match="made by a newer dipper"):
        Store(pg_url)
    engine.dispose()


def test_processes_opening_one_new_database_at_once_take_turns(pg_url):
    import sys

    code = ("import sys, time; from db import Store; t = float(sys.argv[2]); time.sleep(max(0, t - time.time()));"
            "Store(sys.argv[1]).close()")
    start = time.time() + 4
    procs = [subprocess.Popen([sys.executable, "-c", code, pg_url, str(start)], stderr=subprocess.PIPE, text=True,
                              cwd=Path(__file__).resolve().parent.parent) for _ in range(4)]
    errors = [p.communicate(timeout=120)[1] for p in procs]
    assert [p.returncode for p in procs] == [0] * 4, "\n".join(errors)


def test_the_api_labels_and_exports_through_postgresql(pg_url, tmp_path, clock):
    from fastapi.testclient import TestClient

    from app.main import create_app
    from app.settings import Settings

    rng = np.random.default_rng(2)
    trainer = Store(pg_url)
    ids = trainer.add_segments([build_segment(rng) for _ in range(2)])
    (pair_id,) = trainer.add_pairs([(ids[0], ids[1])])
    settings = Settings.for_run(tmp_path, database_url=pg_url, admin_token=ADMIN_TOKEN, render_clips=False)
    app = create_app(dataclasses.replace(settings, auth="tokens"), clock=clock)
    admin = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
    try:
        with TestClient(app, base_url="http://127.0.0.1") as client:
            token = client.post("/api/annotators", headers=admin, json={"annotator": "ann"}).json()["token"]
            auth = {"Authorization": f"Bearer {token}"}
            assert client.get("/api/pairs/next", params={"annotator": "ann"}, headers=auth).json()["pair_id"] == pair_id
            stored = client.post("/api/labels", headers=auth, json={"pair_id": pair_id, "annotator": "ann",
                                                                    "preference": "right"})
            assert stored.status_code == 201
            lines = client.get("/api/labels/export", headers=admin).text.splitlines()
            assert len(lines) == 1 and '"preference":"right"' in lines[0]
            assert client.get("/api/stats").json()["labels"] == 1
        assert [(r.pair_id, r.annotator, r.preference) for r in trainer.label_records()] == [(pair_id, "ann", "right")]
        assert app.state.internal_errors == 0
    finally:
        trainer.close()
