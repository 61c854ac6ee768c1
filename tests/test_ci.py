"""CI: the README's test command is what .ci/run runs; lint (ruff with docstring rules) passes."""

import re
import subprocess
import sys
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _joined(lines: list[str]) -> str:
    """Shell lines with backslash continuations joined into one command, whitespace collapsed."""
    return re.sub(r"\s+", " ", " ".join(line.rstrip().removesuffix("\\") for line in lines)).strip()


def _ci_command() -> str:
    lines = (REPO / ".ci" / "run").read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("python3 -m venv"))
    return _joined(lines[start:])


def _readme_command() -> str:
    lines = (REPO / "README.md").read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("# 2. install and run the tests")) + 1
    end = next(i for i in range(start, len(lines)) if lines[i].startswith("```"))
    return _joined(lines[start:end])


def test_ci__readme_test_command_is_the_ci_command():
    assert _readme_command() == _ci_command()


def test_ci__lint_then_fast_tier_then_slow_tier_stopping_at_the_first_failure():
    steps = [s.strip() for s in _ci_command().split("&&")]
    assert steps[1].startswith(".venv/bin/pip install") and "test" in steps[1]  # ruff comes from the test extra
    assert steps[2:] == [".venv/bin/ruff check .",
                         '.venv/bin/python -m pytest -q -p no:cacheprovider -m "not slow"',
                         ".venv/bin/python -m pytest -q -p no:cacheprovider -m slow"]
    assert "set -euo pipefail" in (REPO / ".ci" / "run").read_text()


def test_ci__slow_marker_is_registered_and_markers_are_strict():
    opts = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]
    assert any(m.startswith("slow:") for m in opts["markers"])
    assert "--strict-markers" in opts["addopts"].split()


def test_lint__ruff_is_pinned_in_the_test_extra_and_checks_google_docstrings():
    project = tomllib.loads((REPO / "pyproject.toml").read_text())
    assert any(re.fullmatch(r"ruff==[\d.]+", r) for r in project["project"]["optional-dependencies"]["test"])
    lint = project["tool"]["ruff"]["lint"]
    assert {"D", "E", "F", "W", "I"} <= set(lint["select"])
    assert lint["pydocstyle"]["convention"] == "google"
    assert project["tool"]["ruff"]["line-length"] == 120


def test_lint__ruff_check_passes_on_the_tree():
    out = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", "."], cwd=REPO,
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-1000:]
