"""The ``dipper`` command: train, eval, and the web-app commands as they land."""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path
from typing import Annotated, Literal

import tyro

from trainer.config import ConfigError, TrainConfig, task_defaults, task_switches
from trainer.teacher import TeacherConfig

EXIT_USAGE = 2
SERVER_LIMITS = {
    "limit_concurrency": 256,  # connections and tasks at once; uvicorn answers 503 above it
    "timeout_keep_alive": 5,  # seconds an idle keep-alive connection is kept
    "h11_max_incomplete_event_size": 32 * 1024,  # request head cap of the h11 parser (OriginGuard caps it for httptools)
}
"""uvicorn's limits under `dipper serve`: a flood of connections cannot exhaust the process."""


def train(config: Annotated[TrainConfig, tyro.conf.arg(name="")] = TrainConfig()) -> None:
    """Train the hierarchy on a task with a scripted teacher; resumes from --run-dir's checkpoint.

    The defaults depend on --env and --algo (``trainer.config.task_defaults``): on the maze the algo is
    dipper-reparam and a label learner gets the plan π_U and branch pairs, on pick_and_place half the
    training resets start with the block held (--grasped-start 0.5); `dipper train --env ENV --algo ALGO
    --help` shows them."""
    from trainer.train import train as run_training

    trainer = run_training(config)
    print(json.dumps({"run_dir": config.run_dir, "env_steps": trainer.env_steps,
                      "labels": trainer.labels_seen, "episodes": trainer.episodes}))


def eval(run_dir: str, episodes: int = 20, seed: int = 0, subgoals: str = "policy") -> None:  # noqa: A001 (the subcommand's name)
    """Evaluate a run's checkpoint on held-out seeds (never used in training); prints one JSON line.

    Args:
        run_dir: run folder written by `dipper train`.
        episodes: evaluation episodes.
        seed: picks the held-out evaluation seeds.
        subgoals: "policy" (the higher level's) or "goal" (the task's goal as every subgoal: the trained
            primitive alone, to see what the higher level adds).
    """
    from trainer.train import evaluate_run

    print(json.dumps(evaluate_run(Path(run_dir), episodes, seed, subgoals)))


SERVE_DEFAULTS = TrainConfig(teacher="none", steps=10_000_000)
ROLLOUT_QUEUE_SIZE = 2  # episodes in flight to the 3-D view; the trainer drops one when it is full
TRAINER_NICENESS = 10
"""``dipper serve``'s trainer process runs this much nicer than the web app: when both want the
same core, an annotator's request goes first and a gradient step waits. (Starting it at the
server's priority until its first pairs were stored made no difference to the first pair: 20.4 and
20.5 s against 20.9 s, beside two CPU-bound training runs; so it is niced from the start.)"""


def _train_in_background(config: TrainConfig, rollout_queue=None) -> None:
    """The trainer's own process (a core of its own, so the web app stays responsive).

    With ``rollout_queue`` it sends an episode now and then to the 3-D view (never blocking).
    """
    import os

    from app.viewer import RolloutPublisher
    from trainer.train import train as run_training

    os.nice(TRAINER_NICENESS)
    run_training(config, progress=False, on_episode=None if rollout_queue is None else RolloutPublisher(rollout_queue),
                 own_run_dir=False)  # `dipper serve` holds the run folder's lock for it


class TrainerSupervisor:
    """`dipper serve`'s trainer process, restarted from its checkpoint whenever it dies.

    A thread checks the process every ``CHECK_SECONDS``; a death (any exit but 0, ``kill -9``
    included) is said on stderr and the trainer is started again after a back-off that grows with
    each death in a row (``RESTART_SECONDS``); it resumes from the run folder's checkpoint, with
    every label in the store. The web app keeps storing labels throughout; ``health()`` tells
    ``/api/health`` that the trainer is down meanwhile.
    """

    CHECK_SECONDS = 0.5
    RESTART_SECONDS = (1.0, 2.0, 5.0, 10.0, 30.0)  # after the 1st, 2nd, ... death in a row; the last repeats
    HEALTHY_SECONDS = 120.0  # a trainer that ran this long resets the back-off

    def __init__(self, make_process) -> None:
        self._make = make_process
        self.process = None
        self.restarts = 0
        self._down: tuple[float, int | None] | None = None  # (time.monotonic() of the death, exit code)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="dipper-trainer-supervisor", daemon=True)

    def start(self) -> None:
        self._launch()
        self._thread.start()

    def _launch(self) -> None:
        self.process = self._make()
        self.process.start()
        self._started_at = time.monotonic()

    def _watch(self) -> None:
        deaths = 0
        while not self._stop.wait(self.CHECK_SECONDS):
            process = self.process
            if process.is_alive() or process.exitcode == 0:  # running, or trained to --steps: nothing to do
                continue
            process.join()
            deaths = 1 if time.monotonic() - self._started_at > self.HEALTHY_SECONDS else deaths + 1
            wait = self.RESTART_SECONDS[min(deaths, len(self.RESTART_SECONDS)) - 1]
            self._down = (time.monotonic(), process.exitcode)
            print(f"dipper: the trainer (pid {process.pid}) died with exit code {process.exitcode}; restarting it "
                  f"from its checkpoint in {wait:g} s (labels are still stored meanwhile)", file=sys.stderr, flush=True)
            if self._stop.wait(wait):
                return
            self._launch()
            self.restarts += 1
            self._down = None

    def health(self) -> str | None:
        """None while the trainer runs; else that it is down and since when."""
        down = self._down
        if down is None:
            return None
        return (f"the trainer died (exit code {down[1]}) {time.monotonic() - down[0]:.0f} s ago and is being "
                "restarted from its checkpoint; labels are still stored")

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)
        if self.process is not None:
            self.process.terminate()
            self.process.join(timeout=10)


def _port_busy(host: str, port: int) -> str | None:
    """Why ``host:port`` cannot be listened on, or None when it can."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((host, port))
        except OSError as exc:
            return exc.strerror or str(exc)
    return None


def _check_port_free(host: str, port: int, flag: str) -> None:
    reason = _port_busy(host, port)
    if reason is not None:
        raise ConfigError(f"cannot listen on {host}:{port} ({reason}); pick another with {flag}")


def _host_names(host: str) -> tuple[str, ...]:
    """The Host names a server bound to ``host`` is reached by: the address itself, or for a
    wildcard address (0.0.0.0, ::) this machine's name and addresses."""
    import socket

    if host not in ("0.0.0.0", "::", ""):
        return (host,)
    name = socket.gethostname()
    try:
        addresses = socket.gethostbyname_ex(name)[2]
    except OSError:
        addresses = []
    return (name, socket.getfqdn(), *addresses)


def _loopback(host: str) -> str:
    """The address this machine reaches a server bound to ``host`` at (any-address binds: loopback)."""
    if host in ("0.0.0.0", ""):
        return "127.0.0.1"
    if host == "::":
        return "[::1]"
    return f"[{host}]" if ":" in host else host


def _is_loopback(host: str) -> bool:
    """Whether ``host`` is reached from this machine only (127.0.0.0/8, ::1, localhost)."""
    import ipaddress

    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a host name: whatever it resolves to, others may reach it


def _auth_mode(auth: str | None, env_auth: str, host: str) -> str:
    """The annotator check ``dipper serve`` runs with: ``--auth``, else DIPPER_AUTH, else tokens off
    loopback and none on it. No check off loopback is refused (exit 2)."""
    mode = auth or env_auth or ("none" if _is_loopback(host) else "tokens")
    if mode == "none" and not _is_loopback(host):
        raise ConfigError(
            f"--host {host} lets other machines reach the labelling API, and --auth none would take labels under "
            "any name from anyone: drop --auth none (tokens is the default off loopback: give each person a link "
            "from `dipper annotators add NAME --run-dir DIR`), or serve on --host 127.0.0.1 behind a reverse proxy"
        )
    return mode


def _start_view(env: str, host: str, port: int, run_dir: Path):
    """The 3-D research view on ``port``, or None (said on stdout) when it cannot start."""
    reason = _port_busy(host, port)
    if reason is None:
        from app.viewer.view import ResearchView, ViewerPortBusy

        try:
            return ResearchView(env, host=host, port=port, run_dir=run_dir)
        except ViewerPortBusy:  # taken between the probe and viser's bind
            reason = "taken while starting"
    print(f"dipper: 3-D view not started: port {port} busy ({reason}); pick another with --viser-port; "
          "the labelling page runs without it", flush=True)
    return None


def serve(
    config: Annotated[TrainConfig, tyro.conf.arg(name="")] = SERVE_DEFAULTS,
    host: str = "127.0.0.1",
    port: int = 8000,
    viser_port: int = 8080,
    undo_seconds: float = 600.0,
    overlap: float = 0.0,
    auth: Literal["none", "tokens"] | None = None,
) -> None:
    """Start the trainer, the labelling web app and print the page's address.

    The trainer runs in its own process: the SAC primitive trains whether or not labels come, new
    pairs go to the store, and labels given on the page feed the DPO update. Rerunning on the same
    --run-dir resumes from its checkpoint with every label.

    Args:
        config: the training run (as `dipper train`; labels come from people, so --teacher none).
        host: address to bind (127.0.0.1: this machine only).
        port: port of the labelling page and the REST API.
        viser_port: port of the 3-D research view (viser): live rollouts, pairs in 3-D.
        undo_seconds: how long after answering an annotator may undo the answer (0: never).
        overlap: share of pairs (0 to 1) handed to a second annotator once one answered, before any
            fresh pair: their answers show agreement (GET /api/annotators) and join into one soft label.
        auth: tokens: an annotator asks for pairs and labels only with their personal token (a link
            from `dipper annotators add`); none: any name labels. Default: tokens when --host is not
            a loopback address (none there is refused), else none (or DIPPER_AUTH).
    """
    from trainer.config import prepare_run_dir
    from trainer.run_lock import hold_run_dir

    config.validate()
    run_dir, _ = prepare_run_dir(config, load=False)  # a bad folder fails here, before anything starts
    config.run_dir = str(run_dir)
    with hold_run_dir(run_dir, "dipper serve"):  # one owner per run folder; its trainer child runs under it
        _serve(config, run_dir, host, port, viser_port, undo_seconds, overlap, auth)


def _serve(config: TrainConfig, run_dir: Path, host: str, port: int, viser_port: int, undo_seconds: float,
           overlap: float, auth: str | None = None) -> None:
    import dataclasses
    import multiprocessing
    import os

    from app.settings import Settings, SettingsError
    from db import Store

    _check_port_free(host, port, "--port")
    try:
        settings = Settings.from_env(run_dir=run_dir)
        mode = _auth_mode(auth, settings.auth if os.environ.get("DIPPER_AUTH", "").strip() else "", host)
        settings = dataclasses.replace(settings, undo_seconds=undo_seconds, overlap=overlap, auth=mode,
                                       allowed_hosts=settings.allowed_hosts + _host_names(host))
    except SettingsError as exc:
        raise ConfigError(str(exc)) from None
    Store(settings.database_url).close()  # upgrade an older store (or refuse a newer one: exit 2) before any process uses it
    # The trainer first: the first pair a person waits for comes from it, and the web app's imports
    # (FastAPI, uvicorn, the 3-D view) below run while it starts
    spawn = multiprocessing.get_context("spawn")
    rollout_queue = spawn.Queue(maxsize=ROLLOUT_QUEUE_SIZE)
    trainer = TrainerSupervisor(lambda: spawn.Process(target=_train_in_background, args=(config, rollout_queue),
                                                      daemon=True))
    trainer.start()
    import uvicorn

    from app.main import create_app

    page = f"http://{host}:{port}/"
    print(f"dipper: labelling page {page}   API docs {page}docs   run folder {run_dir}", flush=True)
    if settings.admin_token_generated:
        print(f"dipper: admin token for GET /api/labels/export: {settings.admin_token}", flush=True)
    if settings.auth == "tokens":
        print(f"dipper: annotators label with a personal link only (--auth tokens): make one with "
              f"`dipper annotators add NAME --run-dir {run_dir} --url {page.rstrip('/')}` or POST /api/annotators",
              flush=True)
    view = _start_view(config.env, host, viser_port, run_dir)
    if view is not None:
        view.attach(rollout_queue)
        print(f"dipper: 3-D research view {view.url()} (the page's \"open in 3D\" shows a pair there)", flush=True)
    app = create_app(settings)
    app.state.viewer = view
    if view is not None:  # its "Label in 3-D" panel answers through this server's own API
        view.enable_labelling(f"http://{_loopback(host)}:{port}", tokens=settings.auth == "tokens")
    app.state.trainer_health = trainer.health  # /api/health: degraded while the trainer is down
    try:
        # one worker process: the leases live in its memory (db/pair_queue.py); no access log per request
        uvicorn.run(app, host=host, port=port, log_level="warning", access_log=False, **SERVER_LIMITS)
    finally:
        trainer.stop()
        if view is not None:
            view.stop()


def label(
    url: str,
    annotator: str,
    max_labels: int | None = None,
    idle_timeout: float = 30.0,
    teacher: TeacherConfig = TeacherConfig(),
    seed: int = 0,
    token: str | None = None,
) -> None:
    """Label pairs over HTTP as a scripted person would, through the REST API only.

    Args:
        url: address of a running `dipper serve`, e.g. http://127.0.0.1:8000
        annotator: the name the labels are stored under.
        max_labels: stop after this many labels (default: until no pair comes for --idle-timeout).
        idle_timeout: seconds to wait for a new pair before stopping.
        teacher: the B-Pref teacher model the answers follow.
        seed: seed of the teacher's random choices.
        token: the annotator's personal token (a server with --auth tokens; `dipper annotators add`).
    """
    from app.labeller import LabellerError, label_over_http
    from trainer.teacher import ScriptedTeacher

    if max_labels is not None and max_labels <= 0:
        raise ConfigError(f"--max-labels must be > 0; got {max_labels}")
    try:
        teacher_model = ScriptedTeacher(teacher, seed=seed)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    try:
        given = label_over_http(url, annotator, teacher_model, max_labels, idle_timeout, token=token)
    except LabellerError as exc:
        raise ConfigError(str(exc)) from None
    except OSError as exc:  # httpx.ConnectError and friends
        raise ConfigError(f"cannot reach {url} ({exc}); start `dipper serve` or fix --url") from None
    print(json.dumps({"annotator": annotator, "labels": given}))


def annotators(
    action: Annotated[Literal["add", "list"], tyro.conf.Positional],
    name: Annotated[str | None, tyro.conf.Positional] = None,
    run_dir: str = "",
    url: str = "http://127.0.0.1:8000",
) -> None:
    """Personal links for annotators: `add NAME` makes NAME a token and prints it with the page's link
    (JSON: annotator, token, url); `list` prints who has one. With `dipper serve --auth tokens` (the
    default off loopback) only that link labels under NAME. Works while the server runs.

    Args:
        action: add (a new link) or list (the names with one).
        name: add: the name the person's labels are stored under.
        run_dir: the run folder (`dipper serve --run-dir`) whose store keeps the links.
        url: the address people reach the labelling page at (the link starts with it).
    """
    from pydantic import TypeAdapter, ValidationError

    from app.api.routes.annotators import personal_link
    from app.api.schemas import AnnotatorName
    from db import DuplicateAnnotatorError, Store

    folder = Path(run_dir)
    if not run_dir or not folder.is_dir():
        raise ConfigError(f"run folder {run_dir!r} does not exist; pass the --run-dir of your `dipper serve`")
    if action == "list":
        if name is not None:
            raise ConfigError(f"`dipper annotators list` takes no name (got {name!r}); use `dipper annotators add {name}`")
        store = Store.for_run(folder)
        try:
            links = store.annotators_with_links()
        finally:
            store.close()
        print(json.dumps([{"annotator": who, "created_at": when.isoformat()} for who, when in links]))
        return
    if name is None:
        raise ConfigError("say who the link is for: `dipper annotators add NAME --run-dir DIR`")
    try:
        name = TypeAdapter(AnnotatorName).validate_python(name)
    except ValidationError as exc:
        raise ConfigError(f"annotator name {name!r} is not usable ({exc.errors()[0]['msg']}): use 1 to 128 "
                          "visible characters, with no control characters") from None
    store = Store.for_run(folder)
    try:
        token = store.add_annotator(name)
    except DuplicateAnnotatorError:
        raise ConfigError(f"{name!r} has a personal link already (its token is shown only when it is made); "
                          "give the person that link, or make one under another name") from None
    finally:
        store.close()
    print(json.dumps({"annotator": name, "token": token, "url": personal_link(url, name, token)}))


def export(run_dir: str, out: str | None = None) -> None:
    """Write every label of a run's store as JSON lines (to --out, or standard output).

    Args:
        run_dir: run folder whose store to read (or DIPPER_DATABASE_URL).
        out: file to write; standard output if not given.
    """
    from db import Store

    folder = Path(run_dir)
    if not folder.is_dir():
        raise ConfigError(f"run folder {folder} does not exist; pass the --run-dir of a `dipper train` or `dipper serve`")
    store = Store.for_run(folder)
    lines = [json.dumps({
        "label_id": r.id, "pair_id": r.pair_id, "annotator": r.annotator, "preference": r.preference,
        "p_left": r.p_left, "segment_1_id": r.segment_1_id, "segment_2_id": r.segment_2_id,
        "shown_at": r.shown_at.isoformat() if r.shown_at else None, "answered_at": r.answered_at.isoformat(),
    }) for r in store.label_records()]
    text = "".join(line + "\n" for line in lines)
    if out is None:
        sys.stdout.write(text)
    else:
        Path(out).write_text(text)


def demo(env: str, out: str | None = None, seed: int = 0) -> None:
    """Record the task's scripted demonstration (one succeeding episode) to an .npz file.

    The trainer records the same one (seed 0) itself at start; this writes it to look at or reuse.

    Args:
        env: task with a demonstration: push, pick_and_place or kitchen.
        out: file to write (default runs/demo__{env}__{seed}.npz).
        seed: reset seed of the demonstrated episode.
    """
    from trainer.demos import record_demo

    if seed < 0:
        raise ConfigError(f"--seed must be >= 0; got {seed}")
    demonstration = record_demo(env, seed)
    path = demonstration.save(out or f"runs/demo__{env}__{seed}.npz")
    print(json.dumps({"env": env, "seed": seed, "out": str(path), "steps": len(demonstration.action),
                      "success": demonstration.success}))


def sweep(
    extra: Annotated[tuple[str, ...], tyro.conf.Positional] = (),
    envs: str = "maze",
    algos: str = "default",
    seeds: str = "0,1,2",
    steps: int = 50_000,
    out: str = "runs/sweep",
    minutes: float = 0.0,
    grid: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = (),
    cpus_per_run: float = 1.0,
    address: str | None = None,
    final_eval_episodes: int = 100,
    eval_seed: int = 77,
) -> None:
    """Train every env × algo × seed (× grid point) as its own `dipper train` run folder under --out,
    each a Ray task, then score each by `dipper eval` into --out/results.csv.

    Rerunning the same command skips finished cells and resumes the others from their checkpoints; a
    failed cell is reported with its log's last line and the others go on (exit 1 if any failed).

    Args:
        extra: more `dipper train` flags for every cell, after -- (e.g. -- --lower.hidden 256).
        envs: tasks joined by commas (maze, push, pick_and_place, kitchen).
        algos: learners joined by commas (as `dipper train --algo`); default: each task's own (what
            `dipper train --env ENV` trains without --algo: on the maze dipper-reparam, elsewhere dipper-feasible).
        seeds: integer seeds joined by commas.
        steps: env steps per cell.
        out: the sweep's folder: a run folder per cell, results.csv, and `dipper plot`'s figures.
        minutes: wall-clock budget per cell (0: none), as `dipper train --minutes`.
        grid: FIELD=V1,V2,... : one cell per value of a `dipper train` field (repeatable: every combination).
        cpus_per_run: Ray CPUs per cell (and its torch threads unless --torch-threads is given after --).
        address: a Ray cluster to join (e.g. ray://head:10001); without it Ray starts on this machine's cores.
        final_eval_episodes: held-out episodes of each cell's final `dipper eval`.
        eval_seed: `dipper eval --seed` of the final score (held-out seeds, as every evaluation).
    """
    from trainer.sweep import SweepRequest, parse_grid, parse_seeds, run_sweep, split_list

    request = SweepRequest(
        envs=split_list(envs, "--envs", "maze,push"), algos=split_list(algos, "--algos", "dipper,hier"),
        seeds=parse_seeds(seeds), steps=steps, minutes=minutes, grid=parse_grid(list(grid)), extra=list(extra),
        out=Path(out), cpus_per_run=cpus_per_run, eval_episodes=final_eval_episodes, eval_seed=eval_seed,
        address=address)
    report = run_sweep(request)
    print(json.dumps(report))
    if report["failed"]:
        raise SystemExit(1)


def plot(sweep_dir: Annotated[str, tyro.conf.Positional]) -> None:
    """Figures (PNG and SVG: mean and 95 % bootstrap bands over seeds) and summary.md of a sweep folder.

    Args:
        sweep_dir: the --out folder of a `dipper sweep`.
    """
    from trainer.report import plot_sweep

    written = plot_sweep(Path(sweep_dir))
    print(json.dumps({"written": [str(path) for path in written]}))


def _with_task_defaults(command, args: list[str]):
    """``command`` (train or serve) with its config's default replaced by the task's defaults."""
    import types

    base = command.__defaults__[0]
    chosen, given = task_switches(args)
    defaults = task_defaults(chosen.get("env", base.env), chosen.get("algo"), given, base)
    copy = types.FunctionType(command.__code__, command.__globals__, command.__name__,
                              (defaults, *command.__defaults__[1:]), command.__closure__)
    copy.__doc__, copy.__annotations__, copy.__module__ = command.__doc__, command.__annotations__, command.__module__
    copy.__qualname__ = command.__qualname__
    return copy


def main(argv: list[str] | None = None) -> None:
    args = list(sys.argv[1:] if argv is None else argv)
    commands = {
        "train": _with_task_defaults(train, args),
        "eval": eval,
        "serve": _with_task_defaults(serve, args),
        "label": label,
        "annotators": annotators,
        "export": export,
        "demo": demo,
        "sweep": sweep,
        "plot": plot,
    }
    from db.migrate import StoreSchemaError

    try:
        tyro.extras.subcommand_cli_from_dict(commands, args=args, prog="dipper")
    except (ConfigError, StoreSchemaError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(EXIT_USAGE) from None


if __name__ == "__main__":
    main()
