"""Pair flow for a person: how soon `dipper serve` has a first pair, and how long a fast annotator waits.

Starts the real `dipper serve` on a fresh run folder (the task's default trainer, one torch thread),
optionally beside a CPU-bound neighbour (a second `dipper train` on the same machine, at the same
nice level as a user's job), and times:

- ``first_pair_s``: from the launch to the first `GET /api/pairs/next` that hands out a pair, and
  ``first_labelable_s`` to both of its clips served (`GET /api/clips/N.mp4`, 200): what a person
  needs before they can answer;
- then one labeller answering as fast as it can for ``--seconds``: it asks for a pair (every 0.2 s
  while it gets 204), fetches both clips as the page does, and answers at once. ``wait`` is the
  time from one answer's 201 to the next pair labelable (its clips served): reported as p50, p99
  and max, with how many answers it gave and how many 204s it got;
- what that cost the primitive: its SAC updates over episodes × ``--n-batches``
  (``sac_batches_run_share``; batches put off while the labeller waits, at most
  ``--max-owed-episodes`` episodes' worth, are what is missing).

Targets (issue 10): first labelable pair ≤ 15 s after `dipper serve`; no wait over 10 s.

    python benchmarks/pair_flow.py --seconds 180 --neighbour           # the maze (branch pairs)
    python benchmarks/pair_flow.py --env push --seconds 180 --neighbour  # random pairing, pairs on demand
"""

from __future__ import annotations

import argparse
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

from trainer.status import read_status

ROOT = Path(__file__).resolve().parent.parent
ASK_EVERY_SECONDS = 0.2  # how often the labeller asks again after a 204 (the page polls about this often)
LAUNCH_TIMEOUT_SECONDS = 180.0


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def dipper(*args: str, log: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "app.cli", *args], cwd=ROOT, stdout=log.open("w"),
                            stderr=subprocess.STDOUT, start_new_session=True)


def labelable(client: httpx.Client, annotator: str, handed: list | None = None) -> dict | None:
    """A pair leased to ``annotator`` with both clips fetched, or None (204, or a clip not ready);
    ``handed`` gets the time of a 200 from `GET /api/pairs/next`."""
    response = client.get("/api/pairs/next", params={"annotator": annotator})
    if response.status_code == 204:
        return None
    response.raise_for_status()
    if handed is not None:
        handed.append(time.perf_counter())
    pair = response.json()
    for side in ("left", "right"):
        if client.get(pair[side]["clip_url"]).status_code != 200:
            return None
    return pair


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="maze")
    parser.add_argument("--seconds", type=float, default=180.0, help="how long the labeller answers")
    parser.add_argument("--neighbour", action="store_true", help="a CPU-bound `dipper train` beside the server")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    parser.add_argument("extra", nargs="*", help="more `dipper serve` flags, after --")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        processes = []
        if args.neighbour:
            processes.append(dipper("train", "--env", args.env, "--minutes", "60", "--torch-threads", "1",
                                    "--run-dir", str(tmp / "neighbour"), log=tmp / "neighbour.log"))
            time.sleep(5)  # the neighbour is past its imports and busy
        port = free_port()
        launched = time.perf_counter()
        processes.append(dipper("serve", "--env", args.env, "--run-dir", str(tmp / "run"), "--port", str(port),
                                "--viser-port", str(free_port()), "--torch-threads", "1", *args.extra,
                                log=tmp / "serve.log"))
        waits, answers, refusals = [], 0, 0
        try:
            with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30) as client:
                handed: list[float] = []
                pair = None
                while pair is None:
                    if time.perf_counter() - launched > LAUNCH_TIMEOUT_SECONDS:
                        raise SystemExit(f"no labelable pair {LAUNCH_TIMEOUT_SECONDS:.0f} s after `dipper serve`; "
                                         f"its log: {(tmp / 'serve.log').read_text()[-2000:]}")
                    try:
                        pair = labelable(client, "fast", handed)
                    except httpx.TransportError:
                        pass  # not listening yet
                    if pair is None:
                        time.sleep(ASK_EVERY_SECONDS)
                first_pair, first_labelable = handed[0] - launched, time.perf_counter() - launched
                stop_at = time.perf_counter() + args.seconds
                while time.perf_counter() < stop_at:
                    answered = client.post("/api/labels", json={"pair_id": pair["pair_id"], "annotator": "fast",
                                                                "preference": "left"})
                    answered.raise_for_status()
                    answers += 1
                    answered_at = time.perf_counter()
                    while (pair := labelable(client, "fast")) is None:
                        refusals += 1
                        time.sleep(ASK_EVERY_SECONDS)
                    waits.append(time.perf_counter() - answered_at)
            status = read_status(tmp / "run")  # what the labelling cost the primitive's learning
            n_batches = json.loads((tmp / "run" / "config.json").read_text())["n_batches"]
        finally:
            for process in reversed(processes):
                os.killpg(process.pid, signal.SIGTERM)
                process.wait(timeout=30)

    result = {
        "env": args.env, "neighbour": args.neighbour, "seconds": args.seconds,
        "first_pair_s": round(first_pair, 2), "first_labelable_s": round(first_labelable, 2),
        "answers": answers, "refusals_204": refusals,
        "wait_p50_s": round(float(np.percentile(waits, 50)), 3), "wait_p99_s": round(float(np.percentile(waits, 99)), 3),
        "wait_max_s": round(max(waits), 3), "waits_over_10_s": sum(w > 10 for w in waits),
        "episodes": status["episodes"], "sac_updates": status["sac_updates"],
        # below 1: batches put off for the labeller and not yet paid back (at most --max-owed-episodes' worth)
        "sac_batches_run_share": round(status["sac_updates"] / max(1, status["episodes"] * n_batches), 3),
        "load_average_1min": round(os.getloadavg()[0], 2),
    }
    print(json.dumps(result))
    write_csv(args.out / f"pair_flow_{args.env}{'_neighbour' if args.neighbour else ''}.csv", [result])


if __name__ == "__main__":
    main()
