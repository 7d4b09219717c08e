"""``gait-tuner serve | plan | simulate | optimize | map | deploy | emulate | review``.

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

from tuner.errors import FileFormatError, TunerError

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


def _cmd_simulate(args: argparse.Namespace) -> int:
    from tuner.evaluation import evaluate

    gait = _gait_from_args(args)
    evaluation = evaluate(gait, robust=args.robust)
    result, verdict, robustness = evaluation.result, evaluation.verdict, evaluation.robustness
    if result is None or verdict is None:
        raise TunerError(evaluation.error or "the gait could not be simulated")
    report = evaluation.to_dict()
    if args.output is not None:
        gait.save(args.output, verdict=verdict.to_dict(), robustness=report.get("robustness"))
    if args.record is not None:
        from tuner.recording import Recording

        with Recording(args.record) as rec:
            rec.log_trial(result, robustness=report.get("robustness"))
    if args.json:
        json.dump(report, sys.stdout, indent=2)
        print()
    else:
        print(gait.summary())
        print(verdict.describe())
        if robustness is not None:
            print(robustness.describe())
        if args.output is not None:
            print(f"saved {args.output} with its verdict")
    return 0 if verdict.walked else 1


# --- optimize / map (issue 11: tuner.optimize, tuner.stability_map) -------------------------------


def _cmd_optimize(args: argparse.Namespace) -> int:
    from tuner.optimize import (
        SearchSpace,
        StudySpec,
        describe_trial,
        feasible_trials,
        optimize,
        save_best,
    )
    from tuner.recording import session_path

    if args.space is not None and args.free is not None:
        raise TunerError("give either --space FILE or --free NAMES, not both")
    space = (
        SearchSpace.load(args.space)
        if args.space is not None
        else SearchSpace.from_names([n.strip() for n in args.free.split(",") if n.strip()])
        if args.free is not None
        else SearchSpace.default()
    )
    name = args.study_name or f"gait-{args.objective}"
    spec = StudySpec(
        storage=args.storage,
        study_name=name,
        objective=args.objective,
        space=space,
        start=params_from_args(args),
        sampler=args.sampler,
        seed=args.seed,
    )
    record = None if args.no_record else args.record or session_path(args.sessions)
    study = optimize(
        spec,
        n_trials=args.trials,
        timeout=args.timeout,
        workers=args.workers,
        record=record,
        progress=sys.stderr.isatty(),
    )
    finished = [t for t in study.trials if t.state.is_finished()]
    best = feasible_trials(study)
    print(f"study {name!r} in {args.storage}: {len(finished)} trials, {len(best)} feasible")
    if record is not None:
        print(f"trials recorded to {record}" + (" (one file per worker)" if args.workers > 1 else ""))
    if not best:
        print("no trial met every constraint yet; run more trials (the study resumes)")
        return 1
    output = args.output or Path("gaits") / f"{name}.npz"
    gait, deployable = save_best(spec, best[0], output)
    print("best " + describe_trial(best[0]))
    print(gait.summary())
    print(
        "  "
        + ", ".join(
            f"{k} = {v:.4g}" if isinstance(v, float) else f"{k} = {v}" for k, v in best[0].params.items()
        )
    )
    print(f"saved {output} with its verdict: {deployable}")
    return 0


def _cmd_map(args: argparse.Namespace) -> int:
    from tuner.stability_map import save_png, sweep

    def limits(text: str | None) -> tuple[float, float] | None:
        if text is None:
            return None
        try:
            lo, hi = (float(v) for v in text.split(","))
        except ValueError:
            raise TunerError(f"axis limits {text!r}: give LOW,HIGH in SI units, e.g. 0.06,0.12") from None
        return lo, hi

    result = sweep(
        params_from_args(args),
        args.x,
        args.y,
        args.nx,
        args.ny,
        x_limits=limits(args.x_range),
        y_limits=limits(args.y_range),
        workers=args.workers,
    )
    save_png(result, args.output)
    if args.json:
        json.dump(result.to_dict(), sys.stdout, indent=1)
        print()
    else:
        print(f"saved {args.output}: {result.x} × {result.y}, {len(result.xs)} × {len(result.ys)} cells")
    return 0


def _add_search_commands(sub, param_flags: bool) -> None:
    p = sub.add_parser("optimize", help="search for the fastest robust gait with Optuna (resumable)")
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
    p.add_argument("--record", type=Path, help="record every evaluated trial to this .rrd file")
    p.add_argument("--no-record", action="store_true", help="do not record the trials")
    p.add_argument("-o", "--output", type=Path, help="save the best gait here (default gaits/<study>.npz)")
    p.set_defaults(func=_cmd_optimize)

    p = sub.add_parser("map", help="stability map: walked k of N over a grid of two parameters (PNG)")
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
    p.set_defaults(func=_cmd_map)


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
    )
    return 0


def _cmd_deploy(args: argparse.Namespace) -> int:
    from tuner.robot.deploy import default_log_path, deploy_cli

    log = None if args.no_log else args.log or default_log_path(args.gait)
    return deploy_cli(
        gait_path=args.gait, port=args.port, offsets=args.offsets, yes=args.yes, force=args.force, log=log
    )


def _cmd_emulate(args: argparse.Namespace) -> int:
    from tuner.robot.emulator import emulate_cli

    return emulate_cli(wire_time=args.wire_time, faults=args.fault)


def _cmd_review(args: argparse.Namespace) -> int:
    from tuner.recording import review

    return review(args.file, sessions_dir=args.sessions)


def _emulator_fault_help() -> str:
    from tuner.robot.emulator import FAULT_HELP

    return FAULT_HELP


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The CLI. Only ``plan`` and ``simulate`` get the GaitParams flags (and the scipy import they
    need), and only ``emulate`` the emulator's help, so each command imports just what it uses."""
    param_flags = command in ("plan", "simulate", "optimize", "map")
    parser = argparse.ArgumentParser(prog="gait-tuner", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command")

    p = sub.add_parser("serve", help="the browser tuner (default)")
    p.add_argument("--host", default="127.0.0.1", help="interface to bind (default 127.0.0.1)")
    p.add_argument("--port", type=tcp_port, default=8080)
    p.add_argument("--gaits", type=Path, default=Path("gaits"), help="folder of accepted gaits")
    p.add_argument("--sessions", type=Path, default=Path("sessions"), help="folder of session recordings")
    p.add_argument("--record", type=Path, default=None, help="record this session to this .rrd file")
    p.add_argument("--no-record", action="store_true", help="do not record the session")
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
    p.add_argument("--record", type=Path, help="record the trial to this .rrd file")
    p.add_argument(
        "-o", "--output", type=Path, help="save the gait with its simulated verdict (what deploy needs)"
    )
    p.set_defaults(func=_cmd_simulate)

    _add_search_commands(sub, param_flags)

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
