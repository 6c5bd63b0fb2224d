"""Soak: many labellers for minutes while the trainer is killed and the store is locked.

Starts the real `dipper serve` (default trainer, one torch thread, ``--max-pairs-waiting 0`` so the
pairs added for the load stay waiting) on a fresh run folder, adds pairs straight into SQLite, and
runs ``--labellers`` scripted labellers on loopback for ``--seconds`` (each asks for a pair and
answers it on its own keep-alive connection, as in ``benchmarks/api.py``, whose HTTP client this
uses). Meanwhile, at fixed shares of the run:

* the trainer child is killed with SIGKILL, twice (the server's supervisor restarts it);
* the label writer meets a fault once: another process takes SQLite's write lock (``BEGIN
  IMMEDIATE``) and holds it past the store's busy timeout, so the writer's transactions fail, its
  requests get 503, it backs off, reconnects and goes on once the lock is gone.

Reported: labels acknowledged (201) against labels in the store at the end (each acknowledged id
must be there, with its pair and annotator: 0 lost), requests that never got an answer within
60 s, answers by status, the server's and the trainer's RSS at the start and end of the load, and
label and next-pair p50/p99 per phase (before, between and after the faults; the lock's own
window apart). Writes ``soak.csv`` and a PNG of label latency over time with the faults marked.

    python benchmarks/soak.py --labellers 32 --seconds 600
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import httpx
import numpy as np
import psutil
import uvloop
from _common import write_csv
from api import Connection, add_pairs, free_port

ROOT = Path(__file__).resolve().parent.parent
REQUEST_TIMEOUT_S = 60.0  # longer than POST /api/labels waits for the store (45 s): no answer by then is a hang
KILLS_AT = (0.2, 0.75)  # shares of the run at which the trainer is killed
LOCK_AT = 0.5  # share of the run at which the store's write lock is taken
LOCK_HOLD_S = 35.0  # past the store's 30 s busy timeout (db.store.SQLITE_TIMEOUT_S)


class Soak:
    def __init__(self) -> None:
        self.acknowledged: dict[int, tuple[int, str]] = {}  # label id -> (pair id, annotator)
        self.samples: list[tuple[float, str, float, int]] = []  # (start, "next"/"label", seconds, status)
        self.unanswered = 0
        self.events: list[tuple[float, str]] = []  # (time, what happened)


class Labeller:
    """One labeller's keep-alive connection: ``call`` times a request and records it; with no answer
    within REQUEST_TIMEOUT_S (or a dropped connection) it counts the request and reconnects."""

    def __init__(self, port: int, soak: Soak) -> None:
        self.port, self.soak, self.connection = port, soak, None

    async def call(self, kind: str, method: str, path: str, body: bytes = b"") -> tuple[int, bytes] | None:
        if self.connection is None:
            self.connection = await Connection.open(self.port)
        started = time.perf_counter()
        try:
            status, answer = await asyncio.wait_for(self.connection.request(method, path, body), REQUEST_TIMEOUT_S)
        except (TimeoutError, OSError, asyncio.IncompleteReadError):
            self.soak.unanswered += 1
            self.close()
            return None
        self.soak.samples.append((started, kind, time.perf_counter() - started, status))
        return status, answer

    def close(self) -> None:
        if self.connection is not None:
            self.connection.close()
            self.connection = None


async def labeller(port: int, name: str, stop_at: float, soak: Soak) -> None:
    client = Labeller(port, soak)
    ask = f"/api/pairs/next?annotator={name}"
    while time.perf_counter() < stop_at:
        got = await client.call("next", "GET", ask)
        if got is None:
            continue
        if got[0] != 200:
            await asyncio.sleep(0.05)
            continue
        pair_id = json.loads(got[1])["pair_id"]
        answer = json.dumps({"pair_id": pair_id, "annotator": name, "preference": "left"}).encode()
        while time.perf_counter() < stop_at + REQUEST_TIMEOUT_S:  # a 503: the same answer again, as the page does
            got = await client.call("label", "POST", "/api/labels", answer)
            if got is None:
                break
            if got[0] == 201:
                soak.acknowledged[json.loads(got[1])["label_id"]] = (pair_id, name)
            if got[0] != 503:
                break
            await asyncio.sleep(0.5)
    client.close()


def trainer_pid(server: subprocess.Popen) -> int | None:
    children = psutil.Process(server.pid).children(recursive=True)
    trainers = [c for c in children if "spawn_main" in " ".join(c.cmdline())]  # not the resource tracker
    return trainers[0].pid if trainers else None


def hold_write_lock(db_file: Path, seconds: float, soak: Soak) -> None:
    """Another process's write transaction on the store for ``seconds`` (a thread: its own connection)."""
    connection = sqlite3.connect(db_file, timeout=60, isolation_level=None)
    connection.execute("BEGIN IMMEDIATE")
    soak.events.append((time.perf_counter(), "lock taken"))
    time.sleep(seconds)
    connection.execute("ROLLBACK")
    connection.close()
    soak.events.append((time.perf_counter(), "lock released"))


async def faults(server: subprocess.Popen, db_file: Path, started: float, seconds: float, soak: Soak) -> None:
    plan = sorted([(started + share * seconds, "kill") for share in KILLS_AT] + [(started + LOCK_AT * seconds, "lock")])
    for at, what in plan:
        await asyncio.sleep(max(0.0, at - time.perf_counter()))
        if what == "kill":
            pid = trainer_pid(server)
            if pid is not None:
                os.kill(pid, signal.SIGKILL)
            soak.events.append((time.perf_counter(), f"trainer killed (pid {pid})"))
        else:
            threading.Thread(target=hold_write_lock, args=(db_file, LOCK_HOLD_S, soak), daemon=True).start()


async def run(port: int, server: subprocess.Popen, db_file: Path, labellers: int, seconds: float) -> tuple[Soak, float]:
    soak = Soak()
    started = time.perf_counter()
    fault_task = asyncio.ensure_future(faults(server, db_file, started, seconds, soak))
    await asyncio.gather(*(labeller(port, f"soak-{i}", started + seconds, soak) for i in range(labellers)))
    await fault_task
    return soak, started


def rss_mb(pid: int | None) -> float | None:
    try:
        return round(psutil.Process(pid).memory_info().rss / 2**20, 1) if pid else None
    except psutil.NoSuchProcess:
        return None


def phases(soak: Soak, started: float, seconds: float) -> list[tuple[str, float, float]]:
    """(name, start, end) of the phases between faults; the lock's window is its own phase."""
    kills = [t for t, what in soak.events if what.startswith("trainer killed")]
    lock = next((t for t, what in soak.events if what == "lock taken"), None)
    released = next((t for t, what in soak.events if what == "lock released"), started + seconds)
    cuts = [("before faults", started)]
    for t, name in sorted([(k, f"after kill {i + 1}") for i, k in enumerate(kills)] +
                          ([(lock, "store locked"), (released, "after the lock")] if lock else [])):
        cuts.append((name, t))
    ends = [t for _, t in cuts[1:]] + [started + seconds]
    return [(name, begin, end) for (name, begin), end in zip(cuts, ends)]


def plot(soak: Soak, started: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [(t - started, s * 1000, status) for t, kind, s, status in soak.samples if kind == "label"]
    fig, ax = plt.subplots(figsize=(10, 4))
    ok = [(t, ms) for t, ms, status in labels if status == 201]
    bad = [(t, ms) for t, ms, status in labels if status != 201]
    if ok:
        ax.scatter(*zip(*ok), s=2, alpha=0.3, label="201")
    if bad:
        ax.scatter(*zip(*bad), s=6, color="tab:red", label="not 201")
    for t, what in soak.events:
        ax.axvline(t - started, color="black", linestyle="--", linewidth=0.8)
        ax.annotate(what, (t - started, ax.get_ylim()[1] if labels else 1), rotation=90, fontsize=7, va="top")
    ax.set_yscale("log")
    ax.set_xlabel("seconds into the load")
    ax.set_ylabel("POST /api/labels latency (ms)")
    ax.legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--labellers", type=int, default=32)
    parser.add_argument("--seconds", type=float, default=600.0)
    parser.add_argument("--pairs", type=int, default=20_000, help="pairs added for the load")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    args = parser.parse_args()
    if args.seconds * (1 - LOCK_AT) <= LOCK_HOLD_S:
        parser.error(f"--seconds must leave the {LOCK_HOLD_S:g} s lock room: at least {LOCK_HOLD_S / (1 - LOCK_AT):g}")
    args.out.mkdir(parents=True, exist_ok=True)

    with tempfile.TemporaryDirectory() as tmp:
        run_dir, port = Path(tmp) / "run", free_port()
        url = f"http://127.0.0.1:{port}"
        log = open(Path(tmp) / "serve.log", "w")  # a file, not a pipe nobody reads (it would fill and block)
        server = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "serve", "--run-dir", str(run_dir), "--port", str(port),
             "--viser-port", str(free_port()), "--torch-threads", "1", "--max-pairs-waiting", "0"],
            cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
            env={**os.environ, "DIPPER_ADMIN_TOKEN": "soak"},
        )
        try:
            deadline = time.monotonic() + 180
            while time.monotonic() < deadline:
                try:
                    if httpx.get(f"{url}/api/pairs/next", params={"annotator": "first"}, timeout=2).status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                time.sleep(0.2)
            else:
                raise SystemExit("dipper serve handed out no pair within 180 s:\n" + (Path(tmp) / "serve.log").read_text())
            add_pairs(run_dir, args.pairs)
            rss_before = {"server": rss_mb(server.pid), "trainer": rss_mb(trainer_pid(server))}
            soak, started = uvloop.run(run(port, server, run_dir / "dipper.db", args.labellers, args.seconds))
            rss_after = {"server": rss_mb(server.pid), "trainer": rss_mb(trainer_pid(server))}
            health = httpx.get(f"{url}/api/health", timeout=10).json()
        finally:
            os.killpg(server.pid, signal.SIGTERM)
            server.wait(timeout=30)
            log.close()
        restarts = (Path(tmp) / "serve.log").read_text().count("restarting it")
        with sqlite3.connect(run_dir / "dipper.db") as connection:
            stored = {row[0]: (row[1], row[2]) for row in
                      connection.execute("SELECT id, pair_id, annotator FROM labels WHERE retracted_at IS NULL")}

    lost = [i for i, row in soak.acknowledged.items() if stored.get(i) != row]
    statuses = Counter(f"{kind} {status}" for _, kind, _, status in soak.samples)

    def ms(values: list[float], q: float) -> float | None:
        return round(float(np.percentile(values, q) * 1000), 1) if values else None

    result = {
        "labellers": args.labellers, "seconds": args.seconds,
        "labels_acknowledged": len(soak.acknowledged), "labels_stored": len(stored), "acknowledged_lost": len(lost),
        "requests_unanswered": soak.unanswered,
        **{f"answers_{key.replace(' ', '_')}": count for key, count in sorted(statuses.items())},
        "server_rss_mb_before": rss_before["server"], "server_rss_mb_after": rss_after["server"],
        "trainer_rss_mb_before": rss_before["trainer"], "trainer_rss_mb_after": rss_after["trainer"],
        "health_at_end": health.get("status"), "trainer_restarts_logged": restarts,
        "events": "; ".join(f"{t - started:.0f} s {what}" for t, what in soak.events),
    }
    for name, begin, end in phases(soak, started, args.seconds):
        window = [(kind, s) for t, kind, s, _ in soak.samples if begin <= t < end]
        key = name.replace(" ", "_")
        result[f"label_p50_ms_{key}"] = ms([s for kind, s in window if kind == "label"], 50)
        result[f"label_p99_ms_{key}"] = ms([s for kind, s in window if kind == "label"], 99)
        result[f"next_p99_ms_{key}"] = ms([s for kind, s in window if kind == "next"], 99)
    print(json.dumps(result, indent=1))
    write_csv(args.out / "soak.csv", [result])
    plot(soak, started, args.out / "soak.png")


if __name__ == "__main__":
    main()
