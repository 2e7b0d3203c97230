"""The user-facing text stays a manual: the CLI reference is what the parsers say, every option is explained,
commands stay small, the README stays short and free of work-log markers, no library file points at files a
user does not have."""

from __future__ import annotations

import argparse
import importlib.util
import re
from pathlib import Path

import pytest

from stplug.recipes.cli import COMMANDS, command_parser

ROOT = Path(__file__).resolve().parents[1]
MAX_OPTIONS = 15  # per command, --help not counted
README_LINES = 300
README_BYTES = 25_000
DATE = re.compile(r"\b20\d\d-\d\d-\d\d\b")
COMMIT = re.compile(r"\bcommit [0-9a-f]{7,40}\b|\b[0-9a-f]{7}\b(?=[),;])")
SESSION = re.compile(
    r"\b(first|second|third|fourth|fifth|sixth|seventh|eighth|ninth|tenth|\w+teenth|twenty-\w+)"
    r" session\b",
    re.IGNORECASE,
)


def _script():
    spec = importlib.util.spec_from_file_location("references", ROOT / "scripts" / "references.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)  # type: ignore[union-attr]
    return module


def test_the_cli_reference_is_what_the_parsers_say() -> None:
    reference = ROOT / "docs" / "reference" / "cli.md"
    assert reference.read_text() == _script().render_cli(), "run: python scripts/references.py"


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_option_has_help_and_a_command_has_at_most_fifteen(command: str) -> None:
    options = [a for a in command_parser(command)._actions if not isinstance(a, argparse._HelpAction)]
    assert len(options) <= MAX_OPTIONS, [a.option_strings for a in options]
    assert [a.option_strings for a in options if not (a.help or "").strip()] == []


def test_the_readme_is_short_and_holds_no_work_log() -> None:
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= README_LINES and len(text.encode()) <= README_BYTES
    assert DATE.findall(text) == [] and COMMIT.findall(text) == [] and SESSION.findall(text) == []
    assert "\npytest" in text  # the test command CI runs


def test_the_readme_example_is_the_example_file() -> None:
    example = (ROOT / "examples" / "own_planner.py").read_text()
    assert f"```python\n{example}```" in (ROOT / "README.md").read_text()


def test_no_library_file_points_outside_the_package() -> None:
    found = []
    for folder in ("stplug", "backbones", "adapters"):
        for path in (ROOT / folder).rglob("*.py"):
            text = path.read_text()
            if "../shared" in text or "DESIGN.md" in text:
                found.append(str(path.relative_to(ROOT)))
    assert found == []


def test_docs_links_resolve() -> None:
    broken = []
    for page in [ROOT / "README.md", *(ROOT / "docs").rglob("*.md")]:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", page.read_text()):
            if "://" in target or target.startswith("mailto:"):
                continue
            if not (page.parent / target).exists():
                broken.append(f"{page.relative_to(ROOT)} -> {target}")
    assert broken == []


def test_the_api_reference_is_what_the_code_says() -> None:
    reference = ROOT / "docs" / "reference" / "api.md"
    assert reference.read_text() == _script().render_api(), "run: python scripts/references.py"
