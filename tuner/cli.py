"""``gait-tuner serve | plan | simulate | deploy | emulate | review``.

Heavy modules are imported inside each command so that ``deploy`` and ``emulate`` run with only
numpy and pyserial (the robot's onboard PC) and ``--help`` is instant. A :class:`TunerError` is
printed as one clear line with exit code 2, never as a traceback.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import socket
import sys
import tomllib
from pathlib import Path
from typing import TYPE_CHECKING

from tuner.errors import FileFormatError, TunerError

if TYPE_CHECKING:  # deploy's modules are imported by the deploy command only
    from tuner.robot.stream import Deployment

# Short flags for the parameters people type most (the rest use the field name).
_ALIASES = {"stride_length": "--stride", "stride_width": "--width", "step_period": "--period"}


def _add_param_flags(parser: argparse.ArgumentParser) -> None:
    from tuner.gait import GaitParams

    group = parser.add_argument_group("gait parameters (SI units, angles in rad)")
    group.add_argument("--params", type=Path, help="a TOML file of GaitParams fields")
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


def params_from_args(args: argparse.Namespace):
    """GaitParams: the defaults (or ``--thesis``), then ``--params file.toml``, then the flags."""
    from tuner.gait import GaitParams
    from tuner.gait.params import THESIS_BEST_TRIAL

    values: dict[str, object] = dict(THESIS_BEST_TRIAL) if args.thesis else {}
    if args.params is not None:
        try:
            values.update(tomllib.loads(args.params.read_text()))
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise FileFormatError(f"cannot read parameters from {args.params}: {exc}") from exc
    values.update({k[2:]: v for k, v in vars(args).items() if k.startswith("p_") and v is not None})
    return GaitParams.from_dict(values)


def _gait_from_args(args: argparse.Namespace):
    from tuner.gait import Gait, plan

    if getattr(args, "gait", None) is not None:
        flags = [f"--{k[2:]}" for k, v in vars(args).items() if k.startswith("p_") and v is not None]
        flags += ["--params"] * (args.params is not None) + ["--thesis"] * args.thesis
        if flags:
            raise TunerError(
                f"{args.gait} is simulated as saved; parameter flags {flags} would be "
                "ignored: give either a gait file or parameters"
            )
        return Gait.load(args.gait)
    return plan(params_from_args(args))


def _cmd_plan(args: argparse.Namespace) -> int:
    gait = _gait_from_args(args)
    print(gait.summary())
    if args.output is not None:
        gait.save(args.output)
        print(f"saved {args.output}")
    return 0


def _robot(args: argparse.Namespace):
    """The ``--robot`` profile (default: the shipped one)."""
    from tuner.profile import RobotProfile

    return RobotProfile.default() if args.robot is None else RobotProfile.load(args.robot)


def _cmd_simulate(args: argparse.Namespace) -> int:
    from tuner.sim import ModelVariant, evaluate_robustness, simulate
    from tuner.sim.run import controller_arrays

    gait = _gait_from_args(args)
    profile = _robot(args)
    result = simulate(gait, ModelVariant(profile=profile))
    report = {"robot_profile": profile.name, "verdict": result.verdict.to_dict()}
    if args.robust:
        robustness = evaluate_robustness(gait, nominal=result)
        report["robustness"] = robustness.to_dict()
    if args.output is not None:
        gait.save(
            args.output,
            verdict=result.verdict.to_dict(),
            robustness=report.get("robustness"),
            controller_arrays=controller_arrays(gait, profile),
        )
    if args.record is not None:
        from tuner.recording import Recording

        with Recording(args.record) as rec:
            rec.log_trial(result, robustness=report.get("robustness"))
    if args.json:
        json.dump(report, sys.stdout, indent=2)
        print()
    else:
        print(gait.summary())
        print(f"robot profile: {profile.name}")
        print(result.verdict.describe())
        if args.robust:
            print(robustness.describe())
        if args.output is not None:
            print(f"saved {args.output} with its verdict")
    return 0 if result.verdict.walked else 1


def _check_host(host: str) -> None:
    """Refuse a host this machine cannot bind (viser would retry the next port forever)."""
    try:
        family, kind, _proto, _name, address = socket.getaddrinfo(host, 0, type=socket.SOCK_STREAM)[0]
        with socket.socket(family, kind) as probe:
            probe.bind(address)
    except OSError as exc:
        raise TunerError(f"cannot serve on --host {host}: {exc}") from exc


def tcp_port(text: str) -> int:
    port = int(text)
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"{port} is not a TCP port (0..65535)")
    return port


def _cmd_serve(args: argparse.Namespace) -> int:
    _check_host(args.host)
    from tuner.ui.app import serve

    if args.host not in ("127.0.0.1", "localhost", "::1"):
        print(
            f"WARNING: serving on {args.host}: anyone who can reach this machine can move the robot.",
            file=sys.stderr,
        )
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
    from tuner.profile import RobotProfile
    from tuner.robot import checks, stream
    from tuner.robot.calibration import load_offsets
    from tuner.robot.checks import DeployRefused, GaitFrames, check_gait
    from tuner.robot.connect import connect
    from tuner.robot.log import default_log_path, open_journal

    config = checks.DEFAULT_CONFIG
    log = None if args.no_log else args.log or default_log_path(args.gait)
    frames = GaitFrames.read(args.gait)
    offsets = load_offsets(args.offsets) if args.offsets is not None else None
    checked = check_gait(frames, offsets, force=args.force, config=config)  # refuses before connecting
    controller = controller_from_file(gaitfile.read(args.gait), RobotProfile.default())
    uses_controller = controller.feedback or controller.settings.feedforward
    rows = len(checked.goals)
    print(f"{args.gait}: {rows} frames, {rows * config.period:.2f} s, checks passed")
    journal = open_journal(log, args.port, frames.name) if log is not None else None
    started = False
    try:
        robot = connect(args.port, config)
        try:
            print(robot.describe())
            deployment = stream.Deployment(
                robot,
                checked,
                config=config,
                journal=journal,
                controller=controller if uses_controller else None,
            )
            if deployment.warning:
                print(f"WARNING: {deployment.warning}")
            if not args.yes:
                if not sys.stdin or not sys.stdin.isatty():
                    raise DeployRefused(
                        "cannot ask before moving: stdin is not a terminal (pass --yes to skip asking)"
                    )
                if input("Move the robot? [y/N] ").strip().lower() not in ("y", "yes"):
                    print("not moved")
                    return DEPLOY_NOT_MOVED
            started = True
            return _stream(deployment, log)
        finally:
            robot.close()
    finally:
        if journal is not None and not started:
            journal.remove()  # nothing was streamed: no log, no journal


def _stream(deployment: Deployment, log: Path | None) -> int:
    """Run a checked deployment to its end (Ctrl-C stops it); keep its log; the exit code."""
    from tuner.robot.log import keep_log

    terminal = sys.stdout.isatty()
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
    print(("\r" if terminal else "") + deployment.status)
    print(next((text for _, text in result.events if text.startswith("streaming thread")), ""))
    if not deployment.moved:
        code = DEPLOY_NOT_MOVED
    else:
        code = DEPLOY_COMPLETED if result.outcome == "completed" else DEPLOY_MOVED
    if log is None:
        return code
    try:
        where = keep_log(result, log, deployment.journal)
    except OSError as exc:
        print(f"error: cannot keep the whole deployment log {log}: {exc}", file=sys.stderr)
        return DEPLOY_LOG_LOST if deployment.moved else code
    print(f"deployment log: {where}")
    return code


def _cmd_emulate(args: argparse.Namespace) -> int:
    from tuner.robot.emulator import emulate_cli

    return emulate_cli(
        wire_time=args.wire_time,
        faults=args.fault,
        physics=args.physics,
        hang=args.hang,
        lockstep=args.lockstep,
    )


def _cmd_review(args: argparse.Namespace) -> int:
    from tuner.recording import review

    return review(args.file, sessions_dir=args.sessions)


def _emulator_fault_help() -> str:
    from tuner.robot.emulator import FAULT_HELP

    return FAULT_HELP


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The CLI. Only ``plan`` and ``simulate`` get the GaitParams flags (and the scipy import they
    need), and only ``emulate`` the emulator's help, so each command imports just what it uses."""
    param_flags = command in ("plan", "simulate")
    parser = argparse.ArgumentParser(prog="gait-tuner", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command")

    p = sub.add_parser("serve", help="the browser tuner (default)")
    p.add_argument("--host", default="127.0.0.1", help="interface to bind (default 127.0.0.1)")
    p.add_argument("--port", type=tcp_port, default=8080)
    p.add_argument("--gaits", type=Path, default=Path("gaits"), help="folder of accepted gaits")
    p.add_argument("--sessions", type=Path, default=Path("sessions"), help="folder of session recordings")
    p.add_argument("--record", type=Path, default=None, help="record this session to this .rrd file")
    p.add_argument("--no-record", action="store_true", help="do not record the session")
    p.add_argument("--robot", type=Path, help="robot profile (.toml) to simulate; default: the shipped one")
    p.set_defaults(func=_cmd_serve)

    p = sub.add_parser("plan", help="plan a gait and print its summary")
    if param_flags:
        _add_param_flags(p)
    p.add_argument("-o", "--output", type=Path, help="save the gait as .npz")
    p.set_defaults(func=_cmd_plan, gait=None)

    p = sub.add_parser("simulate", help="simulate a gait in MuJoCo and print the verdict")
    p.add_argument("gait", type=Path, nargs="?", help="a saved gait (.npz); else plan from the flags")
    if param_flags:
        _add_param_flags(p)
    p.add_argument("--json", action="store_true", help="print the verdict and metrics as JSON")
    p.add_argument("--robust", action="store_true", help="also run the perturbation set")
    p.add_argument("--robot", type=Path, help="robot profile (.toml) to simulate; default: the shipped one")
    p.add_argument("--record", type=Path, help="record the trial to this .rrd file")
    p.add_argument(
        "-o", "--output", type=Path, help="save the gait with its simulated verdict (what deploy needs)"
    )
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser("deploy", help="stream a saved gait to a DARwIn-OP over serial")
    p.add_argument("gait", type=Path, help="a saved gait (.npz) with its simulated verdict")
    p.add_argument("--port", required=True, help="serial port of the CM-730, e.g. /dev/ttyUSB0")
    p.add_argument("--offsets", type=Path, help="the robot's config.ini with an [Offset] block")
    p.add_argument("--yes", action="store_true", help="do not ask before moving")
    p.add_argument("--force", action="store_true", help="deploy even if the simulated verdict is a fall")
    logging = p.add_mutually_exclusive_group()
    logging.add_argument(
        "--log",
        type=Path,
        help="save every goal sent and every reading here (.npz; default: "
        "deploy-logs/<gait>-<YYYYmmdd-HHMMSS>.npz next to the gait), also after a fault or Ctrl-C",
    )
    logging.add_argument("--no-log", action="store_true", help="keep no deployment log")
    p.set_defaults(func=_cmd_deploy)

    p = sub.add_parser(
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
    p.set_defaults(func=_cmd_emulate)

    p = sub.add_parser("review", help="open a session recording in the rerun viewer")
    p.add_argument("file", type=Path, nargs="?", help="a .rrd file (default: the newest session)")
    p.add_argument("--sessions", type=Path, default=Path("sessions"))
    p.set_defaults(func=_cmd_review)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or (argv[0].startswith("-") and argv[0] not in ("-h", "--help")):
        argv = ["serve", *argv]
    # deploy / emulate must run on the robot's PC with only numpy + pyserial: no gait import there.
    parser = build_parser(argv[0])
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (TunerError, OSError) as exc:  # OSError: an output folder that does not exist, a full disk
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
