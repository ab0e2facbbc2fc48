"""Every `datagen`, `yolopose` and `yolopose-study-*` command line in README.md and docs/ parses with the real parsers.

Code blocks and inline code are read; a command is cut at `&&`, `;`, `|` and `#`. A full line (no placeholder in
capitals, no `[optional]` synopsis) goes through the tool's own argparse parser as a user would type it; a synopsis
or an inline mention is checked for its subcommand and every `--flag`. Shell arithmetic and variables stand for 0.
"""

import argparse
import contextlib
import io
import re
import shlex
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from datagen.cli import build_parser as datagen_parser
from pipelines.studies import STUDIES
from pipelines.study import _parser as study_parser
from yolopose.cli import _parser as yolopose_parser

ROOT = Path(__file__).resolve().parents[1]
# Dated experiment reports record the commands of their day; everything else describes the project as it is.
DOCUMENTS = [ROOT / "README.md", *sorted(p for p in (ROOT / "docs").rglob("*.md") if "experiments" not in p.parts)]
PARSERS: dict[str, Callable[[], argparse.ArgumentParser]] = {
    "datagen": datagen_parser,
    "yolopose": yolopose_parser,
    **{
        f"yolopose-study-{name.replace('_', '-')}": (lambda s=study: study_parser(s)) for name, study in STUDIES.items()
    },
}
MODULES = {"yolopose.cli": "yolopose", "datagen.cli": "datagen"}  # python -m / torchrun -m
SEPARATORS = {"&&", "||", ";", "|", "&"}


def _code(text: str) -> Iterator[tuple[str, bool]]:
    """(text, is a code-block line) for every code-block line (continuations joined) and every inline code span."""
    in_block, pending = False, ""
    for line in text.splitlines():
        if line.lstrip().startswith("```"):
            in_block = not in_block
            continue
        if in_block:
            pending += line.rstrip()
            if pending.endswith("\\"):
                pending = pending[:-1] + " "
                continue
            yield pending.strip().removeprefix("$ "), True
            pending = ""
        else:
            yield from ((span, False) for span in re.findall(r"`([^`\n]+)`", line))


def _commands(text: str) -> Iterator[tuple[str, list[str]]]:
    """(tool, arguments) of each command of a line."""
    text = re.sub(r"\$\(\([^)]*\)\)|\$\{\w+\}|\$\w+", "0", text)  # shell arithmetic and variables
    lexer = shlex.shlex(text, posix=True, punctuation_chars="&;|")
    lexer.whitespace_split, lexer.commenters = True, "#"
    try:
        tokens = list(lexer)
    except ValueError:  # an unbalanced quote in prose
        return
    command: list[str] = []
    for token in [*tokens, ";"]:
        if token not in SEPARATORS:
            command.append(token)
            continue
        for start, word in enumerate(command):
            if word in PARSERS:
                yield word, command[start + 1 :]
                break
            if word == "-m" and start + 1 < len(command) and command[start + 1] in MODULES:
                yield MODULES[command[start + 1]], command[start + 2 :]
                break
        command = []


def _is_synopsis(args: list[str]) -> bool:
    """A usage synopsis or a mention with placeholders (CKPT, DIR, ...), not a line to run as it stands."""
    return any("[" in a or "]" in a or a == "..." or re.fullmatch(r"[A-Z][A-Z0-9_.]*[A-Z0-9]", a) for a in args)


def _problem(tool: str, args: list[str], full: bool) -> str | None:
    """Why the command does not parse, or None."""
    parser = PARSERS[tool]()
    if full and not _is_synopsis(args):
        errors = io.StringIO()
        with contextlib.redirect_stderr(errors), contextlib.redirect_stdout(io.StringIO()):
            try:
                parse = parser.parse_intermixed_args if tool.startswith("yolopose-study-") else parser.parse_args
                parse(args)
            except SystemExit as exit_:
                return errors.getvalue().strip() or f"exit {exit_.code}"
        return None
    words = [a.replace("[", "").replace("]", "") for a in args]
    words = [w for w in words if w and w != "..."]
    if not words:
        return None
    commands = next(a for a in parser._actions if a.dest == "command")  # subparsers, or a study's choices
    target = parser
    if not words[0].startswith("-"):
        if words[0] not in commands.choices:
            return f"{tool} has no command {words[0]!r}"
        if isinstance(commands, argparse._SubParsersAction):
            target = commands.choices[words[0]]
    for word in words:
        flag = word.split("=", 1)[0]
        if flag.startswith("--") and flag not in target._option_string_actions:
            return f"{tool} {words[0]} has no option {flag}"
    return None


def _all_commands() -> list[tuple[str, str, list[str], bool]]:
    found = []
    for document in DOCUMENTS:
        for text, in_block in _code(document.read_text(encoding="utf-8")):
            for tool, args in _commands(text):
                found.append((document.relative_to(ROOT).as_posix(), tool, args, in_block))
    return found


COMMANDS = _all_commands()


def test_the_docs_hold_commands_of_every_tool():
    tools = {tool for _, tool, _, _ in COMMANDS}
    assert {"datagen", "yolopose"} <= tools and any(t.startswith("yolopose-study-") for t in tools)
    assert len(COMMANDS) > 50


@pytest.mark.parametrize(("document", "tool", "args", "in_block"), COMMANDS, ids=lambda v: "")
def test_every_command_line_parses(document, tool, args, in_block):
    problem = _problem(tool, args, in_block)
    assert problem is None, f"{document}: `{tool} {shlex.join(args)}`: {problem}"


def test_a_wrong_flag_or_command_is_caught():
    assert "has no option --sequencs" in _problem("datagen", ["generate", "OUT", "--sequencs", "3"], full=False)
    assert "has no command 'bop'" in _problem("datagen", ["bop", "import"], full=False)
    assert "unrecognized arguments: --epochs" in _problem("yolopose", ["train", "cpu", "--epochs", "3"], full=True)
    assert _problem("yolopose-study-datasize", ["run", "smoke", "--out", "runs/x"], full=True) is None
