"""Repository-level checks: entry points, lint, and the set-up."""

from __future__ import annotations

import os
import shutil
import subprocess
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
