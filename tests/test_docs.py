"""The docs are a manual: no file speaks of the work sessions that wrote it, and every command the README quotes is
one the real command line accepts."""

import re
import shlex
import subprocess
from pathlib import Path

import pytest

from swarmnav.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
TEXT_SUFFIXES = (".py", ".md", ".sh", ".toml", ".json5", ".txt", ".cfg", ".yml", ".yaml")

# A work session: "session 6", "sessions 1-7", "this session", "the session's end", "in a later session"... A Zenoh
# or MAVProxy session, an onnxruntime InferenceSession, `open_session` or `self.session` are none of these.
WORK_SESSION = re.compile(
    r"\bsessions?\s+\d"
    r"|\b(?:this|last|next|previous|later|earlier|each|every|their|one|that|same|whole|first|second|work)\s+sessions?\b"
    r"|\bsessions?'s?\s+(?:end|long|runs?|default|machine)\b"
    r"|\bsessions'"
    r"|\b(?:in|per)-session\b|\bper session\b",
    re.IGNORECASE,
)
# Files whose owners have still to reword a line (named here so that the exception is visible, not silent).
PENDING: dict[str, str] = {}


def tracked_text_files() -> list[str]:
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    return [f for f in files if f.endswith(TEXT_SUFFIXES) and not f.startswith("tests/") and (ROOT / f).exists()]


@pytest.mark.parametrize(
    "allowed",
    ["a Zenoh session", "the MAVProxy session", "zenoh_session.py", "self.session.put(key)", "ort.InferenceSession(path)",
     "close the session and the link", "a session that has just opened may not have met its peers"],
)  # fmt: skip
def test_technical_sessions_are_not_work_sessions(allowed):
    assert not WORK_SESSION.search(allowed)


@pytest.mark.parametrize(
    "work",
    ["found in session 6", "the default of sessions 1-7", "this session's machine", "stopped at the session's end",
     "continued in a later session", "Continuing a run in a later session"],
)  # fmt: skip
def test_work_sessions_are_found(work):
    assert WORK_SESSION.search(work)


def test_no_file_outside_the_tests_speaks_of_work_sessions():
    found = []
    for name in tracked_text_files():
        if name in PENDING:
            continue
        for number, line in enumerate((ROOT / name).read_text(errors="replace").splitlines(), 1):
            if WORK_SESSION.search(line):
                found.append(f"{name}:{number}: {line.strip()[:120]}")
    assert not found, "work sessions are history, not documentation:\n" + "\n".join(found)


def readme_commands() -> list[str]:
    """Every `swarmnav ...` command of README.md: the lines of its code blocks and its inline code spans."""
    text = (ROOT / "README.md").read_text()
    commands = []
    for block in re.findall(r"```(?:bash|sh)?\n(.*?)```", text, flags=re.DOTALL):
        for line in block.splitlines():
            for part in line.split("&&"):
                part = part.split(" #", 1)[0].strip()
                if part.startswith("swarmnav "):
                    commands.append(part)
    prose = re.sub(r"```.*?```", "", text, flags=re.DOTALL)
    commands += [span for span in re.findall(r"`([^`\n]+)`", prose) if span.startswith("swarmnav ")]
    return commands


def test_the_readme_quotes_commands():
    assert len(readme_commands()) >= 20


@pytest.mark.parametrize("command", readme_commands())
def test_every_command_the_readme_quotes_parses(command):
    argv = shlex.split(command)[1:]
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:
        pytest.fail(f"`{command}` does not parse (exit {exc.code})")
    assert callable(args.func)
