"""Shared test fixtures.

``MUJOCO_GL`` must be set before anything imports mujoco (facts/libraries.md, gotcha 9).
Browser tests need Debian's Chromium: they skip with a reason on a developer machine without it,
and fail instead of skipping in CI (``CI=true``), where ``make test`` installs it.
"""

import os
import shutil
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest

_CHROMIUM_CANDIDATES = ("/usr/lib/chromium/chromium", "/usr/bin/chromium")


@pytest.fixture(scope="session")
def chromium_executable() -> str:
    """Path to a headless-capable Chromium; skip (or fail in CI) when there is none."""
    found = next((p for p in _CHROMIUM_CANDIDATES if Path(p).exists()), None) or shutil.which("chromium")
    problem = None
    if found is None:
        problem = "no Chromium found (apt-get install chromium; `make test` does it as root)"
    else:
        try:
            import playwright.sync_api  # noqa: F401
        except ImportError:
            problem = "playwright is not installed (pip install -e '.[test]')"
    if problem is not None:
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail(f"browser tests are mandatory in CI: {problem}")
        pytest.skip(problem)
    return found
