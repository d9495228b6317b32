"""Every `infuser ...` command line the README and the docs show parses with
today's parser, and its `--help` runs: a renamed flag or command fails here."""

import contextlib
import io
import re
import shlex
from pathlib import Path

import pytest

from infuser.cli import build_parser

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _commands() -> list[tuple[str, str]]:
    out = []
    for page in PAGES:
        blocks = re.findall(r"```[a-z]*\n(.*?)```", page.read_text(), re.S)
        for block in blocks:
            for line in block.replace("\\\n", " ").splitlines():
                line = line.split("  #")[0].strip().rstrip("&").strip()
                m = re.match(r"^(?:\.venv-lerobot/bin/)?infuser (.*)$", line)
                if m:
                    out.append((page.name, m.group(1)))
    return out


COMMANDS = _commands()


def test_the_pages_show_commands():
    pages = {p for p, _ in COMMANDS}
    assert {"README.md", "training.md", "paper.md", "datasets.md"} <= pages


@pytest.mark.parametrize(("page", "command"), COMMANDS)
def test_each_command_shown_parses_and_has_help(page, command):
    argv = shlex.split(command)
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            build_parser().parse_args(argv)
    except SystemExit:
        pytest.fail(f"{page}: `infuser {command}` does not parse: {err.getvalue()}")
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as done:
        build_parser().parse_args([*argv, "--help"])
    assert done.value.code == 0 and "usage: infuser" in out.getvalue()
