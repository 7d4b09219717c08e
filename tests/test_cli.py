"""The command line: the README's commands work, bad input is one clear line, deploy stays light."""

import json
import subprocess
import sys
import textwrap

import pytest

from tuner.cli import main
from tuner.gait import Gait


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
        (["simulate", "walk.npz", "--stride", "0.05"], "would be ignored"),
        (["plan", "-o", "no-such-folder/walk.npz"], "No such file or directory"),
        (["serve", "--host", "no-such-host.invalid"], "cannot serve on --host"),
    ],
)
def test_bad_input_is_one_clear_line_and_exit_code_2(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and "Traceback" not in err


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


def test_deploy_and_emulate_parse_without_the_simulation_stack():
    """The robot's onboard PC has numpy + pyserial only: the CLI must not import the rest there."""
    script = textwrap.dedent(
        """
        import sys
        class Block:
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in ("scipy", "mujoco", "viser", "rerun"):
                    raise ImportError(f"{name} is not on the robot")
        sys.meta_path.insert(0, Block())
        from tuner.cli import build_parser
        build_parser("deploy").parse_args(["deploy", "walk.npz", "--port", "/dev/null", "--yes"])
        build_parser("emulate").parse_args(["emulate", "--fault", "drop:0.01"])
        import tuner.robot.stream, tuner.robot.emulator
        print("ok")
        """
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "ok"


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
