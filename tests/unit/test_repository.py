"""Repository-level checks: entry points, lint, and the set-up."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from configparser import ConfigParser

import pytest
from conftest import PACKAGES, ROOT, console_scripts


def test_packages_declare_their_dependencies():
    import xml.etree.ElementTree as ET

    def deps(pkg):
        root = ET.parse(ROOT / "src" / pkg / "package.xml").getroot()
        assert root.get("format") == "3"
        return {e.text for e in root if e.tag.endswith("depend")}

    assert {"sftb_msgs", "sftb_sim", "sftb_controller"} <= deps("sftb_optimizer")
    assert "sftb_msgs" in deps("sftb_sim") and "sftb_msgs" in deps("sftb_controller")
    for pkg in PACKAGES:
        assert (ROOT / "src" / pkg / "resource" / pkg).exists()
        cfg = ConfigParser()
        cfg.read(ROOT / "src" / pkg / "setup.cfg")
        assert cfg.get("install", "install_scripts") == "$base/bin"


@pytest.mark.parametrize("script", list(console_scripts()))
def test_entry_point_help(script):
    path = shutil.which(script)
    assert path, f"{script} is not on PATH (bootstrap builds it)"
    out = subprocess.run([path, "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "usage:" in out.stdout.lower()


def test_lint_and_format():
    for cmd in (["ruff", "check", "."], ["ruff", "format", "--check", "."]):
        out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stdout + out.stderr


def test_bootstrap_again_is_quick_and_leaves_nothing_git_sees():
    """A second set-up with nothing changed only checks its stamps.

    The first set-up, from nothing on a fresh clone, is what CI runs before this suite
    (``.ci/run`` -> ``ros_ws/run test`` on a clean clone); repeating it here took 4 minutes.
    """
    env = {k: v for k, v in os.environ.items() if not k.startswith(("AMENT", "CMAKE_PREFIX"))}
    env["PYTHONPATH"] = ""
    env["PATH"] = os.pathsep.join(
        p for p in env["PATH"].split(os.pathsep) if not p.startswith(str(ROOT))
    )
    env.pop("VIRTUAL_ENV", None)

    def git_status() -> str:
        return subprocess.run(
            ["git", "status", "--porcelain"], cwd=ROOT, capture_output=True, text=True, check=True
        ).stdout

    if not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    before = git_status()
    t0 = time.monotonic()
    again = subprocess.run(
        ["bash", "ros_ws/bootstrap.sh"], cwd=ROOT, env=env, capture_output=True, text=True,
        timeout=600,
    )  # fmt: skip
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    assert time.monotonic() - t0 < 10, "a second bootstrap with nothing changed must be quick"
    assert git_status() == before, "bootstrap left files git sees"


HUNG_TESTS = """
import time
import pytest

@pytest.fixture
def process_of_the_test(tmp_path_factory):
    yield
    (tmp_path_factory.getbasetemp() / "torn_down").write_text("yes")

def test_hangs_in_python(process_of_the_test):
    time.sleep(120)

def test_after_the_hung_one():
    pass
"""

STUCK_TEST = """
import signal, time

def test_hangs_where_the_alarm_cannot_reach():
    signal.pthread_sigmask(signal.SIG_BLOCK, [signal.SIGALRM])
    time.sleep(120)
"""


def test_a_hung_test_fails_naming_itself_and_the_run_goes_on(tmp_path):
    """The suite's own timeouts (pyproject.toml), shortened here: a test stuck in Python
    fails with its stack after ``timeout``, its fixtures are torn down (where the tests end
    their processes) and the next test runs; one whose alarm cannot get through ends the run
    ``faulthandler_timeout`` later with every thread's stack, instead of hanging CI."""
    base = tmp_path / "base"

    def pytest_run(source: str) -> tuple[subprocess.CompletedProcess, float]:
        test = tmp_path / "test_hung.py"
        test.write_text(source)
        t0 = time.monotonic()
        out = subprocess.run(
            [sys.executable, "-m", "pytest", "-c", str(ROOT / "pyproject.toml"),
             "--rootdir", str(tmp_path), "-p", "no:cacheprovider", "-o", "timeout=2",
             "-o", "faulthandler_timeout=4", "--basetemp", str(base), str(test)],
            capture_output=True, text=True, timeout=90,
        )  # fmt: skip
        return out, time.monotonic() - t0

    out, took = pytest_run(HUNG_TESTS)
    assert out.returncode == 1, out.stdout[-3000:]
    assert "1 failed, 1 passed" in out.stdout, out.stdout[-3000:]
    assert "Timeout" in out.stdout and "test_hangs_in_python" in out.stdout
    assert (base / "torn_down").read_text() == "yes"
    assert took < 60

    out, took = pytest_run(STUCK_TEST)
    assert out.returncode != 0
    assert "Timeout (0:00:04)!" in out.stderr, out.stderr[-3000:]
    assert "test_hangs_where_the_alarm_cannot_reach" in out.stderr
    assert took < 60
