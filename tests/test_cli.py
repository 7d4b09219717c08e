"""The command line: the README's commands work, bad input is one clear line, deploy stays light."""

import contextlib
import dataclasses
import fcntl
import io
import json
import math
import os
import pty
import signal
import socket
import struct
import subprocess
import sys
import termios
import textwrap
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import tuner
from tuner.cli import main
from tuner.gait import Gait, GaitParams

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = {**os.environ, "PYTHONPATH": ROOT}
"""Subprocesses run in other folders import this checkout (PYTHONPATH=. would point elsewhere)."""
README = os.path.join(ROOT, "README.md")
NUMERIC = [f for f in dataclasses.fields(GaitParams) if f.metadata["range"] is not None]


def test_plan_prints_a_summary_and_saves_a_gait_that_loads(tmp_path, capsys):
    out = tmp_path / "walk.npz"
    assert main(["plan", "--stride", "0.06", "--num-steps", "4", "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "4 steps" in text and "reach margin" in text
    gait = Gait.load(out)
    assert gait.params.stride_length == 0.06 and gait.params.num_steps == 4


def test_params_file_and_flags_combine_flags_winning(tmp_path, capsys):
    toml = tmp_path / "p.toml"
    toml.write_text("stride_length = 0.05\nnum_steps = 6\n")
    out = tmp_path / "w.npz"
    assert main(["plan", "--params", str(toml), "--num-steps", "4", "-o", str(out)]) == 0
    gait = Gait.load(out)
    assert (gait.params.stride_length, gait.params.num_steps) == (0.05, 4)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["plan", "--stride", "0.5"], "stride_length=0.5 is not allowed"),
        (["plan", "--params", "missing.toml"], "cannot read parameters"),
        (["simulate", "not-a-gait.npz"], "not-a-gait.npz"),
        (
            ["simulate", "walk.npz", "--stride", "0.05", "--num-steps", "4"],
            "flags --stride-length, --num-steps would be ignored",
        ),
        (["plan", "-o", "no-such-folder/walk.npz"], "No such file or directory"),
        (["serve", "--host", "no-such-host.invalid"], "cannot serve on --host"),
        (["serve", "--port", "0", "--record", README], "--record names a .rrd file; got"),  # "File exists"
        (["serve", "--port", "0", "--gaits", README], "--gaits names a folder"),  # served, failed at Accept
    ],
)
def test_bad_input_is_one_clear_line_and_exit_code_2(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and "Traceback" not in err


@pytest.mark.parametrize("command", ["optimize", "serve"])
def test_record_and_no_record_conflict(command, capsys):
    """Both were accepted, --no-record silently winning."""
    assert main([command, "--record", "x.rrd", "--no-record"]) == 2
    assert "argument --no-record: not allowed with argument --record" in capsys.readouterr().err


def test_unknown_toml_key_names_the_known_ones(tmp_path, capsys):
    toml = tmp_path / "p.toml"
    toml.write_text("strde = 0.05\n")
    assert main(["plan", "--params", str(toml)]) == 2
    assert "unknown parameter" in capsys.readouterr().err


def test_simulate_json_reports_the_verdict_of_the_saved_gait(tmp_path, capsys):
    out = tmp_path / "walk.npz"
    assert main(["plan", "--num-steps", "4", "-o", str(out)]) == 0
    capsys.readouterr()
    code = main(["simulate", str(out), "--json"])
    report = json.loads(capsys.readouterr().out)
    assert code == (0 if report["verdict"]["walked"] else 1)
    assert report["verdict"]["steps_completed"] >= 1


def test_the_core_install_runs_deploy_and_emulate_and_names_the_extra_for_the_rest():
    """The robot's onboard PC has the core install (numpy + pyserial): every core module imports,
    deploy/emulate parse, and a command that needs an extra says which one instead of a traceback."""
    script = textwrap.dedent(
        """
        import pkgutil, sys
        class Block:
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in (
                    "scipy", "mujoco", "viser", "rerun", "pyarrow", "trimesh", "tqdm"
                ):
                    raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        sys.meta_path.insert(0, Block())
        import tuner.robot
        for module in pkgutil.iter_modules(tuner.robot.__path__, "tuner.robot."):
            __import__(module.name)
        import tuner.darwin, tuner.files, tuner.errors, tuner.quaternion
        from tuner.cli import build_parser, main
        build_parser("deploy").parse_args(["deploy", "walk.npz", "--port", "/dev/null", "--yes"])
        build_parser("emulate").parse_args(["emulate", "--fault", "drop:0.01"])
        import tuner.profile, tuner.gaitfile
        assert main(["deploy", "--help"]) == 0 and main(["emulate", "--help"]) == 0
        assert main(["plan"]) == 2 and main(["serve"]) == 2
        print("ok")
        """
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().endswith("ok")
    assert (
        "error: scipy is not installed; this command needs: pip install 'darwin-gait-tuner[sim]'"
        in done.stderr
    )
    assert "Traceback" not in done.stderr


def test_simulate_output_saves_the_verdict_that_deploy_reads(tmp_path, capsys):
    """The command-line path to a deployable gait: simulate -o writes verdict_json."""
    from tuner.robot.checks import GaitFrames

    out = tmp_path / "sim.npz"
    code = main(["simulate", "--num-steps", "4", "--json", "-o", str(out)])
    report = json.loads(capsys.readouterr().out)
    frames = GaitFrames.read(out)
    assert frames.verdict == report["verdict"]
    assert code == (0 if frames.verdict["walked"] else 1)
    assert Gait.load(out).params.num_steps == 4


def test_thesis_flag_starts_from_the_thesis_best_trial_and_flags_still_win(tmp_path):
    out = tmp_path / "thesis.npz"
    assert main(["plan", "--thesis", "--num-steps", "4", "-o", str(out)]) == 0
    params = Gait.load(out).params
    assert params.stride_length == 0.104 and params.step_period == 0.536 and params.timing == "zmp"
    assert params.num_steps == 4


def test_version_and_python_dash_m_and_help_without_markup(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"gait-tuner {tuner.__version__}"
    done = subprocess.run(
        [sys.executable, "-m", "tuner", "--help"],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
        env=ENV,
    )
    assert "gait-tuner serve | plan" in done.stdout and "``" not in done.stdout


def test_a_gait_piped_from_plan_into_simulate(tmp_path):
    """plan -o - writes the .npz to stdout (the summary goes to stderr); simulate - reads it."""
    planned = subprocess.run(
        [sys.executable, "-m", "tuner", "plan", "--num-steps", "4", "-o", "-"],
        capture_output=True,
        timeout=120,
        cwd=tmp_path,
        env=ENV,
    )
    assert planned.returncode == 0 and planned.stdout.startswith(b"PK\x03\x04"), planned.stderr
    assert b"4 steps" in planned.stderr and not (tmp_path / "-").exists()
    simulated = subprocess.run(
        [sys.executable, "-m", "tuner", "simulate", "-", "--json"],
        input=planned.stdout,
        capture_output=True,
        timeout=300,
        cwd=tmp_path,
        env=ENV,
    )
    report = json.loads(simulated.stdout)
    assert simulated.returncode == (0 if report["verdict"]["walked"] else 1), simulated.stderr
    assert report["gait"]["steps"] == 4
    junk = subprocess.run(
        [sys.executable, "-m", "tuner", "simulate", "-"],
        input=b"no gait",
        capture_output=True,
        timeout=120,
        env=ENV,
    )
    assert junk.returncode == 2 and junk.stderr.decode().startswith("error: stdin is not a gait file")


def test_params_from_stdin_and_save_params_round_trip(tmp_path, capsys, monkeypatch):
    saved = tmp_path / "p.toml"
    assert main(["plan", "--stride", "0.07", "--thesis", "--save-params", str(saved), "-q"]) == 0
    assert capsys.readouterr().err == ""  # -q: not even "saved p.toml"
    params = GaitParams.from_toml(saved.read_bytes())
    assert params == dataclasses.replace(GaitParams.thesis_best_trial(), stride_length=0.07)
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(saved.read_bytes())))
    assert main(["plan", "--params", "-", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["gait"]["params"] == params.to_dict()


@pytest.mark.parametrize(
    "argv",
    [
        ["deploy", "-", "--port", "/dev/null"],  # "- is not a gait file", or a file named '-'
        ["deploy", "walk.npz", "--port", "/dev/null", "--log", "-"],  # a journal '-.journal'
        ["identify", "excite", "--port", "/dev/null", "-o", "-"],
        ["review", "-"],
    ],
)
def test_dash_is_refused_where_a_file_must_be_named(argv, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    assert "'-' (stdin/stdout) is not taken here: name a file" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_identify_fit_reads_stdin_and_checks_its_output_before_the_fit(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(b"not a log")))
    assert main(["identify", "fit", "-", "-o", str(tmp_path / "p.toml")]) == 2
    assert capsys.readouterr().err.startswith("error: stdin is not a deployment log")  # was '-'
    monkeypatch.setattr("tuner.robot.log.DeployLog.load", lambda _path: pytest.fail("read the run"))
    assert main(["identify", "fit", "run.npz", "-o", str(tmp_path)]) == 2  # refused after the fit
    assert "Is a directory" in capsys.readouterr().err


@pytest.mark.parametrize("talk", [["-q"], ["-vv"], ["--verbose", "-v"]])
def test_verbosity_before_the_command_is_the_commands(talk, capsys):
    """``gait-tuner -q plan`` was "unrecognized arguments: plan" (read as serve's -q)."""
    assert main([*talk, "plan", "--num-steps", "4", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["gait"]["steps"] == 4


def test_the_commands_verbosity_moves_before_are_the_parsers():
    """cli._COMMANDS (what ``-v``/``-q`` may precede) is every command the parser has."""
    import argparse

    from tuner import cli

    sub = next(a for a in cli.build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    assert set(cli._COMMANDS) == set(sub.choices)


def test_two_outputs_on_stdout_are_refused(capsys):
    assert main(["plan", "-o", "-", "--save-params", "-"]) == 2
    assert "would all write to stdout" in capsys.readouterr().err


@pytest.mark.parametrize("value", ["-inf", "-1e400", "-nan", "-0.5"])
def test_a_negative_value_after_a_flag_is_a_value_then_range_checked(value, capsys):
    assert main(["plan", "--stride", value]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: stride_length=") and "is not allowed" in err


def test_a_negative_value_in_range_is_accepted(capsys):
    assert main(["plan", "--stride", "-0.05", "--num-steps", "4", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["gait"]["params"]["stride_length"] == -0.05


HUGE = "1" + "0" * 400


@pytest.mark.parametrize("flag", [f"--{f.name.replace('_', '-')}" for f in NUMERIC])
@pytest.mark.parametrize("sign", ["", "-"])
def test_huge_integers_on_every_numeric_flag_are_one_line(flag, sign, capsys):
    assert main(["plan", flag, sign + HUGE]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") <= 2 and "Traceback" not in err and "not allowed" in err, err
    assert HUGE not in err  # the number is named by its size, not printed whole


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"\x89PNG\r\n\x1a\n\x00\x00", "not UTF-8 text"),
        ("stride_length = 0.05  # caf\xe9".encode("latin-1"), "not UTF-8 text"),
        (b"a = " + b"[" * 5000 + b"]" * 5000, "nested too deeply"),
        (b"num_steps = " + b"1" * 5000, "more than 4300 digits"),
        (b"num_steps = " + HUGE.encode(), "num_steps=<an integer of ~401 digits> is not allowed"),
        (b"zmp_offset = -" + HUGE.encode(), "zmp_offset=-<an integer of ~401 digits> is not allowed"),
        (b"[stride_length]\nx = 1", "stride_length={'x': 1} is not allowed"),
    ],
    ids=["binary", "latin-1", "deep", "4300-digits", "huge-int", "huge-negative", "table"],
)
def test_bad_toml_files_are_one_line(tmp_path, capsys, content, message):
    toml = tmp_path / "p.toml"
    toml.write_bytes(content)
    assert main(["plan", "--params", str(toml)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and err.count("\n") == 1, err


def test_a_toml_file_with_a_byte_order_mark_is_read(tmp_path):
    toml = tmp_path / "p.toml"
    toml.write_bytes("num_steps = 4\n".encode("utf-8-sig"))
    out = tmp_path / "w.npz"
    assert main(["plan", "--params", str(toml), "-o", str(out)]) == 0
    assert Gait.load(out).params.num_steps == 4


def test_an_output_error_names_the_users_path_not_the_temporary(capsys):
    assert main(["plan", "-o", "no-such-folder/walk.npz"]) == 2
    err = capsys.readouterr().err
    assert err == "error: no-such-folder/walk.npz: No such file or directory\n"


def test_sigterm_ends_a_command_quietly(tmp_path):
    run = subprocess.Popen(
        [sys.executable, "-m", "tuner", "simulate", "--num-steps", "1000"],  # still simulating at 3 s
        cwd=tmp_path,
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    time.sleep(3.0)
    run.send_signal(signal.SIGTERM)
    _out, err = run.communicate(timeout=60)
    # 143: unwound like Ctrl-C; -15: ended by the signal's default action inside an import
    assert run.returncode in (143, -signal.SIGTERM) and "Traceback" not in err, err


@pytest.mark.slow
def test_robust_progress_draws_only_on_a_terminal(tmp_path):
    """tqdm redraws with \r on a terminal; a pipe (here stdout) never gets a \r."""
    leader, follower = pty.openpty()
    fcntl.ioctl(follower, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))  # a 100-column terminal
    run = subprocess.Popen(
        [sys.executable, "-m", "tuner", "simulate", "--num-steps", "4", "--robust"],
        cwd=tmp_path,
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=follower,
    )
    os.close(follower)
    drawn = b""
    with contextlib.suppress(OSError):  # EIO once the child has closed the terminal
        while chunk := os.read(leader, 4096):
            drawn += chunk
    out, _ = run.communicate(timeout=300)
    os.close(leader)
    assert run.returncode in (0, 1), drawn.decode(errors="replace")
    assert b"perturbation set" in drawn and b"\r" in drawn
    assert b"\r" not in out and b"perturbation set" not in out and b"robust" in out.lower()


NUMBERS = st.one_of(
    st.sampled_from(
        ["inf", "-inf", "nan", "-nan", "1e400", "-1e400", HUGE, "-" + HUGE, "0x10", "", " ", "1_0"]
    ),
    st.integers(-(10**30), 10**30).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.text(max_size=12),
)
TOML_VALUES = st.recursive(
    st.one_of(
        st.integers(-(10**400), 10**400).map(str),
        st.floats().map(lambda x: repr(x) if math.isfinite(x) else ("inf" if x > 0 else "-inf")),
        st.sampled_from(['"zmp"', '"fixed"', "true", "nan", "1979-05-27", '"\\u00e9"', "-0.0"]),
    ),
    lambda inner: st.lists(inner, max_size=3).map(lambda xs: f"[{', '.join(xs)}]"),
    max_leaves=6,
)
PARAM_NAMES = [f.name for f in dataclasses.fields(GaitParams)]


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    flags=st.lists(st.tuples(st.sampled_from(PARAM_NAMES), NUMBERS), max_size=4),
    toml=st.one_of(
        st.none(),
        st.binary(max_size=64),
        st.lists(st.tuples(st.sampled_from([*PARAM_NAMES, "strde"]), TOML_VALUES), max_size=4).map(
            lambda kv: "\n".join(f"{k} = {v}" for k, v in kv).encode()
        ),
    ),
    bom=st.booleans(),
)
def test_fuzzed_flags_and_toml_files_exit_0_1_or_2_without_a_traceback(tmp_path, capsys, flags, toml, bom):
    argv = ["plan", "--num-steps", "2"]  # first, so that a fuzzed --num-steps wins
    for name, value in flags:
        argv += [f"--{name.replace('_', '-')}", value]
    if toml is not None:
        path = tmp_path / "fuzz.toml"
        path.write_bytes(b"\xef\xbb\xbf" * bom + toml)
        argv += ["--params", str(path)]
    code = main(argv)
    err = capsys.readouterr().err
    assert code in (0, 1, 2), (argv, err)
    assert "Traceback" not in err and (code == 0 or "error" in err), (argv, err)


def test_review_json_names_the_recording_and_keeps_stdout_for_the_json(tmp_path, capsys, monkeypatch):
    from tuner.recording import Recording

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with Recording(tmp_path / "s" / "one.rrd"):
        pass
    assert main(["review", "--sessions", str(tmp_path / "s"), "--json"]) == 0
    captured = capsys.readouterr()
    report = json.loads(captured.out)
    assert report["recording"] == str(tmp_path / "s" / "one.rrd") and report["bytes"] > 0
    assert "no display here" in captured.err


def test_serve_refuses_a_port_in_use_before_starting_anything(tmp_path, capsys):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        assert main(["serve", "--port", str(port), "--sessions", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err
    assert err == f"error: cannot serve on port {port} of 127.0.0.1: it is in use (another gait-tuner?); " + (
        "choose another with --port\n"
    )
    assert not (tmp_path / "s").exists()
