"""The labelling API under load, and the time from `dipper serve` to the first labelable pair.

Starts the real `dipper serve` (its trainer at the default configuration but
``--max-pairs-waiting 0``, as ``benchmarks/soak.py``) on a fresh run folder, times how long until `GET /api/pairs/next` first hands out a pair, then adds enough pairs to the
store for the load (straight into SQLite, so the load measures the API, not the trainer's pace),
and runs 32 concurrent scripted labellers on loopback for a fixed time: each asks for a pair and
answers it, on its own keep-alive connection. Reports p50/p99 latency of both requests, durable
labels/s (201 answers: SQLite in WAL with synchronous=FULL, so each is on disk when answered),
and p50/p99 of the time from a label's 201 to the trainer having read it (`last_label_id` in its
`status.json`, written after each episode; polled every 20 ms).

The labellers speak HTTP/1.1 over raw asyncio streams in this one process: an HTTP client library
costs several times the server's CPU per request, and on a 2-core machine that would measure the
client. The load conditions (load average before, CPU seconds of this client, the server and the
trainer) are reported with the figures.

    python benchmarks/api.py --labellers 32 --seconds 20
"""

from __future__ import annotations

import argparse
import asyncio
import heapq
import json
import os
import resource
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
import psutil
import uvloop
from _common import write_csv

ROOT = Path(__file__).resolve().parent.parent
# the default trainer, leaving a core to the web app; --max-pairs-waiting 0 keeps the pairs added for
# the load waiting (with the default cap the trainer retires all but its newest few at its next
# feedback round, and the labellers then mostly get 204s: the load would measure the trainer's pace)
TRAINER_FLAGS = ["--torch-threads", "1", "--max-pairs-waiting", "0"]
STATUS_POLL_SECONDS = 0.02
PICKUP_WAIT_SECONDS = 30.0  # after the load, how long to wait for the trainer to read the last labels


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


class Connection:
    """One keep-alive HTTP/1.1 connection; ``request`` sends one request and reads its answer."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader, self.writer = reader, writer

    @classmethod
    async def open(cls, port: int) -> "Connection":
        return cls(*await asyncio.open_connection("127.0.0.1", port))

    async def request(self, method: str, path: str, body: bytes = b"", token: str | None = None) -> tuple[int, bytes]:
        head = f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n"
        if token:
            head += f"Authorization: Bearer {token}\r\n"
        if body:
            head += f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n"
        self.writer.write(head.encode() + b"\r\n" + body)
        answer = await self.reader.readuntil(b"\r\n\r\n")
        length = 0
        for line in answer.split(b"\r\n")[1:]:
            name, _, value = line.partition(b":")
            if name.lower() == b"content-length":
                length = int(value)
        return int(answer[9:12]), await self.reader.readexactly(length) if length else b""

    def close(self) -> None:
        self.writer.close()


class Load:
    """What the labellers measured: request times, and (label id, time of its 201) not yet read back."""

    def __init__(self) -> None:
        self.timings: dict[str, list[float]] = {"next": [], "label": []}
        self.refused: list[int] = []  # status of every answer that was not 201
        self.unread: list[tuple[int, float]] = []  # a heap by label id
        self.pickup: list[float] = []  # seconds from a 201 to the trainer's status naming that label


async def labeller(port: int, name: str, stop_at: float, load: Load, token: str | None = None) -> int:
    connection = await Connection.open(port)
    ask = f"/api/pairs/next?annotator={name}"
    given = 0
    while time.perf_counter() < stop_at:
        started = time.perf_counter()
        status, body = await connection.request("GET", ask, token=token)
        load.timings["next"].append(time.perf_counter() - started)
        if status == 204:
            await asyncio.sleep(0.05)
            continue
        answer = json.dumps({"pair_id": json.loads(body)["pair_id"], "annotator": name, "preference": "left"})
        started = time.perf_counter()
        status, body = await connection.request("POST", "/api/labels", answer.encode(), token=token)
        answered = time.perf_counter()
        load.timings["label"].append(answered - started)
        if status == 201:
            given += 1
            heapq.heappush(load.unread, (json.loads(body)["label_id"], answered))
        else:
            load.refused.append(status)
    connection.close()
    return given


def trainer_status(run_dir: Path, name: str) -> int | None:
    """One figure of the trainer's status file (None: not written yet, or a trainer without it)."""
    try:
        return json.loads((run_dir / "status.json").read_text()).get(name)
    except (OSError, ValueError):
        return None


async def watch_trainer(run_dir: Path, load: Load, labelling: asyncio.Task) -> None:
    """Time each label from its 201 until the trainer's status says it has read it."""
    deadline = None
    while deadline is None or time.perf_counter() < deadline:
        read_up_to = trainer_status(run_dir, "last_label_id")
        now = time.perf_counter()
        while read_up_to is not None and load.unread and load.unread[0][0] <= read_up_to:
            load.pickup.append(now - heapq.heappop(load.unread)[1])
        if labelling.done():
            if not load.unread:
                return
            deadline = deadline or now + PICKUP_WAIT_SECONDS
        await asyncio.sleep(STATUS_POLL_SECONDS)


async def run_load(port: int, run_dir: Path, labellers: int, seconds: float,
                   tokens: dict[str, str] | None = None) -> tuple[Load, int, float]:
    load = Load()
    started = time.perf_counter()
    names = [f"bench-{i}" for i in range(labellers)]
    labelling = asyncio.ensure_future(asyncio.gather(
        *(labeller(port, name, started + seconds, load, (tokens or {}).get(name)) for name in names)))
    watching = asyncio.ensure_future(watch_trainer(run_dir, load, labelling))
    counts = await labelling
    elapsed = time.perf_counter() - started
    await watching
    return load, sum(counts), elapsed


def add_pairs(run_dir: Path, count: int) -> None:
    from db import Store

    store = Store.for_run(run_dir)
    with store.engine.connect() as connection:
        segment_ids = [row[0] for row in connection.exec_driver_sql("SELECT id FROM segments").fetchall()]
    rng = np.random.default_rng(0)
    picks = rng.choice(segment_ids, size=(count, 2))
    store.add_pairs([(int(a), int(b)) for a, b in picks if a != b])
    store.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--labellers", type=int, default=32)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--pairs", type=int, default=60_000, help="pairs added for the load")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    parser.add_argument("--auth", choices=("none", "tokens"), default="none",
                        help="tokens: `dipper serve --auth tokens`, each labeller with its personal token")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)

    with tempfile.TemporaryDirectory() as tmp:
        run_dir, port = Path(tmp) / "run", free_port()
        url = f"http://127.0.0.1:{port}"
        launched = time.perf_counter()
        server = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "serve", "--run-dir", str(run_dir), "--port", str(port),
             "--viser-port", str(free_port()), "--auth", args.auth, *TRAINER_FLAGS],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
            env={**os.environ, "DIPPER_ADMIN_TOKEN": "bench"},
        )
        try:
            first_pair, tokens, first = None, None, {}
            while first_pair is None and time.perf_counter() - launched < 120:
                try:
                    if args.auth == "tokens" and not first:
                        first = {"Authorization": "Bearer " + _link(url, "first")}
                    response = httpx.get(f"{url}/api/pairs/next", params={"annotator": "first"}, timeout=2,
                                         headers=first)
                    if response.status_code == 200:
                        first_pair = time.perf_counter() - launched
                except httpx.TransportError:
                    pass
                time.sleep(0.1)
            add_pairs(run_dir, args.pairs)
            if args.auth == "tokens":
                tokens = {f"bench-{i}": _link(url, f"bench-{i}") for i in range(args.labellers)}
            load_average = os.getloadavg()[0]
            episodes, load_started = trainer_status(run_dir, "episodes") or 0, time.perf_counter()
            processes = cpu_seconds(server)
            client_before = resource.getrusage(resource.RUSAGE_SELF)
            load, labels, elapsed = uvloop.run(run_load(port, run_dir, args.labellers, args.seconds, tokens))
            client_after = resource.getrusage(resource.RUSAGE_SELF)
            processes = {name: after - processes[name] for name, after in cpu_seconds(server).items()}
            episodes = (trainer_status(run_dir, "episodes") or 0) - episodes  # during the load and the wait after
            episode_seconds = (time.perf_counter() - load_started) / episodes if episodes else None
        finally:
            os.killpg(server.pid, signal.SIGTERM)
            server.wait(timeout=20)

    def ms(values: list[float], q: float) -> float | None:
        return round(float(np.percentile(values, q) * 1000), 2) if values else None

    client_cpu = (client_after.ru_utime + client_after.ru_stime) - (client_before.ru_utime + client_before.ru_stime)
    result = {
        "labellers": args.labellers, "seconds": round(elapsed, 1), "auth": args.auth,
        "time_to_first_pair_s": round(first_pair, 2) if first_pair else None,
        "next_p50_ms": ms(load.timings["next"], 50), "next_p99_ms": ms(load.timings["next"], 99),
        "label_p50_ms": ms(load.timings["label"], 50), "label_p99_ms": ms(load.timings["label"], 99),
        "durable_labels_per_s": round(labels / elapsed, 1), "labels": labels,
        "non_201_answers": len(load.refused),
        "pickup_p50_ms": ms(load.pickup, 50), "pickup_p99_ms": ms(load.pickup, 99),
        "labels_never_read": len(load.unread),
        "trainer_s_per_episode": round(episode_seconds, 2) if episode_seconds else None,
        "load_average_before": round(load_average, 2),
        "cpu_s_client": round(client_cpu, 1),
        **{f"cpu_s_{name}": round(seconds, 1) for name, seconds in processes.items()},
    }
    print(json.dumps(result))
    write_csv(args.out / "api.csv", [result])


def _link(url: str, name: str) -> str:
    """A personal token for ``name`` (POST /api/annotators with the admin token the server was given)."""
    response = httpx.post(f"{url}/api/annotators", json={"annotator": name}, timeout=10,
                          headers={"Authorization": "Bearer bench"})
    response.raise_for_status()
    return response.json()["token"]


def cpu_seconds(server: subprocess.Popen) -> dict[str, float]:
    """CPU seconds so far of the server process and of its children (the trainer)."""
    process = psutil.Process(server.pid)
    server_cpu = sum(process.cpu_times()[:2])
    return {"server": server_cpu,
            "trainer": sum(sum(child.cpu_times()[:2]) for child in process.children(recursive=True))}


if __name__ == "__main__":
    main()
