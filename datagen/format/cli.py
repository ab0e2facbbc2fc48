"""The command-line scaffold of every tool (`datagen`, `yolopose`, the pipelines): bad input is one line.

A usage error, a YAML config file that cannot be used and a pydantic validation error all become a single line
`TOOL: error: ...` (exit code 2) instead of a usage block or a traceback. Light imports only (argparse, yaml,
pydantic), so any CLI can use it.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path
from typing import Any, NoReturn

import yaml
from pydantic import BaseModel, ValidationError

EXIT_BAD_INPUT = 2
# What bad input raises, in every tool: each project error about input is a ValueError (ConfigError, DatasetError,
# ObjectSetError, BopFormatError, CheckpointError, ...) and a file that cannot be read or written an OSError. A tool
# adds its own runtime errors; anything else is a bug and keeps its traceback.
INPUT_ERRORS: tuple[type[Exception], ...] = (ValueError, OSError)


class ConfigError(ValueError):
    """A config file, override or field that cannot be used; the message is one line naming the file and the field."""


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a usage error is one `TOOL: error: COMMAND: message (see TOOL COMMAND --help)` line.

    A value starting with a dash and a digit (`-1`, `-0.5`, `-1:2`) is a value, not a flag: argparse's own test
    takes only plain numbers, so `--shard-range -1:2` failed as "expected one argument" instead of naming the range.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = re.compile(r"^-\.?\d")

    def error(self, message: str) -> NoReturn:
        tool, _, command = self.prog.partition(" ")
        sys.stderr.write(f"{tool}: error: {command + ': ' if command else ''}{message} (see {self.prog} --help)\n")
        sys.exit(EXIT_BAD_INPUT)


def one_line(err: BaseException | str) -> str:
    """An error message on one line (every run of whitespace, newlines included, becomes a space)."""
    return " ".join(str(err).split()) or type(err).__name__


def int_list(text: str) -> list[int]:
    """An argparse type: '1,2,5' -> [1, 2, 5]."""
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def field_help(model: type[BaseModel], name: str) -> str:
    """A flag's help: the config field's description, plus its plain default (none for None, switches, factories)."""
    field = model.model_fields[name]
    default = field.default
    shown = not field.is_required() and field.default_factory is None
    shown = shown and default is not None and not isinstance(default, bool)
    return f"{field.description}{f' (default {default})' if shown else ''}"


def load_yaml_mapping(path: Path, content: str = "fields") -> dict[str, Any]:
    """A YAML file whose top level is a mapping (of `content`, named in the error); an empty file is {}."""
    try:
        tree = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except OSError as err:
        raise ConfigError(f"{path}: cannot read it: {err.strerror}") from None
    except (yaml.YAMLError, UnicodeDecodeError) as err:
        raise ConfigError(f"{path}: not valid YAML ({yaml_problem(err)})") from None
    if tree is None:
        return {}
    if not isinstance(tree, dict):
        raise ConfigError(f"{path}: the top level must be a mapping of {content}, got {type(tree).__name__}")
    return tree


def yaml_problem(err: Exception) -> str:
    """What is wrong with a YAML text, on one line: 'line L, column C: problem, context' when PyYAML knows where."""
    if isinstance(err, yaml.MarkedYAMLError) and err.problem and err.problem_mark is not None:
        mark = err.problem_mark
        context = f", {err.context}" if err.context else ""
        return f"line {mark.line + 1}, column {mark.column + 1}: {err.problem}{context}"
    return one_line(err)


def format_validation_error(err: ValidationError, source: str) -> str:
    """The first problem as 'source: field.path: message (got value)', plus how many more there are."""
    errors = err.errors(include_url=False)
    first = errors[0]
    loc = ".".join(str(part) for part in first["loc"]) or "(top level)"
    message = first["msg"].removeprefix("Value error, ")
    # A whole section as the input (model-level checks) would only repeat the config: show values only.
    shown = "input" in first and first["type"] != "missing" and not isinstance(first["input"], dict)
    got = f" (got {_short(first['input'])})" if shown else ""
    more = f" [and {len(errors) - 1} more problem(s)]" if len(errors) > 1 else ""
    return f"{source}: {loc}: {message}{got}{more}"


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."
