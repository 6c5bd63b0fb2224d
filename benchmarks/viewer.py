"""Trainer env steps/s with and without the 3-D view connected, interleaved in one run.

This process trains (the default networks, one torch thread, no teacher) in blocks of a few
episodes. In a "viewer" block the trainer's ``on_episode`` is the ``RolloutPublisher`` of
``dipper serve`` (every ``--interval`` s, ``put_nowait`` on a bounded queue) and a client is
connected to a ``ResearchView`` running in its own spawned process, as under ``dipper serve``:
the view consumes the rollouts and replays them at 25 frames/s to the client. In a "baseline" block
no hook is set and no client is connected (the idle view process stays up). Blocks alternate
A B B A so drift cancels; the figure is the ratio of the medians (target: at most 5 % drop).

``--client websocket`` (default) is a headless viser client: it opens the websocket as a browser
does, sends a camera message (so viser counts it as connected) and reads every message; that is
the server side's whole cost. ``--client chromium`` opens the page in Debian's Chromium instead,
whose software WebGL rendering then competes for the same cores.

    python benchmarks/viewer.py --rounds 4 --episodes 2
"""

from __future__ import annotations

import argparse
import multiprocessing
import shutil
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import write_csv  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def run_view(env: str, port_value, rollout_queue, stop_event) -> None:
    """The view's process, as ``dipper serve`` runs it (there beside uvicorn)."""
    from app.viewer.view import ResearchView

    view = ResearchView(env, port=0)
    view.attach(rollout_queue)
    port_value.value = view.port
    stop_event.wait()
    view.stop()


class HeadlessClient:
    """A viser client without a browser: connects, says where its camera is, reads every message."""

    def __init__(self, port: int) -> None:
        import msgspec
        import viser
        from websockets.sync.client import connect

        self.socket = connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None)
        self.socket.send(msgspec.msgpack.encode({
            "type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0], "position": [0.35, 0.75, 1.25], "fov": 1.0,
            "near": 0.01, "far": 100.0, "image_height": 700, "image_width": 1000, "look_at": [1.3, 0.75, 0.42],
            "up_direction": [0.0, 0.0, 1.0]}))
        self.received = 0
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        try:
            for message in self.socket:
                self.received += len(message)
        except Exception:  # closed
            return

    def close(self) -> None:
        self.socket.close()
        self.thread.join(timeout=5)


class ChromiumClient:
    def __init__(self, port: int) -> None:
        from playwright.sync_api import sync_playwright

        self.playwright = sync_playwright().start()
        self.browser = self.playwright.chromium.launch(
            executable_path=shutil.which("chromium"), headless=True,
            args=["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"])
        self.page = self.browser.new_page(viewport={"width": 1000, "height": 700})
        self.page.goto(f"http://127.0.0.1:{port}/", wait_until="load")
        self.page.wait_for_selector("canvas", timeout=60_000)
        self.received = 0

    def close(self) -> None:
        self.browser.close()
        self.playwright.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=4, help="A B B A rounds (each: 2 blocks of each kind)")
    parser.add_argument("--episodes", type=int, default=2, help="episodes per block (225 env steps each)")
    parser.add_argument("--warmup", type=int, default=2, help="episodes before timing (SAC starts updating)")
    parser.add_argument("--interval", type=float, default=5.0, help="seconds between rollouts sent (serve's default)")
    parser.add_argument("--client", choices=("websocket", "chromium"), default="websocket")
    parser.add_argument("--out", type=Path, default=RESULTS / "viewer.csv")
    args = parser.parse_args()
    torch.set_num_threads(1)

    from app.viewer import RolloutPublisher
    from db import Store
    from trainer.config import TrainConfig
    from trainer.train import Trainer

    spawn = multiprocessing.get_context("spawn")
    rollout_queue, stop_event, port_value = spawn.Queue(maxsize=2), spawn.Event(), spawn.Value("i", 0)
    viewer = spawn.Process(target=run_view, args=("maze", port_value, rollout_queue, stop_event), daemon=True)
    viewer.start()
    run_dir = Path(tempfile.mkdtemp(prefix="dipper-viewer-bench-"))
    trainer = Trainer(TrainConfig(run_dir=str(run_dir), teacher="none", torch_threads=1), Store.for_run(run_dir))
    for _ in range(args.warmup):
        trainer.train_episode()
    while port_value.value == 0:
        assert viewer.is_alive(), "the view's process died"
        time.sleep(0.1)
    port = port_value.value
    publisher = RolloutPublisher(rollout_queue, min_interval=args.interval)
    client_class = HeadlessClient if args.client == "websocket" else ChromiumClient

    rows = []
    order = ["viewer", "baseline", "baseline", "viewer"]
    for round_index in range(args.rounds):
        for kind in order:
            client = client_class(port) if kind == "viewer" else None
            if client is not None:
                time.sleep(1.0)  # the initial scene reaches the client before timing starts
            hook = publisher if kind == "viewer" else None
            steps, started = 0, time.perf_counter()
            for _ in range(args.episodes):
                episode = trainer.train_episode()
                if hook is not None:
                    hook(trainer, episode)
                steps += len(episode.action)
            elapsed = time.perf_counter() - started
            received = client.received if client is not None else 0
            if client is not None:
                client.close()
            rows.append({"round": round_index, "kind": kind, "client": args.client if client else "", "env_steps": steps,
                         "seconds": round(elapsed, 3), "env_steps_per_s": round(steps / elapsed, 2),
                         "bytes_to_client": received})
            print(rows[-1], flush=True)
    stop_event.set()
    viewer.join(timeout=20)
    trainer.store.close()

    viewer_rates = [r["env_steps_per_s"] for r in rows if r["kind"] == "viewer"]
    baseline_rates = [r["env_steps_per_s"] for r in rows if r["kind"] == "baseline"]
    ratio = statistics.median(viewer_rates) / statistics.median(baseline_rates)
    print(f"env steps/s, median: baseline {statistics.median(baseline_rates):.1f}, with the view connected "
          f"({args.client}) {statistics.median(viewer_rates):.1f}: ratio {ratio:.3f} ({100 * (1 - ratio):+.1f} % drop); "
          f"rollouts sent {publisher.sent}, dropped {publisher.dropped}")
    rows.append({"round": "median", "kind": "ratio", "client": args.client, "env_steps": "", "seconds": "",
                 "env_steps_per_s": round(ratio, 4), "bytes_to_client": ""})
    write_csv(args.out, rows)


if __name__ == "__main__":
    main()
