"""gait-tuner serve | plan | simulate | optimize | map | deploy | emulate | identify | review: DARwIn-OP.

Heavy modules are imported inside each command so that ``deploy`` and ``emulate`` run with only
numpy and pyserial (the robot's onboard PC, the core install) and ``--help`` is instant. A
:class:`TunerError` (or an OSError, or a missing optional dependency) is printed as one clear line
with exit code 2, never as a traceback.

Conventions: results go to stdout (plain text, or JSON with ``--json``); diagnostics go to stderr
through :mod:`logging` (``-v`` more, ``-q`` only warnings and errors); ``-`` names stdin or stdout
wherever a file is read or written; SIGTERM ends any command like Ctrl-C does (exit 143).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import errno
import json
import logging
import os
import re
import signal
import socket
import sys
import tempfile
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from types import FrameType
from typing import IO, TYPE_CHECKING, Any

import tuner
from tuner.errors import FileFormatError, TunerError

log = logging.getLogger("tuner")

STDIO = Path("-")
"""The path that names stdin (where a file is read) or stdout (where one is written)."""

if TYPE_CHECKING:  # deploy's modules are imported by the deploy command only
    from tuner.robot.checks import DeployConfig
    from tuner.robot.connect import Robot
    from tuner.robot.log import Journal
    from tuner.robot.stream import Deployment

# Short flags for the parameters people type most (the rest use the field name).
_ALIASES = {"stride_length": "--stride", "stride_width": "--width", "step_period": "--period"}

# The optional dependencies and the extra that brings each (pyproject.toml).
_EXTRAS = {
    "scipy": "sim",
    "mujoco": "sim",
    "rerun": "sim",
    "pyarrow": "sim",
    "tqdm": "sim",
    "viser": "ui",
    "trimesh": "ui",
}


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is at the time of each record (pytest swaps it per test)."""

    def __init__(self) -> None:
        super().__init__()

    @property  # type: ignore[override]
    def stream(self) -> IO[str]:
        return sys.stderr

    @stream.setter
    def stream(self, _value: IO[str]) -> None:
        pass


class _Formatter(logging.Formatter):
    """``message`` for information, ``warning: message`` / ``error: message`` above it."""

    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record)
        return text if record.levelno < logging.WARNING else f"{record.levelname.lower()}: {text}"


def _configure_logging(verbosity: int) -> None:
    if not any(isinstance(h, _StderrHandler) for h in log.handlers):
        handler = _StderrHandler()
        handler.setFormatter(_Formatter("%(message)s"))
        log.addHandler(handler)
        log.propagate = False
    log.setLevel({-1: logging.WARNING, 0: logging.INFO}.get(verbosity, logging.DEBUG))


def _add_param_flags(parser: argparse.ArgumentParser) -> None:
    from tuner.gait import GaitParams

    group = parser.add_argument_group("gait parameters (SI units, angles in rad)")
    group.add_argument("--params", type=Path, help="a TOML file of GaitParams fields ('-': stdin)")
    group.add_argument(
        "--thesis",
        action="store_true",
        help="start from the thesis' best trial (Table 4.2, test 15) instead of the defaults",
    )
    for f in dataclasses.fields(GaitParams):
        flags = [f"--{f.name.replace('_', '-')}"]
        if f.name in _ALIASES:
            flags.insert(0, _ALIASES[f.name])
        choices = f.metadata.get("choices")
        kind = str if choices else int if isinstance(f.default, int) else float
        group.add_argument(
            *flags,
            dest=f"p_{f.name}",
            type=kind,
            choices=choices,
            default=None,
            metavar=f.name.upper(),
            help=f.metadata["doc"],
        )


def _read_input(path: Path) -> bytes:
    """The bytes of ``path``, or of stdin for ``-`` (refused from a terminal: it would wait forever)."""
    if path != STDIO:
        return path.read_bytes()
    if sys.stdin is None or sys.stdin.isatty():
        raise TunerError("'-' reads from stdin, which is a terminal here: pipe a file in or name it")
    return sys.stdin.buffer.read()


def params_from_args(args: argparse.Namespace):
    """GaitParams: the defaults (or ``--thesis``), then ``--params file.toml``, then the flags."""
    from tuner.gait import GaitParams
    from tuner.gait.params import THESIS_BEST_TRIAL, read_toml

    values: dict[str, object] = dict(THESIS_BEST_TRIAL) if args.thesis else {}
    if args.params is not None:
        source = "stdin" if args.params == STDIO else str(args.params)
        try:
            data = _read_input(args.params)
        except OSError as exc:
            raise FileFormatError(f"cannot read parameters from {source}: {exc.strerror or exc}") from exc
        values.update(read_toml(data, source))
    values.update({k[2:]: v for k, v in vars(args).items() if k.startswith("p_") and v is not None})
    return GaitParams.from_dict(values)


@contextlib.contextmanager
def _spooled_stdin(path: Path, suffix: str) -> Iterator[Path]:
    """``path`` itself, or for ``-`` a temporary copy of stdin (the loaders take a file name)."""
    if path != STDIO:
        yield path
        return
    data = _read_input(path)
    with tempfile.TemporaryDirectory(prefix="gait-tuner-") as folder:
        copy = Path(folder) / f"stdin{suffix}"
        copy.write_bytes(data)
        yield copy


def _load_input(path: Path, suffix: str, load: Callable[[Path], Any]) -> Any:
    """``load(path)``, or for ``-`` load a spooled copy of stdin, its errors naming stdin."""
    with _spooled_stdin(path, suffix) as copy:
        try:
            return load(copy)
        except FileFormatError as exc:
            if path != STDIO:
                raise
            raise FileFormatError(str(exc).replace(str(copy), "stdin")) from exc


def named_file(text: str) -> Path:
    """A file argument that is written as the command runs or read more than once (a deploy's gait
    and log, a recording): '-' would be a file of that name, so it is refused."""
    if text == "-":
        raise argparse.ArgumentTypeError("'-' (stdin/stdout) is not taken here: name a file")
    return Path(text)


def _gait_from_args(args: argparse.Namespace):
    from tuner.gait import Gait, plan

    if getattr(args, "gait", None) is not None:
        given = [k[2:] for k, v in vars(args).items() if k.startswith("p_") and v is not None]
        flags = [f"--{name.replace('_', '-')}" for name in given]
        flags += ["--params"] * (args.params is not None) + ["--thesis"] * args.thesis
        if flags:
            raise TunerError(
                f"{args.gait} is simulated as saved; parameter flags {', '.join(flags)} would be "
                "ignored: give either a gait file or parameters"
            )
        return _load_input(args.gait, ".npz", Gait.load)
    return plan(params_from_args(args))


_BINARY_TO_TERMINAL = "-o - writes a binary file to stdout, which is a terminal here: redirect it"


def _check_output(path: Path, *, makes_folder: bool, binary: bool = True) -> None:
    """Refuse, before a long run (a study, a map, a fit), an output it could not write at the end."""
    if path == STDIO:
        if binary and sys.stdout.isatty():
            raise TunerError(_BINARY_TO_TERMINAL)
    elif path.is_dir():
        raise TunerError(f"{path}: Is a directory")
    elif not makes_folder and not path.parent.is_dir():
        raise TunerError(f"{path}: No such file or directory")


def _write_output(path: Path, save: Callable[[Path], None], *, binary: bool) -> None:
    """``save(path)``; for ``-`` save to a temporary file and copy it to stdout."""
    if path != STDIO:
        save(path)
        log.info("saved %s", path)
        return
    if binary and sys.stdout.isatty():
        raise TunerError(_BINARY_TO_TERMINAL)
    with tempfile.TemporaryDirectory(prefix="gait-tuner-") as folder:
        copy = Path(folder) / "out"
        save(copy)
        sys.stdout.flush()
        sys.stdout.buffer.write(copy.read_bytes())
        sys.stdout.buffer.flush()


def _stdout_users(args: argparse.Namespace) -> list[str]:
    users = [flag for flag in ("output", "save_params") if getattr(args, flag, None) == STDIO]
    return [f"--{u.replace('_', '-')} -" for u in users] + ["--json"] * bool(getattr(args, "json", False))


def _reporter(args: argparse.Namespace) -> Callable[[str], None]:
    """Where the plain-text report goes: stdout, unless a file goes there (``-o -``); then it is a
    diagnostic on stderr, which ``-q`` silences."""
    users = _stdout_users(args)
    if len(users) > 1:
        raise TunerError(f"{' and '.join(users)} would all write to stdout: name a file for all but one")
    if users and users[0] != "--json":
        return lambda text: log.info("%s", text)
    return print


def _gait_report(gait) -> dict[str, Any]:
    return {
        "steps": gait.num_steps,
        "duration": gait.duration,
        "speed": gait.speed,
        "reach_margin": gait.reach_margin,
        "buildable": not gait.violations,
        "violations": [dataclasses.asdict(v) for v in gait.violations],
        "params": gait.params.to_dict(),
    }


def _print_json(report: dict[str, Any]) -> None:
    json.dump(report, sys.stdout, indent=2, allow_nan=False)
    print()


def _cmd_plan(args: argparse.Namespace) -> int:
    report_text = _reporter(args)
    gait = _gait_from_args(args)
    if args.save_params is not None:
        text = gait.params.to_toml()
        _write_output(args.save_params, lambda p: _write_text(p, text), binary=False)
    if args.output is not None:
        _write_output(args.output, gait.save, binary=True)
    if args.json:
        _print_json({"gait": _gait_report(gait)})
    else:
        report_text(gait.summary())
    return 0


def _write_text(path: Path, text: str) -> None:
    from tuner.files import write_atomically

    write_atomically(path, lambda fh: fh.write(text.encode()))


def _progress_bar(total: int):
    """A progress bar for the perturbation set that only draws on a terminal."""
    from tqdm import tqdm

    return tqdm(
        total=total,
        desc="perturbation set",
        unit="run",
        file=sys.stderr,
        disable=not sys.stderr.isatty() or log.level > logging.INFO or not total,
        leave=False,
    )


def _robot(args: argparse.Namespace):
    """The ``--robot`` profile (default: the shipped one)."""
    from tuner.profile import RobotProfile

    return RobotProfile.default() if args.robot is None else RobotProfile.load(args.robot)


def _cmd_simulate(args: argparse.Namespace) -> int:
    from tuner.evaluation import evaluate
    from tuner.sim import ModelVariant, perturbation_set
    from tuner.sim.run import controller_arrays

    report_text = _reporter(args)
    gait = _gait_from_args(args)
    profile = _robot(args)
    variant = ModelVariant(profile=profile)
    log.debug("simulating %d samples on the robot profile %s", gait.t.shape[0], profile.name)
    runs = len(perturbation_set(base=variant)) - 1 if args.robust else 0
    with _progress_bar(runs) as bar:
        evaluation = evaluate(
            gait, robust=args.robust, variant=variant, on_progress=lambda done, _n: bar.update(done - bar.n)
        )
    result, verdict, robustness = evaluation.result, evaluation.verdict, evaluation.robustness
    if result is None or verdict is None:
        raise TunerError(evaluation.error or "the gait could not be simulated")
    report: dict[str, Any] = {"robot_profile": profile.name, **evaluation.to_dict()}
    if args.output is not None:
        _write_output(
            args.output,
            lambda p: gait.save(
                p,
                verdict=verdict.to_dict(),
                robustness=report.get("robustness"),
                controller_arrays=controller_arrays(gait, profile),
            ),
            binary=True,
        )
    if args.record is not None:
        from tuner.recording import Recording

        with Recording(args.record, atomic=True) as rec:  # a full disk leaves no partial file
            rec.log_trial(result, robustness=report.get("robustness"))
        log.info("recorded %s", args.record)
    if args.json:
        _print_json({"gait": _gait_report(gait), **report})
    else:
        report_text(gait.summary())
        report_text(f"robot profile: {profile.name}")
        report_text(verdict.describe())
        if robustness is not None:
            report_text(robustness.describe())
    return 0 if verdict.walked else 1


# --- optimize / map (issue 11: tuner.optimize, tuner.stability_map) -------------------------------


def _cmd_optimize(args: argparse.Namespace) -> int:
    from tuner.optimize import SearchSpace, StudySpec, create_study, optimize
    from tuner.recording import session_path
    from tuner.sim import ModelVariant
    from tuner.sim.robustness import PERTURBATION_RUNS

    if args.space is not None and args.free is not None:
        raise TunerError("give either --space FILE or --free NAMES, not both")
    space = (
        SearchSpace.load(args.space)
        if args.space is not None
        else SearchSpace.from_names([n.strip() for n in args.free.split(",") if n.strip()])
        if args.free is not None
        else SearchSpace.default()
    )
    report_text = _reporter(args)
    name = f"gait-{args.objective}" if args.study_name is None else args.study_name
    output = args.output or Path("gaits") / f"{name}.npz"
    _check_output(output, makes_folder=True)
    spec = StudySpec(
        storage=args.storage,
        study_name=name,
        objective=args.objective,
        space=space,
        start=params_from_args(args),
        sampler=args.sampler,
        seed=args.seed,
        variant=ModelVariant(profile=_robot(args)),
        runs=PERTURBATION_RUNS if args.runs is None else args.runs,
    )
    _check_record(args.record)  # before the study exists (each worker would refuse it)
    record = None if args.no_record else args.record or session_path(args.sessions)
    interrupted: KeyboardInterrupt | None = None
    try:
        study = optimize(
            spec,
            n_trials=args.trials,
            timeout=args.timeout,
            workers=args.workers,
            record=record,
            progress=sys.stderr.isatty(),
        )
    except KeyboardInterrupt as exc:  # Ctrl-C / SIGTERM end the study: the best so far is still saved
        log.warning("interrupted: the finished trials are kept")
        study, interrupted = create_study(spec), exc  # the stored study, as it was left
    code = _after_optimize(args, spec, study, name, record, output, report_text)
    if interrupted is None:
        return code
    return 128 + signal.SIGTERM if isinstance(interrupted, _Terminated) else 130


def _after_optimize(
    args: argparse.Namespace,
    spec: Any,
    study: Any,
    name: str,
    record: Path | None,
    output: Path,
    report_text: Callable[[str], None],
) -> int:
    """Report the study and save its best gait: 0, or 1 when no trial is feasible yet."""
    from tuner.optimize import describe_trial, feasible_trials, save_best

    finished = [t for t in study.trials if t.state.is_finished()]
    best = feasible_trials(study)
    report_text(f"study {name!r} in {args.storage}: {len(finished)} trials, {len(best)} feasible")
    if record is not None:
        report_text(f"trials recorded to {record}" + (" (one file per worker)" if args.workers > 1 else ""))
    if not best:
        report_text("no trial met every constraint yet; run more trials (the study resumes)")
        return 1
    saved: list[tuple[Any, str]] = []
    _write_output(output, lambda path: saved.append(save_best(spec, best[0], path)), binary=True)
    gait, deployable = saved[0]
    report_text("best " + describe_trial(best[0]))
    report_text(gait.summary())
    report_text(
        "  "
        + ", ".join(
            f"{k} = {v:.4g}" if isinstance(v, float) else f"{k} = {v}" for k, v in best[0].params.items()
        )
    )
    report_text(f"the best gait, saved with its verdict: {deployable}")
    return 0


def _cmd_map(args: argparse.Namespace) -> int:
    from tuner.sim import ModelVariant
    from tuner.stability_map import save_png, sweep

    def limits(text: str | None) -> tuple[float, float] | None:
        if text is None:
            return None
        try:
            lo, hi = (float(v) for v in text.split(","))
        except ValueError:
            raise TunerError(f"axis limits {text!r}: give LOW,HIGH in SI units, e.g. 0.06,0.12") from None
        return lo, hi

    report_text = _reporter(args)
    _check_output(args.output, makes_folder=False)
    result = sweep(
        params_from_args(args),
        args.x,
        args.y,
        args.nx,
        args.ny,
        x_limits=limits(args.x_range),
        y_limits=limits(args.y_range),
        workers=args.workers,
        variant=ModelVariant(profile=_robot(args)),
    )
    _write_output(args.output, lambda path: save_png(result, path), binary=True)
    if args.json:
        json.dump(result.to_dict(), sys.stdout, indent=1)
        print()
    else:
        report_text(f"{result.x} × {result.y}, {len(result.xs)} × {len(result.ys)} cells")
    return 0


def _add_search_commands(command_parser: Callable[..., argparse.ArgumentParser], param_flags: bool) -> None:
    p = command_parser("optimize", help="search for the fastest robust gait with Optuna (resumable)")
    if param_flags:
        _add_param_flags(p)
    p.add_argument("--objective", choices=("speed", "margin", "energy"), default="speed")
    p.add_argument("--space", type=Path, help="TOML search space: field = [low, high] or [choices]")
    p.add_argument("--free", help="comma-separated fields to search over their whole ranges")
    p.add_argument(
        "--storage", default="studies.db", help="SQLite file or Optuna RDB URL (default studies.db)"
    )
    p.add_argument("--study-name", help="default gait-<objective>; an existing study is resumed")
    p.add_argument("--workers", type=int, default=1, help="worker processes on this machine (default 1)")
    p.add_argument("--trials", type=int, help="trials to run (shared by the workers)")
    p.add_argument("--timeout", type=float, help="stop starting trials after this many seconds")
    p.add_argument("--seed", type=int, help="seed of the sampler (worker i uses seed + i)")
    p.add_argument("--sampler", choices=("tpe", "cmaes"), default="tpe")
    p.add_argument("--sessions", type=Path, default=Path("sessions"), help="folder of session recordings")
    keep = p.add_mutually_exclusive_group()
    keep.add_argument("--record", type=Path, help="record every evaluated trial to this .rrd file")
    keep.add_argument("--no-record", action="store_true", help="do not record the trials")
    p.add_argument("-o", "--output", type=Path, help="save the best gait here (default gaits/<study>.npz)")
    p.add_argument("--robot", type=Path, help="robot profile (.toml) to search on; default: the shipped one")
    p.add_argument(
        "--runs", type=int, help="perturbation runs every candidate must walk (default: the whole set, 18)"
    )
    p.set_defaults(func=_cmd_optimize)

    p = command_parser("map", help="stability map: walked k of N over a grid of two parameters (PNG)")
    if param_flags:
        _add_param_flags(p)
    p.add_argument("--x", default="stride_length", help="field on the x axis (default stride_length)")
    p.add_argument("--y", default="step_period", help="field on the y axis (default step_period)")
    p.add_argument("--nx", type=int, default=7)
    p.add_argument("--ny", type=int, default=7)
    p.add_argument("--x-range", help="LOW,HIGH of x (default: the current value ± 30 %%)")
    p.add_argument("--y-range", help="LOW,HIGH of y")
    p.add_argument("--workers", type=int, help="worker processes (default: every core)")
    p.add_argument("--json", action="store_true", help="also print the cells as JSON")
    p.add_argument("-o", "--output", type=Path, default=Path("map.png"), help="PNG to write")
    p.add_argument("--robot", type=Path, help="robot profile (.toml) to simulate; default: the shipped one")
    p.set_defaults(func=_cmd_map)


def _check_address(host: str, port: int) -> None:
    """Refuse a host this machine cannot bind (viser would retry the next port forever) and a port
    in use (viser would quietly serve on the next free one, not the one asked for), before anything
    is started or recorded."""
    try:
        family, kind, _proto, _name, address = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
    except OSError as exc:
        raise TunerError(f"cannot serve on --host {host}: {exc}") from exc
    with socket.socket(family, kind) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server does
        try:
            probe.bind(address)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise TunerError(
                    f"cannot serve on port {port} of {host}: it is in use (another gait-tuner?); "
                    "choose another with --port"
                ) from exc
            raise TunerError(f"cannot serve on --host {host}: {exc}") from exc


def tcp_port(text: str) -> int:
    port = int(text)
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"{text[:12]}{'…' * (len(text) > 12)} is not a TCP port (0..65535)")
    return port


def _check_package_data() -> None:
    """Refuse to start (before a session recording is opened) if the model or a web asset is missing
    from the installation: a half-started serve would leave an empty session .rrd behind."""
    from tuner.sim.model import ROBOT_XML, SCENE_XML
    from tuner.ui.panels import WEB_ASSETS

    needed = [SCENE_XML, ROBOT_XML, *(WEB_ASSETS / n for n in ("help.toml", "theme.toml", "logo.svg"))]
    missing = [str(p) for p in needed if not p.is_file()]
    if missing:
        raise TunerError(
            f"this installation of the tuner is incomplete ({', '.join(missing)} missing): reinstall it"
        )


def _check_record(record: Path | None) -> None:
    if record is not None and (record.suffix != ".rrd" or record.is_dir()):
        raise TunerError(f"--record names a .rrd file; got {record} (a folder of sessions: --sessions)")


def _check_serve_paths(args: argparse.Namespace) -> None:
    """Refuse what serve would take for something else: ``--record x.txt`` (or a folder) was taken
    for a sessions folder ("…/x.txt/<date>.rrd: File exists"), and a --gaits file failed at Accept."""
    _check_record(args.record)
    for flag, folder in (("--gaits", args.gaits), ("--sessions", args.sessions)):
        if folder.exists() and not folder.is_dir():
            raise TunerError(f"{flag} names a folder; {folder} is a file")


def _cmd_serve(args: argparse.Namespace) -> int:
    _check_address(args.host, args.port)
    _check_serve_paths(args)
    _check_package_data()
    from tuner.ui.app import serve

    if args.host not in ("127.0.0.1", "localhost", "::1"):
        log.warning("serving on %s: anyone who can reach this machine can move the robot.", args.host)
    serve(
        host=args.host,
        port=args.port,
        gaits_dir=args.gaits,
        recording=None if args.no_record else (args.record or args.sessions),
        profile=_robot(args),
    )
    return 0


DEPLOY_COMPLETED, DEPLOY_MOVED, DEPLOY_NOT_MOVED, DEPLOY_LOG_LOST = 0, 1, 2, 3
"""``gait-tuner deploy`` exit codes: the whole gait ran; the robot moved but the stream ended early
(fault, stop, Ctrl-C); nothing moved (bad input, a check refused, connect failed, the answer was
no); the robot moved but its log could not be kept whole (a full disk; the message says how the
stream ended). docs/robot.md, "Exit codes"."""


def _cmd_deploy(args: argparse.Namespace) -> int:
    """Check, connect, ask, stream; the log is journaled as it streams and kept as .npz at the end."""
    from tuner import gaitfile
    from tuner.control import controller_from_file
    from tuner.robot import checks, stream
    from tuner.robot.calibration import load_offsets
    from tuner.robot.checks import GaitFrames, check_gait
    from tuner.robot.log import default_log_path, open_journal

    say = log.info if args.json else print  # --json: stdout carries only the summary
    config = checks.DEFAULT_CONFIG
    if args.robot is not None:  # the profile whose gains deploy writes (default: the shipped one)
        config = dataclasses.replace(config, profile=_robot(args))
    log_path = None if args.no_log else args.log or default_log_path(args.gait)
    saved = gaitfile.read(args.gait)
    frames = GaitFrames.of(saved, args.gait.stem)
    offsets = load_offsets(args.offsets) if args.offsets is not None else None
    checked = check_gait(frames, offsets, force=args.force, config=config)  # refuses before connecting
    controller = controller_from_file(saved, config.profile)  # feed-forward from the deployed profile
    uses_controller = controller.feedback or controller.settings.feedforward
    rows = len(checked.goals)
    say(f"{args.gait}: {rows} frames, {rows * config.period:.2f} s, checks passed")
    journal = open_journal(log_path, args.port, frames.name) if log_path is not None else None

    def deployment_for(robot: Robot) -> Deployment:
        say(robot.describe())
        deployment = stream.Deployment(
            robot,
            checked,
            config=config,
            journal=journal,
            controller=controller if uses_controller else None,
        )
        if deployment.warning:
            log.warning("%s", deployment.warning)
        return deployment

    return _connect_ask_stream(
        args, config, journal, log_path, deployment_for, "Move the robot? [y/N] ", as_json=args.json
    )


def _connect_ask_stream(
    args: argparse.Namespace,
    config: DeployConfig,
    journal: Journal | None,
    log_path: Path | None,
    deployment_for: Callable[[Robot], Deployment],
    question: str,
    as_json: bool = False,
) -> int:
    """Connect to ``args.port``, build the deployment, ask ``question`` (unless ``--yes``), stream it;
    the exit code. Shared by ``deploy`` and ``identify excite``: the same safe path for every motion.
    When nothing was streamed the journal is removed (no log of a motion that did not happen)."""
    from tuner.robot.checks import DeployRefused
    from tuner.robot.connect import connect

    started = False
    try:
        robot = connect(args.port, config)
        try:
            deployment = deployment_for(robot)
            if not args.yes:
                if not sys.stdin or not sys.stdin.isatty():
                    raise DeployRefused(
                        "cannot ask before moving: stdin is not a terminal (pass --yes to skip asking)"
                    )
                if input(question).strip().lower() not in ("y", "yes"):
                    (log.info if as_json else print)("not moved")  # stdout is the JSON's
                    return DEPLOY_NOT_MOVED
            started = True
            return _stream(deployment, log_path, as_json=as_json)
        finally:
            robot.close()
    finally:
        if journal is not None and not started:
            journal.remove()


def _stream(deployment: Deployment, log_path: Path | None, as_json: bool = False) -> int:
    """Run a checked deployment to its end (Ctrl-C stops it); keep its log; the exit code.

    ``as_json``: the summary is one JSON object on stdout (outcome, reason, moved, rows, log, exit
    code) and the progress lines go to the log (stderr)."""

    code, where = _run_stream(deployment, log_path, quiet=as_json)
    if as_json:
        result = deployment.log
        summary = {
            "outcome": result.outcome,
            "reason": result.reason,
            "moved": deployment.moved,
            "rows_sent": len(result.goal_ticks),
            "gait_rows_sent": max(0, len(result.goal_ticks) - result.gait_start),
            "log": where,
            "exit_code": code,
        }
        json.dump(summary, sys.stdout)
        print()
    return code


def _run_stream(deployment: Deployment, log_path: Path | None, quiet: bool) -> tuple[int, str | None]:
    """The stream itself (see :func:`_stream`); the exit code and where the log was kept."""
    from tuner.robot.log import keep_log

    say = log.info if quiet else print
    terminal = sys.stdout.isatty() and not quiet
    deployment.start()
    try:
        while not deployment.wait(0.5):
            if terminal:
                print(f"\r{deployment.status:<70}", end="", flush=True)
    except KeyboardInterrupt:
        pass
    finally:  # also on Ctrl-C or an unexpected error here: stop, then keep what was sent
        deployment.stop()
        deployment.wait()
    result = deployment.log
    if terminal:
        print("\r", end="")
    say(deployment.status)
    say(next((text for _, text in result.events if text.startswith("streaming thread")), ""))
    if not deployment.moved:
        code = DEPLOY_NOT_MOVED
    else:
        code = DEPLOY_COMPLETED if result.outcome == "completed" else DEPLOY_MOVED
    if log_path is None:
        return code, None
    try:
        where = keep_log(result, log_path, deployment.journal)
    except OSError as exc:
        print(f"error: cannot keep the whole deployment log {log_path}: {exc}", file=sys.stderr)
        return (DEPLOY_LOG_LOST if deployment.moved else code), None
    say(f"deployment log: {where}")
    return code, where


def _cmd_identify_excite(args: argparse.Namespace) -> int:
    """Connect, ask, stream the identification excitation to the hung robot, keep its log."""
    from tuner.identify import describe_run, excitation_deployment
    from tuner.robot import checks
    from tuner.robot.calibration import load_offsets
    from tuner.robot.log import DeployLog, default_log_path, open_journal

    config = dataclasses.replace(checks.DEFAULT_CONFIG, profile=_robot(args))
    log_path = args.output or default_log_path(Path("identify"))
    offsets = load_offsets(args.offsets) if args.offsets is not None else None
    journal = open_journal(log_path, args.port, "identify")

    def deployment_for(robot: Robot) -> Deployment:
        print(robot.describe())
        deployment = excitation_deployment(robot, config, offsets, journal)
        rows = len(deployment.goals)
        print(f"identification excitation: {rows} rows, {rows * config.period:.1f} s after the ramp")
        print(f"WARNING: {deployment.warning}")
        return deployment

    question = "Is the robot hanging by its handle, feet free? Move it? [y/N] "
    code = _connect_ask_stream(args, config, journal, log_path, deployment_for, question)
    if code in (DEPLOY_COMPLETED, DEPLOY_MOVED):
        print(describe_run(DeployLog.load(log_path)))
        print(f"fit it with: gait-tuner identify fit {log_path} -o my_robot.toml")
    return code


def _cmd_identify_fit(args: argparse.Namespace) -> int:
    """Fit the base profile's servo figures to a recorded run; write the identified profile."""
    from tuner.robot.log import DeployLog
    from tuner.sim.identify import fit

    report_text = _reporter(args)
    _check_output(args.output, makes_folder=False, binary=False)  # before the fit's minute
    base = _robot(args)
    run = _load_input(args.run, ".npz", DeployLog.load)
    origin = "stdin" if args.run == STDIO else args.run.name
    result = fit(run, base, source=f"identified from {origin}")
    report_text(result.table())
    profile = dataclasses.replace(result.profile, name=f"{base.name}, identified from {origin}")
    _write_output(args.output, lambda path: _write_text(path, profile.to_toml()), binary=False)
    if args.output != STDIO:
        report_text(f"use it with --robot {args.output} (simulate, serve, deploy, emulate)")
    return 0


def _cmd_emulate(args: argparse.Namespace) -> int:
    from tuner.robot.emulator import emulate_cli

    return emulate_cli(
        wire_time=args.wire_time,
        faults=args.fault,
        physics=args.physics,
        hang=args.hang,
        lockstep=args.lockstep,
        robot=args.robot,
    )


def _cmd_review(args: argparse.Namespace) -> int:
    from tuner.recording import _find_recording, review

    if not args.json:
        return review(args.file, sessions_dir=args.sessions)
    path = _find_recording(args.file, args.sessions)
    with contextlib.redirect_stdout(sys.stderr):  # the viewer's instructions are diagnostics here
        code = review(path, sessions_dir=args.sessions)
    _print_json({"recording": str(path), "bytes": path.stat().st_size})
    return code


def _emulator_fault_help() -> str:
    from tuner.robot.emulator import FAULT_HELP

    return FAULT_HELP


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The CLI. Only ``plan`` and ``simulate`` get the GaitParams flags (and the scipy import they
    need), and only ``emulate`` the emulator's help, so each command imports just what it uses."""
    param_flags = command in ("plan", "simulate", "optimize", "map")
    common = argparse.ArgumentParser(add_help=False)
    talk = common.add_mutually_exclusive_group()
    talk.add_argument("-v", "--verbose", action="count", default=0, help="say more on stderr (-vv: debug)")
    talk.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors on stderr")

    parser = argparse.ArgumentParser(prog="gait-tuner", description=__doc__.split("\n")[0])
    parser.add_argument("--version", action="version", version=f"%(prog)s {tuner.__version__}")
    sub = parser.add_subparsers(dest="command")

    def command_parser(name: str, **kwargs: Any) -> argparse.ArgumentParser:
        return sub.add_parser(name, parents=[common], **kwargs)

    p = command_parser("serve", help="the browser tuner (default)")
    p.add_argument("--host", default="127.0.0.1", help="interface to bind (default 127.0.0.1)")
    p.add_argument("--port", type=tcp_port, default=8080)
    p.add_argument("--gaits", type=Path, default=Path("gaits"), help="folder of accepted gaits")
    p.add_argument("--sessions", type=Path, default=Path("sessions"), help="folder of session recordings")
    keep = p.add_mutually_exclusive_group()
    keep.add_argument("--record", type=Path, default=None, help="record this session to this .rrd file")
    keep.add_argument("--no-record", action="store_true", help="do not record the session")
    p.add_argument("--robot", type=Path, help="robot profile (.toml) to simulate; default: the shipped one")
    p.set_defaults(func=_cmd_serve)

    p = command_parser("plan", help="plan a gait and print its summary")
    if param_flags:
        _add_param_flags(p)
    p.add_argument("-o", "--output", type=Path, help="save the gait as .npz ('-': stdout)")
    p.add_argument(
        "--save-params", type=Path, metavar="P.TOML", help="save the parameters as TOML ('-': stdout)"
    )
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_cmd_plan, gait=None)

    p = command_parser("simulate", help="simulate a gait in MuJoCo and print the verdict")
    p.add_argument(
        "gait", type=Path, nargs="?", help="a saved gait (.npz; '-': stdin); else plan from the flags"
    )
    if param_flags:
        _add_param_flags(p)
    p.add_argument("--json", action="store_true", help="print the gait summary, verdict and metrics as JSON")
    p.add_argument("--robust", action="store_true", help="also run the perturbation set")
    p.add_argument("--robot", type=Path, help="robot profile (.toml) to simulate; default: the shipped one")
    p.add_argument("--record", type=Path, help="record the trial to this .rrd file")
    p.add_argument(
        "-o",
        "--output",
        type=Path,
        help="save the gait with its simulated verdict (what deploy needs; '-': stdout)",
    )
    p.set_defaults(func=_cmd_simulate)

    _add_search_commands(command_parser, param_flags)

    p = command_parser("deploy", help="stream a saved gait to a DARwIn-OP over serial")
    p.add_argument("gait", type=named_file, help="a saved gait (.npz) with its simulated verdict")
    p.add_argument("--port", required=True, help="serial port of the CM-730, e.g. /dev/ttyUSB0")
    p.add_argument("--offsets", type=Path, help="the robot's config.ini with an [Offset] block")
    p.add_argument("--yes", action="store_true", help="do not ask before moving")
    p.add_argument("--force", action="store_true", help="deploy even if the simulated verdict is a fall")
    p.add_argument(
        "--robot", type=Path, help="robot profile (.toml) whose gains are written; default: the shipped one"
    )
    keep = p.add_mutually_exclusive_group()
    keep.add_argument(
        "--log",
        type=named_file,
        help="save every goal sent and every reading here (.npz; default: "
        "deploy-logs/<gait>-<YYYYmmdd-HHMMSS>.npz next to the gait), also after a fault or Ctrl-C",
    )
    keep.add_argument("--no-log", action="store_true", help="keep no deployment log")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object on stdout")
    p.set_defaults(func=_cmd_deploy)

    p = command_parser(
        "emulate",
        help="a fake CM-730 + 20 MX-28 on a pseudo-terminal",
        epilog=_emulator_fault_help() if command == "emulate" else None,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--wire-time", action="store_true", help="delay replies by their 1 Mbps wire time")
    p.add_argument("--fault", action="append", default=[], help="inject a fault (grammar below)")
    p.add_argument(
        "--physics", action="store_true", help="the servos and IMU are the MuJoCo robot, stepped in real time"
    )
    p.add_argument(
        "--hang", action="store_true", help="with --physics: the robot hangs by its torso, feet free"
    )
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="with --physics: the physics clock follows the bus (8 ms per goal SYNC_WRITE), deterministic",
    )
    p.add_argument(
        "--robot", type=Path, help="with --physics: the robot profile (.toml) the MuJoCo robot is built from"
    )
    p.set_defaults(func=_cmd_emulate)

    p = command_parser("identify", help="measure a robot's servo figures: excite the hung robot, then fit")
    steps = p.add_subparsers(dest="step", required=True)
    q = steps.add_parser("excite", help="stream the excitation to the robot hung by its handle; log the run")
    q.add_argument("--port", required=True, help="serial port of the CM-730, e.g. /dev/ttyUSB0")
    q.add_argument(
        "-o",
        "--output",
        type=named_file,
        help="the run's log (.npz; default deploy-logs/identify-<time>.npz)",
    )
    q.add_argument(
        "--robot", type=Path, help="robot profile (.toml) whose gains are streamed; default: shipped"
    )
    q.add_argument("--offsets", type=Path, help="the robot's config.ini with an [Offset] block")
    q.add_argument("--yes", action="store_true", help="do not ask before moving")
    q.set_defaults(func=_cmd_identify_excite)
    q = steps.add_parser("fit", help="fit the profile's servo figures to a run; write the identified profile")
    q.add_argument("run", type=Path, help="the run's log from `identify excite` ('-': stdin)")
    q.add_argument(
        "-o", "--output", type=Path, required=True, help="the identified profile (.toml; '-': stdout)"
    )
    q.add_argument(
        "--robot", type=Path, help="the profile the run was streamed with; default: the shipped one"
    )
    q.set_defaults(func=_cmd_identify_fit)

    p = command_parser("review", help="open a session recording in the rerun viewer")
    p.add_argument("file", type=named_file, nargs="?", help="a .rrd file (default: the newest session)")
    p.add_argument("--sessions", type=Path, default=Path("sessions"))
    p.add_argument("--json", action="store_true", help="print which recording was opened as JSON")
    p.set_defaults(func=_cmd_review)
    return parser


_COMMANDS = ("serve", "plan", "simulate", "optimize", "map", "deploy", "emulate", "identify", "review")
"""build_parser's commands (tests/test_cli.py holds the two together): -v / -q may come before them."""
_TALK = re.compile(r"-v+|--verbose|-q|--quiet")


def _command_first(argv: list[str]) -> list[str]:
    """``gait-tuner -v plan …`` → ``plan -v …``: -v / -q are every command's options, and before the
    command they read as serve's, leaving "unrecognized arguments: plan"."""
    talk = 0
    while talk < len(argv) and _TALK.fullmatch(argv[talk]):
        talk += 1
    if 0 < talk < len(argv) and argv[talk] in _COMMANDS:
        return [argv[talk], *argv[:talk], *argv[talk + 1 :]]
    return argv


def _join_negative_values(argv: list[str]) -> list[str]:
    """``--stride -inf`` → ``--stride=-inf``: argparse takes a value starting with '-' for a flag
    unless it looks like a plain negative number, so ``-inf``, ``-1e400`` or ``-nan`` would be
    refused as "expected one argument" while ``--stride=-inf`` is parsed (and then range-checked)."""
    joined: list[str] = []
    i = 0
    while i < len(argv):
        token = argv[i]
        if (
            token.startswith("--")
            and "=" not in token
            and i + 1 < len(argv)
            and _is_negative_number(argv[i + 1])
        ):
            joined.append(f"{token}={argv[i + 1]}")
            i += 2
        else:
            joined.append(token)
            i += 1
    return joined


def _is_negative_number(text: str) -> bool:
    if not text.startswith("-") or text.startswith("--"):
        return False
    try:
        float(text)
    except ValueError:
        return False
    return True


def _describe(exc: BaseException) -> str:
    """One line for a person: an OSError as "path: reason", a missing extra as what to install."""
    if isinstance(exc, ModuleNotFoundError):
        root = (exc.name or "").split(".")[0]
        extra = _EXTRAS.get(root, "all")
        return f"{root} is not installed; this command needs: pip install 'darwin-gait-tuner[{extra}]'"
    if isinstance(exc, OSError) and exc.strerror and exc.filename is not None:
        return f"{exc.filename}: {exc.strerror}"
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the main thread is so that it unwinds like Ctrl-C (robot stopped,
    workers closed, recording closed whole)."""


_TERM_GRACE = 10.0
"""After SIGTERM, how long the command may take to unwind before it is killed outright; s."""

_watchdogs: list[threading.Timer] = []


def _die_by_sigterm() -> None:
    """End now by SIGTERM's default action: quiet, exit status 143 to the shell."""
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    os.kill(os.getpid(), signal.SIGTERM)


def _importing(frame: FrameType | None) -> bool:
    while frame is not None:
        if frame.f_code.co_filename.startswith("<frozen importlib"):
            return True
        frame = frame.f_back
    return False


def _on_sigterm(_signum: int, frame: FrameType | None) -> None:
    """Unwind like Ctrl-C, except inside an import: libraries that catch BaseException around an
    optional import (trimesh does, in serve's start-up) would swallow the KeyboardInterrupt and fail
    later with a traceback; an import has done nothing that needs cleaning up, so end at once. A
    watchdog ends the command by the default action if it has not unwound in ``_TERM_GRACE``."""
    if _importing(frame):
        _die_by_sigterm()
    watchdog = threading.Timer(_TERM_GRACE, _die_by_sigterm)
    watchdog.daemon = True
    watchdog.start()
    _watchdogs.append(watchdog)
    raise _Terminated


def main(argv: list[str] | None = None) -> int:
    argv = _command_first(sys.argv[1:] if argv is None else list(argv))
    if not argv or (argv[0].startswith("-") and argv[0] not in ("-h", "--help", "--version")):
        argv = ["serve", *argv]
    argv = _join_negative_values(argv)
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _on_sigterm) if in_main_thread else None
    _configure_logging(0)
    try:
        try:
            # deploy / emulate must run on the robot's PC with only numpy + pyserial: no gait import there.
            parser = build_parser(argv[0])
            args = parser.parse_args(argv)
        except SystemExit as exc:  # --help, --version, or a usage error (argparse printed it)
            return exc.code if isinstance(exc.code, int) else 2
        _configure_logging(-1 if args.quiet else args.verbose)
        if args.command is None:
            parser.print_help()
            return 2
        return args.func(args)
    except (TunerError, OSError, ModuleNotFoundError, OverflowError, RecursionError) as exc:
        # OSError: an output folder that does not exist, a full disk; OverflowError/RecursionError:
        # a value too large or nested too deep that a check upstream of the one line missed.
        if isinstance(exc, BrokenPipeError):  # `gait-tuner plan --json | head -1`: not an error
            _silence_stdout()
            return 1
        log.error("%s", _describe(exc))
        log.debug("details", exc_info=exc)
        return 2
    except _Terminated:
        return 128 + signal.SIGTERM
    except KeyboardInterrupt:
        return 130
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        while _watchdogs:  # unwound in time (main() also runs inside tests: never kill them later)
            _watchdogs.pop().cancel()


def _silence_stdout() -> None:
    """After a broken pipe, point stdout at /dev/null so the interpreter's final flush is quiet."""
    with contextlib.suppress(OSError, ValueError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())


if __name__ == "__main__":
    sys.exit(main())
