"""The store's schema version, kept by Alembic (SQLAlchemy's migration tool; revisions in
``db/migrations/versions/``, one per change of ``db/models.py``).

``upgrade(engine)`` runs whenever a ``Store`` opens:

* a new, empty database gets the tables of ``db/models.py`` and is stamped with the newest revision;
* a store at an older revision is first copied (SQLite: ``dipper.db.before-<revision>.bak`` beside
  it, through SQLite's backup API, so a copy taken while the trainer writes is consistent), then
  upgraded; a store made before Alembic kept the version (no ``alembic_version`` table) is stamped
  with the revision its tables match, then upgraded the same way;
* a store stamped with a revision this code does not know was made by a newer dipper:
  ``StoreSchemaError`` (the CLI exits 2 with its message), and nothing is changed.

Processes that open one store at once (``dipper serve``'s trainer child and server) take turns:
a lock file beside a SQLite store (``dipper.db.migrate-lock``; never the database file itself,
whose POSIX locks SQLite owns), a PostgreSQL advisory lock otherwise; the second sees the first's
work and does nothing. A new SQLite file is created with mode 0600 (its -wal and -shm follow it).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import sqlite3
from collections.abc import Iterator
from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import inspect
from sqlalchemy.engine import Connection, Engine

from db.models import Base

MIGRATIONS = Path(__file__).with_name("migrations")
ADVISORY_LOCK_KEY = 0x6469707065  # "dippe": the PostgreSQL advisory lock of a migration


class StoreSchemaError(RuntimeError):
    """The store cannot be used by this code (made by a newer dipper, or not upgradable here); the
    message says what to do."""


def _config() -> Config:
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS))
    return config


def head_revision() -> str:
    return ScriptDirectory.from_config(_config()).get_current_head()


def known_revisions() -> set[str]:
    return {script.revision for script in ScriptDirectory.from_config(_config()).walk_revisions()}


def sqlite_path(engine: Engine) -> Path | None:
    """The file of a SQLite store (None for another database or an in-memory one)."""
    if engine.dialect.name != "sqlite" or engine.url.database in (None, "", ":memory:"):
        return None
    return Path(engine.url.database)


def create_private_file(path: Path) -> None:
    """Create an empty SQLite file readable by its owner only (0600), unless it exists."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with contextlib.suppress(FileExistsError):
        os.close(os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600))


@contextlib.contextmanager
def _migration_lock(engine: Engine, connection: Connection) -> Iterator[None]:
    path = sqlite_path(engine)
    if path is not None:
        with open(f"{path}.migrate-lock", "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(lock, fcntl.LOCK_UN)
    elif engine.dialect.name == "postgresql":
        connection.exec_driver_sql(f"SELECT pg_advisory_lock({ADVISORY_LOCK_KEY})")
        try:
            yield
        finally:
            connection.exec_driver_sql(f"SELECT pg_advisory_unlock({ADVISORY_LOCK_KEY})")
            connection.commit()
    else:
        yield


def revision_of_unversioned(connection: Connection) -> str | None:
    """The revision a store made before Alembic kept the version matches, from its tables (None: no tables)."""
    tables = inspect(connection)
    names = set(tables.get_table_names())
    if not names:
        return None
    if "labels" in names and "retracted_at" not in {c["name"] for c in tables.get_columns("labels")}:
        return "0001"
    if "pairs" in names and "retired_at" not in {c["name"] for c in tables.get_columns("pairs")}:
        return "0002"
    if "demand" not in names:
        return "0003"
    if "annotators" not in names:
        return "0004"
    return "0005"


def _backup(engine: Engine, revision: str) -> Path | None:
    """A consistent copy of a SQLite store before it is upgraded from ``revision``."""
    path = sqlite_path(engine)
    if path is None:
        return None
    copy = path.with_name(f"{path.name}.before-{revision}.bak")
    source, target = sqlite3.connect(path), sqlite3.connect(copy)
    try:
        source.backup(target)
    finally:
        target.close()
        source.close()
    os.chmod(copy, 0o600)
    return copy


def upgrade(engine: Engine) -> str | None:
    """Bring the store to the newest revision (see the module's docstring); returns the revision it
    was upgraded from ("new" for a new store, None when it was already the newest)."""
    path = sqlite_path(engine)
    if path is not None:
        create_private_file(path)
    head = head_revision()
    with engine.connect() as connection, _migration_lock(engine, connection):
        current = MigrationContext.configure(connection).get_current_revision()
        if current == head:
            return None
        if current is not None and current not in known_revisions():
            raise StoreSchemaError(
                f"the store {engine.url.render_as_string(hide_password=True)} is at schema revision {current}, "
                f"newer than this dipper knows (newest {head}): it was made by a newer dipper; upgrade dipper "
                "(pip install -U dipper), or use another --run-dir"
            )
        config = _config()
        config.attributes["connection"] = connection
        if current is None:
            current = revision_of_unversioned(connection)
            if current is None:  # a new store: the models' tables as they are, stamped newest
                Base.metadata.create_all(connection)
                command.stamp(config, head)
                connection.commit()
                return "new"
            _backup(engine, current)
            command.stamp(config, current)
        else:
            _backup(engine, current)
        command.upgrade(config, head)
        connection.commit()
        return current


__all__ = ["StoreSchemaError", "head_revision", "revision_of_unversioned", "upgrade"]
