"""The package as a user installs it: sdist → wheel → a fresh venv, run from an unrelated folder.

The editable install of the Makefile finds the model and the web assets in the source tree, so it
cannot show that they ship. Here the sdist is built from a copy of the source, the wheel from the
unpacked sdist (so both must carry the package data), and the wheel is installed non-editable
into a new venv. Offline: the venv gets the dependencies by a ``.pth`` line naming the folders
they are installed in here (a ``.pth`` line adds a folder to ``sys.path`` but does not run the
``.pth`` files inside it, so the editable install of this checkout stays invisible); the test then
checks that ``tuner`` is imported from the venv's own site-packages.
"""

from __future__ import annotations

import importlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tarfile
import urllib.request
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE_DATA = [
    "tuner/models/darwin_op/scene.xml",
    "tuner/models/darwin_op/darwin_op.xml",
    "tuner/web_assets/help.toml",
    "tuner/web_assets/theme.toml",
    "tuner/web_assets/logo.svg",
]
DEPENDENCIES = ["numpy", "serial", "scipy", "mujoco", "rerun", "pyarrow", "tqdm", "viser", "trimesh"]
NOT_SOURCE = shutil.ignore_patterns(
    ".git", ".venv", "__pycache__", "*.egg-info", "build", "dist", ".*_cache", ".hypothesis", "sessions",
    "gaits", "deploy-logs", "*.rrd",
)  # fmt: skip

PIP = [sys.executable, "-m", "pip"]
OFFLINE = ["--no-deps", "--no-index", "-q"]

pytestmark = pytest.mark.slow


def _run(cmd: list[str], cwd: Path, timeout: float = 300, **kwargs) -> subprocess.CompletedProcess:
    done = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout, **kwargs)
    assert done.returncode == 0, f"{cmd}: {done.stderr[-2000:]}"
    return done


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A venv with the wheel built from the sdist installed in it; returns the venv folder."""
    work = tmp_path_factory.mktemp("wheel")
    source = work / "source"
    shutil.copytree(ROOT, source, ignore=NOT_SOURCE)
    build = "from setuptools import build_meta as b; print(b.build_sdist('dist'))"
    sdist = source / "dist" / _run([sys.executable, "-c", build], cwd=source).stdout.split()[-1]
    with tarfile.open(sdist) as tar:
        top = tar.getnames()[0].split("/")[0]
        names = {n.removeprefix(f"{top}/") for n in tar.getnames()}
        assert set(PACKAGE_DATA) | {"LICENSE", "constraints.txt", "tests/test_wheel.py"} <= names
        tar.extractall(work / "unpacked", filter="data")
    _run(
        [*PIP, "wheel", *OFFLINE, "--no-build-isolation", "-w", "wheels", f"unpacked/{top}"],
        cwd=work,
    )
    (wheel,) = (work / "wheels").glob("*.whl")
    with zipfile.ZipFile(wheel) as archive:
        assert set(PACKAGE_DATA) <= set(archive.namelist())
        assert any(n.endswith(".dist-info/licenses/LICENSE") for n in archive.namelist())

    venv = work / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], cwd=work)
    python = venv / "bin" / "python"
    purelib = _run([str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"], cwd=work)
    folders = {str(Path(importlib.import_module(m).__file__).parents[1]) for m in DEPENDENCIES}
    Path(purelib.stdout.strip(), "dependencies-of-the-test.pth").write_text("\n".join(sorted(folders)) + "\n")
    _run(
        [*PIP, "--python", str(python), "install", *OFFLINE, str(wheel)],
        cwd=work,
    )
    return venv


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    return {**env, "MUJOCO_GL": "egl"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_installed_package_is_the_wheel_not_this_checkout(installed: Path, tmp_path: Path) -> None:
    python = installed / "bin" / "python"
    where = _run([str(python), "-c", "import tuner; print(tuner.__file__)"], cwd=tmp_path, env=_env())
    assert Path(where.stdout.strip()).is_relative_to(installed), where.stdout
    version = _run([str(python), "-m", "tuner", "--version"], cwd=tmp_path, env=_env())
    assert version.stdout.startswith("gait-tuner ")


def test_simulate_from_an_unrelated_folder(installed: Path, tmp_path: Path) -> None:
    done = subprocess.run(
        [str(installed / "bin" / "gait-tuner"), "simulate", "--num-steps", "4"],
        cwd=tmp_path,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode in (0, 1) and "Traceback" not in done.stderr, done.stderr
    verdict = "WALKED" if done.returncode == 0 else "DID NOT WALK"
    assert f"\n{verdict}" in done.stdout, done.stdout


def test_serve_answers_the_page_and_ends_cleanly_on_sigterm(installed: Path, tmp_path: Path) -> None:
    port = _free_port()
    serve = subprocess.Popen(
        [str(installed / "bin" / "gait-tuner"), "serve", "--port", str(port), "--sessions", "s"],
        cwd=tmp_path,
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert serve.stdout is not None
        for line in serve.stdout:  # the page is up once the default gait is simulated (or EOF: it died)
            if "DARwIn-OP gait tuner: http://" in line:
                break
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=30) as page:
            assert page.status == 200 and b"<html" in page.read().lower()
        serve.send_signal(signal.SIGTERM)
        _out, err = serve.communicate(timeout=60)
    finally:
        if serve.poll() is None:
            serve.kill()
            serve.wait()
    assert serve.returncode == 0 and "Traceback" not in err, err
    assert [p.suffix for p in (tmp_path / "s").iterdir()] == [".rrd"]


def test_a_serve_that_cannot_start_says_why_and_leaves_no_session(installed: Path, tmp_path: Path) -> None:
    python = installed / "bin" / "python"
    assets = _run(
        [
            str(python),
            "-c",
            "import tuner, pathlib; print(pathlib.Path(tuner.__file__).parent / 'web_assets')",
        ],
        cwd=tmp_path,
        env=_env(),
    )
    help_file = Path(assets.stdout.strip()) / "help.toml"
    kept = help_file.read_bytes()
    help_file.unlink()
    try:
        done = subprocess.run(
            [str(installed / "bin" / "gait-tuner"), "serve", "--port", str(_free_port()), "--sessions", "s"],
            cwd=tmp_path,
            env=_env(),
            capture_output=True,
            text=True,
            timeout=120,
        )
    finally:
        help_file.write_bytes(kept)
    assert done.returncode == 2 and "help.toml missing" in done.stderr and "Traceback" not in done.stderr
    assert list(tmp_path.iterdir()) == []
