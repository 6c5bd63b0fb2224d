"""The labelling API under load, and the time from `dipper serve` to the first labelable pair.

Starts the real `dipper serve` (its trainer at the default configuration) on a fresh run folder,
times how long until `GET /api/pairs/next` first hands out a pair, then adds enough pairs to the
store for the load (straight into SQLite, so the load measures the API, not the trainer's pace),
and runs 32 concurrent scripted labellers on loopback for a fixed time: each asks for a pair and
answers it. Reports p50/p99 latency of both requests and durable labels/s (201 answers: SQLite in
WAL with synchronous=FULL, so each is on disk when answered).

    python benchmarks/api.py --labellers 32 --seconds 20
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
from _common import write_csv

ROOT = Path(__file__).resolve().parent.parent
TRAINER_FLAGS = ["--torch-threads", "1"]  # the default trainer, leaving a core to the web app


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


async def labeller(client: httpx.AsyncClient, name: str, stop_at: float, timings: dict[str, list[float]]) -> int:
    given = 0
    while time.perf_counter() < stop_at:
        started = time.perf_counter()
        response = await client.get("/api/pairs/next", params={"annotator": name})
        timings["next"].append(time.perf_counter() - started)
        if response.status_code == 204:
            await asyncio.sleep(0.05)
            continue
        pair = response.json()
        started = time.perf_counter()
        answer = await client.post("/api/labels", json={"pair_id": pair["pair_id"], "annotator": name,
                                                        "preference": "left"})
        timings["label"].append(time.perf_counter() - started)
        if answer.status_code == 201:
            given += 1
        else:
            timings.setdefault("errors", []).append(answer.status_code)
    return given


async def load(url: str, labellers: int, seconds: float) -> tuple[dict[str, list[float]], int, float]:
    timings: dict[str, list[float]] = {"next": [], "label": []}
    limits = httpx.Limits(max_connections=labellers, max_keepalive_connections=labellers)
    async with httpx.AsyncClient(base_url=url, limits=limits, timeout=30.0) as client:
        started = time.perf_counter()
        counts = await asyncio.gather(*(labeller(client, f"bench-{i}", started + seconds, timings)
                                        for i in range(labellers)))
        elapsed = time.perf_counter() - started
    return timings, sum(counts), elapsed


def add_pairs(run_dir: Path, count: int) -> None:
    from db import Store

    store = Store.for_run(run_dir)
    segment_ids = [row[0] for row in store.engine.connect().exec_driver_sql("SELECT id FROM segments").fetchall()]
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
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)

    with tempfile.TemporaryDirectory() as tmp:
        run_dir, port = Path(tmp) / "run", free_port()
        url = f"http://127.0.0.1:{port}"
        launched = time.perf_counter()
        server = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "serve", "--run-dir", str(run_dir), "--port", str(port),
             "--viser-port", str(free_port()), *TRAINER_FLAGS],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
            env={**os.environ, "DIPPER_ADMIN_TOKEN": "bench"},
        )
        try:
            first_pair = None
            while first_pair is None and time.perf_counter() - launched < 120:
                try:
                    response = httpx.get(f"{url}/api/pairs/next", params={"annotator": "first"}, timeout=2)
                    if response.status_code == 200:
                        first_pair = time.perf_counter() - launched
                except httpx.TransportError:
                    pass
                time.sleep(0.1)
            add_pairs(run_dir, args.pairs)
            timings, labels, elapsed = asyncio.run(load(url, args.labellers, args.seconds))
        finally:
            os.killpg(server.pid, signal.SIGTERM)
            server.wait(timeout=20)

    def ms(values: list[float], q: float) -> float:
        return float(np.percentile(values, q) * 1000) if values else float("nan")

    result = {
        "labellers": args.labellers, "seconds": round(elapsed, 1),
        "time_to_first_pair_s": round(first_pair, 2) if first_pair else None,
        "next_p50_ms": round(ms(timings["next"], 50), 2), "next_p99_ms": round(ms(timings["next"], 99), 2),
        "label_p50_ms": round(ms(timings["label"], 50), 2), "label_p99_ms": round(ms(timings["label"], 99), 2),
        "durable_labels_per_s": round(labels / elapsed, 1), "labels": labels,
        "non_201_answers": len(timings.get("errors", [])),
    }
    print(json.dumps(result))
    write_csv(args.out / "api.csv", [result])


if __name__ == "__main__":
    main()
