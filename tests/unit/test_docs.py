"""The README, docs/ and bench/README.md stand alone in a user's clone (issue 14 item 7).

A clone has no ``../shared``: no page may mention it. Every relative Markdown link must
name a file of the repository (and, with ``#anchor``, a heading of that file, slugged as
GitHub does), and every repository path quoted in backticks (``src/...``, ``tests/...``,
``bench/...``, ``docs/...``, ``ros_ws/...``) must exist, unless it is a git-ignored
build product such as ``ros_ws/.venv``. So must every package-relative file
(``sftb_sim/plant.py``), message type (``sftb_msgs/PIGains``) and dotted name
(``sftb_controller.analysis.margins.loop_margins``: the module, and the name in its source): a page
that names what a refactoring moved fails here. Pure: reads files only.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PAGES = sorted([ROOT / "README.md", ROOT / "bench" / "README.md", *(ROOT / "docs").glob("*.md")])
_LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
_QUOTED_PATH = re.compile(r"`((?:src|tests|bench|docs|ros_ws)/[^`\s]*)`")
_PACKAGE_FILE = re.compile(r"`(sftb_(?:sim|controller|optimizer)/[^`\s]*\.\w+)`")
_MESSAGE_TYPE = re.compile(r"`sftb_msgs/(\w+)`")
_DOTTED = re.compile(r"`(sftb_(?:sim|controller|optimizer)(?:\.\w+)+)")
_HEADING = re.compile(r"^#{1,6}\s+(.*?)\s*#*\s*$")
_FENCE = re.compile(r"^\s*(```|~~~)")


def github_slug(heading: str) -> str:
    """The anchor GitHub gives a Markdown heading: lower case, punctuation dropped (except
    ``-`` and ``_``), spaces to ``-``."""
    text = heading.strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    """Every heading anchor of a Markdown page (duplicates get ``-1``, ``-2``... as on
    GitHub); headings inside fenced code blocks do not count."""
    seen: dict[str, int] = {}
    found: set[str] = set()
    fenced = False
    for line in page.read_text(encoding="utf-8").splitlines():
        if _FENCE.match(line):
            fenced = not fenced
            continue
        match = None if fenced else _HEADING.match(line)
        if match:
            slug = github_slug(match[1])
            count = seen.get(slug, 0)
            seen[slug] = count + 1
            found.add(slug if count == 0 else f"{slug}-{count}")
    return found


def _git_ignored(path: str) -> bool:
    if shutil.which("git") is None:
        return False
    done = subprocess.run(
        ["git", "-C", str(ROOT), "check-ignore", "-q", "--no-index", path],
        capture_output=True,
        check=False,
    )
    return done.returncode == 0


def test_the_pages_exist():
    names = {str(p.relative_to(ROOT)) for p in PAGES}
    assert {"README.md", "bench/README.md", "docs/design.md", "docs/model.md"} <= names
    assert "docs/thesis-numbers.md" in names


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_page_mentions_the_shared_folder(page):
    lines = [
        f"{number}: {line.strip()}"
        for number, line in enumerate(page.read_text(encoding="utf-8").splitlines(), 1)
        if "../shared" in line
    ]
    assert not lines, f"{page.relative_to(ROOT)} mentions ../shared (not in a clone): {lines}"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_names_a_file_and_heading_of_the_repository(page):
    broken = []
    for target in _LINK.findall(page.read_text(encoding="utf-8")):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # https:, mailto:, ...
            continue
        path, _, anchor = target.partition("#")
        resolved = (page.parent / path).resolve() if path else page
        if ROOT not in (resolved, *resolved.parents):
            broken.append(f"{target}: outside the repository")
        elif not resolved.exists():
            broken.append(f"{target}: no such file")
        elif anchor and resolved.suffix == ".md" and anchor not in anchors(resolved):
            broken.append(f"{target}: no heading #{anchor} in {resolved.relative_to(ROOT)}")
    assert not broken, f"{page.relative_to(ROOT)}: broken links: {broken}"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_quoted_repository_path_exists(page):
    missing = []
    for quoted in _QUOTED_PATH.findall(page.read_text(encoding="utf-8")):
        if any(c in quoted for c in "*<>{}|"):  # a pattern, not a path
            continue
        if not (ROOT / quoted).exists() and not _git_ignored(quoted):
            missing.append(quoted)
    assert not missing, f"{page.relative_to(ROOT)} names paths that do not exist: {missing}"


def test_the_slug_rule_on_headings_this_repository_links_to():
    assert github_slug("Lockstep speed (`bench_live.py`)") == "lockstep-speed-bench_livepy"
    assert github_slug("The sensitivity tables (Tables 3 and 8)") == (
        "the-sensitivity-tables-tables-3-and-8"
    )
    assert github_slug("Faults: what the system guarantees") == "faults-what-the-system-guarantees"


def dotted_name_problem(dotted: str) -> str:
    """Why ``dotted`` (``package.module[.name]``) names nothing in ``src/``, or ""."""
    parts = dotted.split(".")
    path = ROOT / "src" / parts[0] / parts[0]
    i = 1
    while i < len(parts) and (path / parts[i]).is_dir():
        path, i = path / parts[i], i + 1
    if i < len(parts) and (path / f"{parts[i]}.py").is_file():
        module, i = path / f"{parts[i]}.py", i + 1
    else:
        module = path / "__init__.py"
    if not module.is_file():
        return f"{dotted}: no module {module.relative_to(ROOT)}"
    if i < len(parts) and not re.search(rf"\b{re.escape(parts[i])}\b", module.read_text()):
        return f"{dotted}: no {parts[i]} in {module.relative_to(ROOT)}"
    return ""


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_quoted_module_file_and_message_type_exists(page):
    text = page.read_text(encoding="utf-8")
    problems = [
        f"{quoted}: no such file"
        for quoted in _PACKAGE_FILE.findall(text)
        if not (ROOT / "src" / quoted.split("/")[0] / quoted).exists()
    ]
    interfaces = ROOT / "src" / "sftb_msgs"
    problems += [
        f"sftb_msgs/{name}: no such message, service or action"
        for name in _MESSAGE_TYPE.findall(text)
        if not any(
            (interfaces / kind / f"{name}.{kind}").is_file() for kind in ("msg", "srv", "action")
        )
    ]
    problems += [p for p in map(dotted_name_problem, _DOTTED.findall(text)) if p]
    assert not problems, f"{page.relative_to(ROOT)} names what does not exist: {problems}"


def test_a_stale_name_is_caught():
    assert dotted_name_problem("sftb_controller.analysis.margins.loop_margins") == ""
    assert dotted_name_problem("sftb_sim.bridge.codec") == ""
    assert "no no_such_module in" in dotted_name_problem("sftb_optimizer.no_such_module.f")
    assert "no no_such_function" in dotted_name_problem("sftb_sim.plant.no_such_function")
